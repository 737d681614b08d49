"""The follower runner's logic around any backend: watchdog, resume without a jump, speed limit.

When no command has arrived for ``watchdog_s`` the follower holds where it is. When commands come
back, the follower re-bases on them: it keeps the offset between where it is and what the first
new command asks, so a hold (a dead gateway, a lost stretch of the stream) never ends in a jump.
A command older than one already applied from the same sender (a duplicate, or reordered on the
way) is rejected: setpoints are latest-wins. Task events are taken in two steps, numbered under
the runner's lock and built after it (``PendingEvent``), as a trial's metrics take milliseconds.
Pure and clock-injected, like the gateway core.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from robots.base import FollowerBackend, Setpoint, TaskOccurrence
from teleop_core.messages import FollowerCommand, FollowerState, TaskEvent
from teleop_core.rejects import RejectCounter

log = logging.getLogger(__name__)


class FollowerCore:
    def __init__(
        self,
        backend: FollowerBackend,
        *,
        sender: str,
        watchdog_s: float,
        max_speed: float | None = None,
        now_s: float,
    ) -> None:
        if not watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0, got {watchdog_s}")
        if max_speed is not None and not max_speed > 0:
            raise ValueError(f"max_speed must be > 0 (units/s) or unset, got {max_speed}")
        self.backend = backend
        self.sender = sender
        self.watchdog_s = watchdog_s
        self.max_speed = max_speed
        self.rejects = RejectCounter(f"follower {sender}")
        # Reset even a backend just built (PsmMujoco builds its task and simulation in __init__, so
        # that a configuration it cannot use fails there): the contract is that the runner resets,
        # and a second build costs ~2 ms once at start-up, less than a runner that must know which
        # backends come fresh.
        backend.reset(now_s)
        self.holding = True  # until the first command
        self._offset = np.zeros(3)
        self._position = np.array(backend.state().position, dtype=float)  # where it was last sent
        self._last: FollowerCommand | None = None
        self._applied_s: float | None = None
        self._limited = False
        self.commands_applied = 0
        self._seq = {"state": 0, "event": 0}

    def on_command(self, command: FollowerCommand, now_s: float) -> None:
        self._check_watchdog(now_s)  # a stall with no tick in between must end in a re-base too
        last = self._last
        # after a hold anything goes: a restarted gateway numbers its commands from 1 again
        if (
            not self.holding
            and last is not None
            and command.sender == last.sender
            and command.seq <= last.seq
        ):
            self.rejects.reject("follower_command", "out_of_order", f"seq {command.seq} after {last.seq}")
            return
        target = np.asarray(command.position, dtype=float)
        if self.holding:
            # re-base on where the backend measures itself now, not on where it was last sent
            self._position = np.array(self.backend.state().position, dtype=float)
            self._offset = self._position - target
            self.holding = False
            if self._last is not None:
                log.info(
                    "%s resumes after a hold, re-based by %s", self.sender, np.round(self._offset, 4).tolist()
                )
        target = target + self._offset
        self._limited = False
        if self.max_speed is not None and self._applied_s is not None:
            step = target - self._position
            allowed = self.max_speed * max(now_s - self._applied_s, 0.0)
            norm = float(np.linalg.norm(step))
            if norm > allowed:
                target = self._position + step * (allowed / norm)
                self._limited = True
        applied = self.backend.apply(
            Setpoint(
                position=(float(target[0]), float(target[1]), float(target[2])),
                orientation=command.orientation,
                grip=command.grip,
                clicks=command.clicks,
                engaged=command.engaged,
                scale=command.scale,
            ),
            now_s,
        )
        self._position = np.array(applied.position, dtype=float)
        self._last = command
        self._applied_s = now_s
        self.commands_applied += 1

    def tick(self, dt_s: float, now_s: float) -> None:
        """One control cycle: check the watchdog and step the backend."""
        self._check_watchdog(now_s)
        self.backend.step(dt_s, now_s)

    def state(self, now_s: float) -> FollowerState:
        """The follower's state now, with the echo of the last command it applied."""
        state = self.backend.state()
        self._seq["state"] += 1
        last = self._last
        flags = state.flags + (("speed_limited",) if self._limited else ())
        return FollowerState(
            sender=self.sender,
            seq=self._seq["state"],
            t_s=now_s,
            position=state.position,
            orientation=state.orientation,
            grip=state.grip,
            holding=self.holding,
            engaged=last.engaged if last else False,
            scale=last.scale if last else 1.0,
            commands_applied=self.commands_applied,
            rejected=self.rejects.total,
            command_seq=last.seq if last else None,
            leader_seq=last.leader_seq if last else None,
            leader_t_s=last.leader_t_s if last else None,
            gateway_t_s=last.gateway_t_s if last else None,
            applied_t_s=self._applied_s,
            task=state.task,
            rebase_offset=(float(self._offset[0]), float(self._offset[1]), float(self._offset[2])),
            joint_positions=state.joint_positions,
            contact_force_n=state.contact_force_n,
            flags=flags,
        )

    def _check_watchdog(self, now_s: float) -> None:
        if not self.holding and self._applied_s is not None and now_s - self._applied_s > self.watchdog_s:
            self.holding = True
            log.warning(
                "%s holding: no command for %.0f ms (watchdog %.0f ms)",
                self.sender,
                (now_s - self._applied_s) * 1e3,
                self.watchdog_s * 1e3,
            )

    def take_events(self, now_s: float) -> list[PendingEvent]:
        """The backend's task events since the last call, numbered and stamped ``now_s``.

        Cheap, for under the runner's lock; ``PendingEvent.build`` then makes each message, outside
        it, since that computes a trial_end's metrics (milliseconds).
        """
        events = []
        for occurrence in self.backend.take_events():
            self._seq["event"] += 1
            events.append(PendingEvent(self.sender, self._seq["event"], now_s, occurrence))
        return events


@dataclass(frozen=True)
class PendingEvent:
    """A task event numbered and stamped in the control cycle, its message not built yet."""

    sender: str
    seq: int
    t_s: float
    occurrence: TaskOccurrence

    def build(self) -> TaskEvent:
        """The message; reading a trial_end's metrics computes them, so call it off the lock."""
        occurrence = self.occurrence
        return TaskEvent(
            sender=self.sender,
            seq=self.seq,
            t_s=self.t_s,
            kind=occurrence.kind,
            trial=occurrence.trial,
            targets=occurrence.targets,
            position=occurrence.position,
            metrics=occurrence.metrics,
        )
