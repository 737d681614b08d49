import sys

from teleop_core.cli import main

sys.exit(main())
