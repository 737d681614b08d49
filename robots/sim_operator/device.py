"""The ``sim-operator`` leader: a simulated person at the mouse, looking at the delayed screen."""

from __future__ import annotations

from robots.base import DeviceSample, LeaderDevice
from robots.sim_operator.config import SimOperatorConfig
from robots.sim_operator.model import Observation, OperatorParams, SimOperator
from teleop_core.messages import FollowerState


class SimOperatorDevice(LeaderDevice):
    name = "sim-operator"
    config_class = SimOperatorConfig

    def __init__(self, config: SimOperatorConfig) -> None:
        super().__init__(config)
        self.reset(0.0)

    @property
    def rate_hz(self) -> float:
        return self.config.rate_hz

    @property
    def params(self) -> OperatorParams:
        """The simulated user this seed stands for."""
        return self.operator.params

    def reset(self, now_s: float) -> None:
        """Start over as the same user with the same noise, so a run repeats exactly."""
        self.operator = SimOperator.from_seed(
            self.config.seed,
            screen_width_px=self.config.screen_width_px,
            screen_height_px=self.config.screen_height_px,
        )

    def observe(self, feedback: FollowerState, *, rtt_s: float | None, now_s: float) -> None:
        task = feedback.task
        if task is None or task.done:
            self.operator.observe(None, rtt_s=rtt_s, now_s=now_s)  # nothing to do: hold still
            return
        observation = Observation(
            instrument_px=(feedback.position[0], feedback.position[1]),
            target_px=(task.target[0], task.target[1]),
            next_target_px=None if task.next_target is None else (task.next_target[0], task.next_target[1]),
            target_radius_px=task.target_radius,
            clicks=task.clicks,
            engaged=feedback.engaged,
            scale=feedback.scale,
        )
        self.operator.observe(observation, rtt_s=rtt_s, now_s=now_s)

    def sample(self, now_s: float) -> DeviceSample:
        hand = self.operator.step(now_s)
        return DeviceSample(position=(*hand.position_px, 0.0), clutch=hand.clutch, clicks=hand.clicks)
