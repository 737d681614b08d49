"""A Zenoh router for deployments across machines: a Python session in router mode, no zenohd."""

from __future__ import annotations

import logging
import threading

from teleop_core.bus import Bus

log = logging.getLogger(__name__)


def run_router(bus: Bus, stop: threading.Event) -> None:
    log.info("router up; clients connect to %s", ", ".join(bus.config.listen) or "the default endpoint")
    while not stop.wait(1.0):
        pass
