"""The mouse leader, headless (SDL's dummy video driver), with synthetic input events.

The window runs in this process: the drawing is read back from the surface's pixels, keys and
clicks are posted into the real SDL queue, and a whole trial runs against real ``telescale
follower`` and ``telescale gateway`` processes over loopback Zenoh, driven by a thread that looks
only at what the window shows. Closing the window is tested on a real leader process, replaying
an input events file.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pygame
import pytest

from robots.mouse.config import MouseConfig
from robots.mouse.device import MouseDevice
from robots.mouse.events import read_events
from robots.mouse.view import EDGE_WARNING, INSTRUMENT, NEXT_TARGET, TARGET, progress_text
from teleop_core import keys
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import FollowerState, LeaderSample, TaskEvent, TaskView
from teleop_core.roles.leader import LeaderConfig, run_leader

pytestmark = pytest.mark.timeout(180)

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # never a real window, even with a display
STARTUP = {"gateway": "gateway gateway:", "follower": "follower follower: backend"}


@pytest.fixture
def open_device() -> Iterator[Callable[..., MouseDevice]]:
    """``open_device(**options)``: a MouseDevice, its window closed at teardown (one per process)."""
    devices: list[MouseDevice] = []

    def opener(**options: object) -> MouseDevice:
        devices.append(MouseDevice(MouseConfig(**options)))  # type: ignore[arg-type]
        return devices[-1]

    yield opener
    for device in devices:
        device.close()


def state(position: tuple[float, float], task: TaskView | None, *, engaged: bool = True) -> FollowerState:
    return FollowerState(
        sender="follower",
        seq=1,
        t_s=1.0,
        position=(*position, 0.0),
        holding=False,
        engaged=engaged,
        scale=1.0,
        commands_applied=1,
        rejected=0,
        task=task,
    )


def view(
    target: tuple[float, float],
    next_target: tuple[float, float] | None,
    *,
    trial: int = 0,
    n_targets: int | None = 10,
) -> TaskView:
    return TaskView(
        trial=trial,
        target_index=2,
        target=(*target, 0.0),
        next_target=None if next_target is None else (*next_target, 0.0),
        target_radius=20.0,
        clicks=2,
        n_targets=n_targets,
    )


def colour(device: MouseDevice, xy: tuple[int, int]) -> tuple[int, int, int]:
    return tuple(device.view.surface.get_at(xy))[:3]


def inputs(device: MouseDevice, events: list[pygame.event.Event]) -> list:
    """Post the events into the SDL queue; the samples the leader would take (one per input)."""
    for event in events:
        pygame.event.post(event)
    samples = []
    for _ in events:
        if device.wait_for_input(1.0):
            samples.append(device.sample(0.0))
    return samples


def key(code: int) -> pygame.event.Event:
    return pygame.event.Event(pygame.KEYDOWN, key=code, mod=0, unicode="", scancode=0)


# --- the drawing -----------------------------------------------------------------------------------


def test_a_frame_shows_the_instrument_and_the_targets_at_their_pixels(open_device) -> None:
    device = open_device(width_px=800, height_px=600)
    device.draw(time.monotonic())
    before = pygame.surfarray.array3d(device.view.surface)
    assert not np.all(before == TARGET, axis=-1).any(), "no target before any feedback"
    # the viewport is centred on the first instrument position: canvas (1280, 540) at window (400, 300)
    device.observe(state((1280.0, 540.0), view((1391.0, 540.0), (1169.0, 540.0))), rtt_s=0.25, now_s=1.0)
    device.observe(state((1300.0, 500.0), view((1391.0, 540.0), (1169.0, 540.0))), rtt_s=0.25, now_s=1.1)
    device.draw(time.monotonic())
    assert colour(device, (420, 260)) == INSTRUMENT  # (1300, 500) − (880, 240)
    assert colour(device, (511, 300)) == TARGET
    assert colour(device, (511 + 18, 300)) == TARGET  # radius 20 px, shown 1:1
    assert colour(device, (511 + 23, 300)) != TARGET
    assert colour(device, (289, 300)) == NEXT_TARGET
    assert colour(device, (2, 300)) != EDGE_WARNING  # the pointer is at the window centre
    pygame.event.post(pygame.event.Event(pygame.MOUSEMOTION, pos=(-50, 300), rel=(0, 0), buttons=(0, 0, 0)))
    assert device.wait_for_input(1.0)
    assert device.pointer_px == (0, 300), "the pointer stops at the window's edge"
    device.draw(time.monotonic())
    assert colour(device, (2, 300)) == EDGE_WARNING
    assert colour(device, (797, 300)) != EDGE_WARNING


def test_the_progress_is_the_followers_trial_and_target_count() -> None:
    assert progress_text(view((0.0, 0.0), None, trial=7, n_targets=4)) == "trial 7   target 3 of 4   clicks 2"
    # a follower that does not send its target count (an older recording): target k only
    assert progress_text(view((0.0, 0.0), None, n_targets=None)) == "trial 0   target 3   clicks 2"


def test_a_3d_follower_is_refused_with_the_fix(open_device) -> None:
    device = open_device()
    tip = FollowerState(**{**_fields(state((0.1, 0.2), None)), "position": (0.1, 0.2, 0.05)})
    with pytest.raises(ValueError, match="run the follower with --backend cursor2d"):
        device.observe(tip, rtt_s=None, now_s=0.0)


def _fields(message: FollowerState) -> dict:
    return {name: getattr(message, name) for name in message.__struct_fields__}


# --- keys and clicks -------------------------------------------------------------------------------


def test_space_toggles_the_clutch_a_click_counts_and_escape_aborts_the_trial_shown(open_device) -> None:
    device = open_device()
    motion = pygame.event.Event(pygame.MOUSEMOTION, pos=(100, 200), rel=(0, 0), buttons=(0, 0, 0))
    click = pygame.event.Event(pygame.MOUSEBUTTONDOWN, pos=(110, 200), button=1)
    samples = inputs(device, [motion, key(pygame.K_SPACE), click, key(pygame.K_SPACE)])
    assert [(s.position, s.clutch, s.clicks) for s in samples] == [
        ((100.0, 200.0, 0.0), False, 0),
        ((100.0, 200.0, 0.0), True, 0),
        ((110.0, 200.0, 0.0), True, 1),
        ((110.0, 200.0, 0.0), False, 1),
    ]
    assert inputs(device, [key(pygame.K_ESCAPE)]) == [], "no trial shown: nothing to abort"
    device.observe(state((1280.0, 540.0), view((1391.0, 540.0), None, trial=3)), rtt_s=None, now_s=0.0)
    (aborted,) = inputs(device, [key(pygame.K_ESCAPE)])
    assert aborted.abort_trial == 3
    assert device.sample(0.0).abort_trial is None, "one abort per Esc"
    assert inputs(device, [pygame.event.Event(pygame.QUIT)]) == [None]


# --- closed loop: a whole trial through real follower and gateway processes -------------------------


class Finished(Exception):
    """What the operator waited for has happened."""


class Operator(threading.Thread):
    """Drives the window the way a person would, from what it shows only: stroke, settle, click.

    Each stroke goes from the instrument to the target as the window shows them, in motion events of
    ``STEP_PX`` every ``EVENT_PERIOD_S``; when a stroke would take the pointer within ``MARGIN_PX`` of
    the window's edge, it clutches (space), brings the pointer back to the centre and releases.
    """

    STEP_PX = 8.0
    EVENT_PERIOD_S = 0.004
    MARGIN_PX = 30

    def __init__(self, device: MouseDevice, done: Callable[[], bool], stop: threading.Event) -> None:
        super().__init__(daemon=True)
        self.device = device
        self.done = done
        self.stop = stop
        self.pointer = np.array(device.pointer_px, dtype=float)
        self.posted = 0  # input events posted: each must become one sample
        self.clutches = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            while not self.done():
                self.act()
        except Finished:
            pass
        except BaseException as exc:
            self.error = exc
        finally:
            self.stop.set()

    def shown(
        self, predicate: Callable[[FollowerState], bool], what: str, timeout_s: float = 10.0
    ) -> FollowerState:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.done():
                raise Finished
            scene = self.device.last_scene
            if scene is not None and scene.feedback is not None and predicate(scene.feedback):
                return scene.feedback
            time.sleep(0.01)
        raise AssertionError(f"the window did not show {what} within {timeout_s} s")

    def act(self) -> None:
        """Reach the target shown and click it."""
        seen = self.shown(lambda s: s.task is not None and not s.task.done, "a trial")
        task = seen.task
        remaining = np.array(task.target[:2]) - np.array(seen.position[:2])
        while np.hypot(*remaining) > 0.5:
            reach = self.room(remaining)
            if reach < 0.25:  # little room left that way: clutch, back to the centre, release
                self.post(key(pygame.K_SPACE))
                self.move_to(np.array(self.device.size_px) // 2)
                self.post(key(pygame.K_SPACE))
                self.clutches += 1
                continue
            before = self.pointer.copy()
            self.move_to(self.pointer + reach * remaining)
            remaining -= self.pointer - before
        aim = np.array(task.target[:2])
        self.shown(
            lambda s: np.hypot(*(np.array(s.position[:2]) - aim)) < 2.0, "the instrument on the target"
        )
        self.post(
            pygame.event.Event(pygame.MOUSEBUTTONDOWN, pos=tuple(int(c) for c in self.pointer), button=1)
        )
        pygame.event.post(
            pygame.event.Event(pygame.MOUSEBUTTONUP, pos=tuple(int(c) for c in self.pointer), button=1)
        )
        self.shown(
            lambda s: (
                s.task is None or (s.task.trial, s.task.target_index) != (task.trial, task.target_index)
            ),
            "the next target",
        )

    def room(self, stroke: np.ndarray) -> float:
        """The largest part (≤ 1) of ``stroke`` the pointer can make without nearing the window's edge."""
        low = np.full(2, self.MARGIN_PX)
        high = np.array(self.device.size_px) - 1 - self.MARGIN_PX
        limits = [
            ((high if step > 0 else low)[axis] - self.pointer[axis]) / step
            for axis, step in enumerate(stroke)
            if step != 0
        ]
        return float(np.clip(min(limits, default=1.0), 0.0, 1.0))

    def move_to(self, goal: np.ndarray) -> None:
        start = self.pointer.copy()
        steps = max(int(np.ceil(np.hypot(*(goal - start)) / self.STEP_PX)), 1)
        due_s = time.monotonic()
        for k in range(1, steps + 1):
            due_s += self.EVENT_PERIOD_S
            time.sleep(max(due_s - time.monotonic(), 0.0))
            self.pointer = np.round(start + (goal - start) * k / steps)
            position = tuple(int(c) for c in self.pointer)
            self.post(pygame.event.Event(pygame.MOUSEMOTION, pos=position, rel=(0, 0), buttons=(0, 0, 0)))

    def post(self, event: pygame.event.Event) -> None:
        pygame.event.post(event)
        self.posted += 1


def start_follower_and_gateway(roles, session: str, endpoint: str, *follower_options: str) -> None:
    """``follower_options``: ``-o KEY=VALUE`` options of the cursor2d follower besides trials=1."""
    peer_args = loopback_role_args(session, endpoint)
    options = [arg for option in ("trials=1", *follower_options) for arg in ("-o", option)]
    roles.start("follower", telescale_command("follower", "--backend", "cursor2d", *options, *peer_args))
    roles.start("gateway", telescale_command("gateway", "--delay", "0.1", "--scale", "1.0", *peer_args))
    for name, line in STARTUP.items():
        roles.wait_log(name, line)


def test_a_whole_trial_through_the_window_at_the_pointers_own_rate(
    roles, open_probe, session_name: str, open_device
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    events = probe.watch(keys.task_events(session_name), TaskEvent)
    samples = probe.watch(keys.leader_sample(session_name, "leader"), LeaderSample)
    start_follower_and_gateway(roles, session_name, endpoint)
    # a small window, so that the ring (222 px across) takes the pointer near its edges: clutching
    device = open_device(width_px=300, height_px=240)
    stop = threading.Event()
    operator = Operator(device, lambda: any(e.kind == "trial_end" for _, e in events.items), stop)
    operator.start()
    started_s = time.monotonic()
    sent = run_leader(LeaderConfig(bus=probe.bus.config, device="mouse"), probe.bus, device, stop)
    duration_s = time.monotonic() - started_s
    operator.join(timeout=10)
    assert operator.error is None, operator.error
    _, end = events.wait(lambda e: e.kind == "trial_end", timeout_s=10, what="the trial's end")
    assert end.trial == 0
    assert end.metrics["movement_time_s"] > 0 and end.metrics["throughput"] > 0
    assert operator.clutches >= 1, "the small window made the operator clutch"
    # one sample per input event, and keep-alives only while the pointer was still
    keep_alives = sent - operator.posted
    print(
        f"{sent} samples in {duration_s:.1f} s: {operator.posted} input events "
        f"({operator.posted / duration_s:.0f}/s), {keep_alives} keep-alives"
    )
    assert 0 <= keep_alives <= duration_s * device.rate_hz + 2
    samples.wait(lambda s: s.seq == sent, timeout_s=10, what="the last sample")
    times = np.array([s.t_s for _, s in samples.items])
    gaps = np.diff(times)
    assert np.median(gaps) < 0.5 / device.rate_hz, (
        "during strokes samples follow the events, faster than keep-alive"
    )
    assert gaps.max() < 0.25, "keep-alives fill the still times (the follower holds after 100 ms)"
    roles.assert_alive()


class Impatient(Operator):
    """Presses Esc as soon as the window shows a trial, noting the progress it shows."""

    progress: str | None = None

    def act(self) -> None:
        seen = self.shown(lambda s: s.task is not None and not s.task.done, "a trial")
        self.progress = progress_text(seen.task)  # type: ignore[arg-type]
        self.post(key(pygame.K_ESCAPE))
        time.sleep(0.1)


def test_escape_publishes_a_trial_abort_on_the_bus(roles, open_probe, session_name: str, open_device) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    events = probe.watch(keys.task_events(session_name), TaskEvent)
    # the session's third trial, run by a follower of its own: the window and the abort number it so
    start_follower_and_gateway(roles, session_name, endpoint, "first_trial=2", "n_targets=4")
    device = open_device()
    stop = threading.Event()
    operator = Impatient(device, lambda: any(e.kind == "trial_abort" for _, e in events.items), stop)
    operator.start()
    run_leader(LeaderConfig(bus=probe.bus.config, device="mouse"), probe.bus, device, stop)
    operator.join(timeout=10)
    assert operator.error is None, operator.error
    _, abort = events.wait(lambda e: e.kind == "trial_abort", timeout_s=10, what="the trial_abort")
    assert (abort.sender, abort.trial) == ("leader", 2)
    assert operator.progress == "trial 2   target 1 of 4   clicks 0"


# --- a real leader process, replaying an input events file ----------------------------------------


def write_events(path: Path, events: list[dict]) -> Path:
    path.write_text("".join(json.dumps(event) + "\n" for event in events))
    return path


def test_closing_the_window_stops_the_leader_process_with_one_clear_line(
    roles, open_probe, session_name: str, tmp_path: Path
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    samples = probe.watch(keys.leader_sample(session_name, "leader"), LeaderSample)
    start_follower_and_gateway(roles, session_name, endpoint)
    motions = [{"t_s": 1.0 + 0.01 * k, "type": "motion", "pos": [640 + 5 * k, 360]} for k in range(20)]
    replay = write_events(
        tmp_path / "input.jsonl",
        [*motions, {"t_s": 1.5, "type": "key_down", "key": "space"}, {"t_s": 8.0, "type": "quit"}],
    )
    command = telescale_command(
        "leader", "--device", "mouse", "-o", f"events={replay}", *loopback_role_args(session_name, endpoint)
    )
    leader = roles.start("leader", command)
    assert leader.wait(timeout=60) == 0, roles.log("leader")
    text = roles.log("leader")
    closed = [line for line in text.splitlines() if "closed the window" in line]
    # 8 s after the start the follower's feedback has long been on the window: it shows trial 0
    assert len(closed) == 1 and "the operator closed the window during trial 0" in closed[0], closed
    assert "Traceback" not in text
    positions = [s.position[0] for _, s in samples.items]
    assert 735.0 in positions, "the replayed motion reached the bus"
    assert samples.latest() is not None and samples.latest().clutch, "space held the clutch"
    assert not {name: code for name, code in roles.dead().items() if name != "leader"}


@pytest.mark.parametrize(
    ("line", "error"),
    [
        ('{"t_s": 1, "type": "motion"}', "pos must be [x, y]"),
        ('{"t_s": -1, "type": "quit"}', "t_s must be a number ≥ 0"),
        ('{"t_s": 1, "type": "key_down", "key": "nokey"}', "key must be a pygame key name"),
        ('{"t_s": 1, "type": "wheel"}', "type must be one of"),
        ("not json", "Expecting value"),
    ],
)
def test_a_bad_events_file_names_the_line(tmp_path: Path, line: str, error: str) -> None:
    path = tmp_path / "input.jsonl"
    path.write_text('{"t_s": 0.5, "type": "quit"}\n' + line + "\n")
    with pytest.raises(ValueError, match=re.escape(f"input.jsonl:2: {error}")):
        read_events(path)


def test_the_cli_refuses_a_bad_events_file_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "input.jsonl"
    path.write_text('{"t_s": 1, "type": "motion"}\n')
    result = subprocess.run(
        telescale_command("leader", "--device", "mouse", "-o", f"events={path}"),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"telescale leader: error: {path}:1: pos must be [x, y] in window px, got None"
    ]
