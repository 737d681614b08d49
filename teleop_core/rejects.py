"""Counting rejected messages: each kind is logged once, every occurrence is counted."""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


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
