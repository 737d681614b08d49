"""The ``mouse`` leader: a pygame-ce window on the operator's machine (see ``robots.mouse.config``)."""

import os

# pygame prints a greeting on stdout when imported; the CLI's stdout is for results
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
