"""The gateway's logic: delay lines both ways, motion scaling with clutch, RTT and the scale policy.

Pure and clock-injected: the process shell (``roles/gateway.py``) feeds it messages with their
arrival time and calls ``release`` when ``next_due_s`` comes; an offline study drives it the same
way from a simulated clock.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from teleop_core.delay_line import DelayLine
from teleop_core.messages import FollowerCommand, FollowerState, GatewayStatus, LeaderSample, TaskEvent
from teleop_core.rejects import RejectCounter
from teleop_core.rtt import RttFilter, echo_hold_s
from teleop_core.scaling import MotionScaler, ScalePolicy

log = logging.getLogger(__name__)

HEARD_WITHIN_S = 1.0  # status says "following" while both ends were heard from this recently


@dataclass(frozen=True)
class Feedback:
    """A follower state on its way back to the leader, carried as the bytes that travelled."""

    state: FollowerState
    payload: bytes


class GatewayCore:
    def __init__(
        self,
        *,
        sender: str,
        forward: DelayLine[LeaderSample],
        back: DelayLine[Feedback],
        policy: ScalePolicy,
        frame_rotation: np.ndarray | None = None,
        now_s: float,
    ) -> None:
        self.sender = sender
        self.forward = forward
        self.back = back
        self.policy = policy
        self.rejects = RejectCounter(f"gateway {sender}")
        self.rtt = RttFilter()
        self.trial = 0
        self.scaler = MotionScaler(
            policy.scale_for(trial=0, rtt_s=None, now_s=now_s), frame_rotation=frame_rotation
        )
        self._logged_scale = self.scaler.scale
        self._seq = {"command": 0, "status": 0}
        self._follower_known = False
        self._last_sample: LeaderSample | None = None
        # gateway_t_s of the newest echo the RTT has used; echoes stamped before this gateway
        # started come from another process (a gateway that was restarted) and are ignored
        self._last_echo_s = now_s
        self._last_heard_s = {"leader": -1e9, "follower": -1e9}
        self.forwarded = 0
        self.returned = 0
        self.last_forward_delay_s: float | None = None
        self.last_return_delay_s: float | None = None

    # --- arrivals -------------------------------------------------------------------------------
    def on_sample(self, sample: LeaderSample, now_s: float) -> float | None:
        """Queue a leader sample; returns its due time (None if the emulated link lost it)."""
        self._last_heard_s["leader"] = now_s
        return self.forward.push(sample, now_s)

    def on_state(self, state: FollowerState, payload: bytes, now_s: float) -> float | None:
        self._last_heard_s["follower"] = now_s
        if not self._follower_known:
            self._follower_known = True
            if self.forwarded == 0:
                # start following from where the follower is, so its first command does not move it;
                # once commands went out, a restart would jump the follower, which re-bases on them
                self.scaler.restart(state.position, state.orientation)
                log.info("following %s from %s", state.sender, tuple(round(c, 4) for c in state.position))
        return self.back.push(Feedback(state, payload), now_s)

    def on_task_event(self, event: TaskEvent, now_s: float) -> None:
        if event.kind == "trial_start":
            self.trial = event.trial
            self.update_scale(now_s)

    # --- releases -------------------------------------------------------------------------------
    def next_due_s(self) -> float | None:
        forward_s, back_s = self.forward.next_due_s(), self.back.next_due_s()
        if forward_s is None or back_s is None:
            return back_s if forward_s is None else forward_s
        return min(forward_s, back_s)

    def release(self, now_s: float) -> tuple[list[FollowerCommand], list[Feedback]]:
        """Everything due now: commands for the follower and feedback for the leader."""
        commands = [
            self._command(released.item, released.pushed_s, now_s) for released in self.forward.pop_due(now_s)
        ]
        if commands:
            self.last_forward_delay_s = now_s - commands[-1].gateway_t_s
        feedback = []
        for released in self.back.pop_due(now_s):
            state = released.item.state
            # one RTT sample per command, from its first echo: later states repeat the same echo
            if state.gateway_t_s is not None and self._last_echo_s < state.gateway_t_s <= now_s:
                self._last_echo_s = state.gateway_t_s
                self.rtt.add(sent_s=state.gateway_t_s, now_s=now_s, held_s=echo_hold_s(state))
            self.last_return_delay_s = now_s - released.pushed_s
            feedback.append(released.item)
        self.forwarded += len(commands)
        self.returned += len(feedback)
        return commands, feedback

    def _command(self, sample: LeaderSample, arrived_s: float, now_s: float) -> FollowerCommand:
        self._last_sample = sample
        position = self.scaler.update(
            sample.position, clutch=sample.clutch, leader_orientation=sample.orientation
        )
        self._seq["command"] += 1
        return FollowerCommand(
            sender=self.sender,
            seq=self._seq["command"],
            t_s=now_s,
            position=(float(position[0]), float(position[1]), float(position[2])),
            orientation=self.scaler.orientation,
            grip=sample.grip,
            clicks=sample.clicks,
            engaged=not sample.clutch,
            scale=self.scaler.scale,
            leader=sample.sender,
            leader_seq=sample.seq,
            leader_t_s=sample.t_s,
            gateway_t_s=arrived_s,
        )

    # --- policy and status ----------------------------------------------------------------------
    @property
    def scale_target(self) -> float | None:
        """Where a ramping policy is taking the scale (see ``ScalePolicy``), else None."""
        return getattr(self.policy, "target_scale", None)

    def update_scale(self, now_s: float) -> None:
        scale = self.policy.scale_for(trial=self.trial, rtt_s=self.rtt.filtered_s, now_s=now_s)
        if scale == self.scaler.scale:
            return
        self.scaler.set_scale(scale)
        target = self.scale_target
        if target is None or scale == target:  # a ramp is logged once, where it ends
            log.info(
                "scale %.3f -> %.3f (policy %s, trial %d, rtt %s)",
                self._logged_scale,
                scale,
                self.policy.name,
                self.trial,
                "unknown" if self.rtt.filtered_s is None else f"{self.rtt.filtered_s * 1e3:.1f} ms",
            )
            self._logged_scale = scale

    def nominal_rtt_s(self, now_s: float) -> float:
        """The configured round trip at ``now_s``: each line's nominal delay at its own elapsed time."""
        return sum(line.model.nominal_at_s(now_s - line.origin_s) for line in (self.forward, self.back))

    def status(self, now_s: float) -> GatewayStatus:
        self.update_scale(now_s)
        self._seq["status"] += 1
        heard = all(now_s - t < HEARD_WITHIN_S for t in self._last_heard_s.values())
        return GatewayStatus(
            sender=self.sender,
            seq=self._seq["status"],
            t_s=now_s,
            rtt_s=self.rtt.filtered_s,
            rtt_last_s=self.rtt.last_s,
            nominal_rtt_s=self.nominal_rtt_s(now_s),
            forward_delay_s=self.last_forward_delay_s,
            return_delay_s=self.last_return_delay_s,
            scale=self.scaler.scale,
            scale_target=self.scale_target,
            policy=self.policy.name,
            engaged=self._last_sample is not None and not self._last_sample.clutch,
            following=heard,
            forwarded=self.forwarded,
            returned=self.returned,
            dropped_forward=self.forward.dropped,
            dropped_return=self.back.dropped,
            rejected=dict(self.rejects.counts),
        )
