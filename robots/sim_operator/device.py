"""The ``sim-operator`` leader: a simulated person looking at the delayed display, hand on the device.

``dims=2``: at the mouse, in front of the paper's 2D game. ``dims=3``: at a hand-held master (MTM
style), driving a follower such as the PSM, whose state and task it sees in metres.

Nothing on the bus says how many coordinates the follower's task has, and a mismatch is not
harmless: a 2D operator would read a PSM's 5 mm targets as 0.005 px wide and give up on each
after a minute, a 3D one would take the 2D screen's px for metres. So ``observe`` checks the
feedback and raises ``DimensionMismatchError`` (its message names the option that fixes it):

- ``dims=2``: the 2D follower lies in the z = 0 plane (the pointer's plane, see ``sample``), so
  any state with joint positions, or with the instrument, the target or the next target off
  z = 0, comes from a 3D task.
- ``dims=3``: a state without joints whose instrument, target and next target all lie exactly on
  z = 0 is taken for the 2D task, but only until one state has shown joints or a z ≠ 0: after
  that the follower is known to be 3D, so that a 3D task that happens to reach z = 0 later on is
  never mistaken for the 2D one.
"""

from __future__ import annotations

from robots.base import DeviceSample, LeaderDevice
from robots.sim_operator.config import SimOperatorConfig
from robots.sim_operator.model import Observation, OperatorParams, SimOperator, Workspace
from teleop_core.messages import FollowerState


class DimensionMismatchError(ValueError):
    """The follower's task has another number of dimensions than the operator's ``dims``."""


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
        self._seen_3d = False  # dims=3: a state has shown the follower is 3D, no need to check again

    def observe(self, feedback: FollowerState, *, rtt_s: float | None, now_s: float) -> None:
        """Show the operator the delayed state; raises ``DimensionMismatchError`` (see the module)."""
        self._check_dims(feedback)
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

    def _check_dims(self, feedback: FollowerState) -> None:
        if self.config.dims == 3 and self._seen_3d:
            return
        task = feedback.task
        off_plane = _off_plane(feedback)
        joints = len(feedback.joint_positions)
        if self.config.dims == 2:
            if joints or off_plane:
                evidence = (
                    f"it reports {joints} joint positions"
                    if joints
                    else f"its {off_plane[0]} is at z = {off_plane[1]:g}, off the 2D task's z = 0 plane"
                )
                raise DimensionMismatchError(
                    f"{self}: the follower's task is 3D ({evidence}) but this operator has dims=2: "
                    "run the leader with -o dims=3"
                )
        elif joints or off_plane:
            self._seen_3d = True
        elif task is not None:  # without a task a 3D follower may well rest at z = 0
            raise DimensionMismatchError(
                f"{self}: the follower's task is 2D (no joints; instrument at "
                f"{_xy(feedback.position)} and target at {_xy(task.target)}, both on z = 0) but this "
                "operator has dims=3: run the leader with -o dims=2 and without the 3D options"
            )

    def _px(self, point: tuple[float, ...]) -> tuple[float, ...]:
        """The first ``dims`` coordinates of a point in the operator model's px."""
        unit = self.config.unit_per_px
        return tuple([c / unit for c in point[: self.config.dims]])


def _off_plane(feedback: FollowerState) -> tuple[str, float] | None:
    """The first of the instrument, the target and the next target that is off z = 0, with its z."""
    task = feedback.task
    points = (
        ("instrument", feedback.position),
        ("target", None if task is None else task.target),
        ("next target", None if task is None else task.next_target),
    )
    for what, point in points:
        if point is not None and point[2] != 0.0:
            return what, point[2]
    return None


def _xy(point: tuple[float, ...]) -> str:
    return f"({point[0]:g}, {point[1]:g})"
