"""The ``sim-operator`` leader: a simulated person looking at the delayed display, hand on the device.

``dims=2``: at the mouse, in front of the paper's 2D game. ``dims=3``: at a hand-held master (MTM
style), driving a follower such as the PSM, whose state and task it sees in metres.
"""

from __future__ import annotations

from robots.base import DeviceSample, LeaderDevice
from robots.sim_operator.config import SimOperatorConfig
from robots.sim_operator.model import Observation, OperatorParams, SimOperator, Workspace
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
        config = self.config
        if config.dims == 2:
            workspace = Workspace.screen(config.screen_width_px, config.screen_height_px)
            rotation = None
        else:
            workspace = Workspace(self._px(config.workspace_lower_m), self._px(config.workspace_upper_m))
            rotation = config.rotation_matrix()
        self.operator = SimOperator.from_seed(config.seed, workspace=workspace, frame_rotation=rotation)

    def observe(self, feedback: FollowerState, *, rtt_s: float | None, now_s: float) -> None:
        task = feedback.task
        if task is None or task.done:
            self.operator.observe(None, rtt_s=rtt_s, now_s=now_s)  # nothing to do: hold still
            return
        observation = Observation(
            instrument_px=self._px(feedback.position),
            target_px=self._px(task.target),
            next_target_px=None if task.next_target is None else self._px(task.next_target),
            target_radius_px=task.target_radius / self.config.unit_per_px,
            clicks=task.clicks,
            engaged=feedback.engaged,
            scale=feedback.scale,
        )
        self.operator.observe(observation, rtt_s=rtt_s, now_s=now_s)

    def sample(self, now_s: float) -> DeviceSample:
        hand = self.operator.step(now_s)
        unit = self.config.unit_per_px
        x, y, *z = (c * unit for c in hand.position_px)
        position = (x, y, z[0] if z else 0.0)  # the 2D pointer lies in the z = 0 plane
        return DeviceSample(position=position, clutch=hand.clutch, clicks=hand.clicks)

    def _px(self, point: tuple[float, ...]) -> tuple[float, ...]:
        """The first ``dims`` coordinates of a point in the operator model's px."""
        unit = self.config.unit_per_px
        return tuple(c / unit for c in point[: self.config.dims])
