"""Rejecting bad messages: decode at the boundary, count every rejection, log each kind once."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TypeVar

from teleop_core.messages import Message, MessageError, decode

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


class RejectCounter:
    def __init__(self, owner: str) -> None:
        self.owner = owner
        self.counts: dict[str, int] = {}

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def reject(self, topic: str, kind: str, detail: str) -> None:
        label = f"{topic}:{kind}"
        count = self.counts.get(label, 0) + 1
        self.counts[label] = count
        if count == 1:
            log.warning(
                "%s rejected a %s message (%s): %s; further ones are only counted",
                self.owner,
                topic,
                kind,
                detail,
            )

    def guard(
        self,
        message_type: type[M],
        topic: str,
        handle: Callable[[M, bytes], None],
        *,
        lock: threading.Lock | threading.Condition,
    ) -> Callable[[str, bytes], None]:
        """A bus handler that decodes ``message_type`` and calls ``handle(message, payload)`` holding
        ``lock``; what does not decode is counted under ``topic`` and never reaches ``handle``."""

        def handler(key: str, payload: bytes) -> None:
            try:
                message = decode(payload, message_type)
            except MessageError as exc:
                with lock:
                    self.reject(topic, exc.kind, str(exc))
                return
            with lock:
                handle(message, payload)

        return handler
