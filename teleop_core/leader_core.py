"""The leader's logic: time the round trip from the echoes, show the device its feedback, sample it.

Pure and clock-injected, like the gateway and follower cores: the process shell
(``roles/leader.py``) hands it the newest feedback and calls ``sample`` at the device's rate; an
offline study (``teleop_core.offline``) drives it the same way from a simulated clock.
"""

from __future__ import annotations

from robots.base import DeviceSample, LeaderDevice
from teleop_core.messages import FollowerState, LeaderSample
from teleop_core.rtt import RttFilter, echo_hold_s


class LeaderCore:
    def __init__(self, device: LeaderDevice, *, sender: str, now_s: float) -> None:
        self.device = device
        self.sender = sender
        self.rtt = RttFilter()
        self.start_s = now_s
        self.seq = 0  # samples sent so far
        self.last_input: DeviceSample | None = None  # what the message leaves out, e.g. an abort
        device.reset(now_s)

    def on_feedback(self, state: FollowerState, now_s: float) -> None:
        """The newest follower state that came back: one RTT sample from its echo, then the device sees it.

        A ``ValueError`` from the device (it cannot work with this follower) propagates.
        """
        # echoes stamped before this leader started come from another process (a leader restarted)
        if state.leader_t_s is not None and self.start_s <= state.leader_t_s <= now_s:
            self.rtt.add(sent_s=state.leader_t_s, now_s=now_s, held_s=echo_hold_s(state))
        self.device.observe(state, rtt_s=self.rtt.filtered_s, now_s=now_s)

    def sample(self, now_s: float) -> LeaderSample | None:
        """The device's input now as the message to send, or None once the device has finished."""
        out = self.last_input = self.device.sample(now_s)
        if out is None:
            return None
        self.seq += 1
        return LeaderSample(
            sender=self.sender,
            seq=self.seq,
            t_s=now_s,
            position=out.position,
            orientation=out.orientation,
            grip=out.grip,
            clutch=out.clutch,
            clicks=out.clicks,
        )
