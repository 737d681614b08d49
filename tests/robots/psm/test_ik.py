"""The Pinocchio IK: reachable targets, warm starts along a path, limits, and unreachable targets."""

from __future__ import annotations

import itertools

import numpy as np
import pinocchio as pin
import pytest

from robots.psm import kinematics
from robots.psm.ik import IkConfig, PsmIk
from robots.psm.scene import TaskScene

ACCURACY_M = 1e-4  # the target: 0.1 mm


@pytest.fixture(scope="module")
def ik() -> PsmIk:
    return PsmIk()


def assert_within_limits(ik: PsmIk, q: np.ndarray) -> None:
    assert np.all(q >= ik.lower) and np.all(q <= ik.upper), q


def test_forward_is_the_dh_table(ik: PsmIk) -> None:
    for q in kinematics.random_reachable_configurations(100, seed=20):
        position_m, rotation = ik.forward(q)
        reference = kinematics.forward(q)
        np.testing.assert_allclose(position_m, reference[:3, 3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(rotation, reference[:3, :3], rtol=0, atol=1e-12)


def test_the_insertion_limit_keeps_the_shaft_end_45_mm_from_the_rcm(ik: PsmIk) -> None:
    table = kinematics.table()
    assert ik.lower[2] == pytest.approx(table.rcm_min_distance_m + table.wrist_pitch_offset_m)
    np.testing.assert_array_equal(np.delete(ik.lower, 2), np.delete(table.lower, 2))
    np.testing.assert_array_equal(ik.upper, table.upper)


@pytest.mark.parametrize("seeding", ["zero", "random", "near"])
def test_reachable_targets_converge_within_the_limits(ik: PsmIk, seeding: str) -> None:
    targets = kinematics.random_reachable_configurations(300, seed=21)
    seeds = {
        "zero": np.zeros_like(targets),
        "random": kinematics.random_reachable_configurations(300, seed=22),
        "near": targets + np.random.default_rng(23).normal(0.0, 0.01, targets.shape),
    }[seeding]
    for q, seed in zip(targets, seeds, strict=True):
        position_m, rotation = ik.forward(q)
        result = ik.solve(position_m, rotation, seed)
        assert result.converged, (q, seed, result)
        assert_within_limits(ik, result.q)
        reached_m, reached = ik.forward(result.q)
        assert np.linalg.norm(reached_m - position_m) < ACCURACY_M
        assert result.position_error_m == pytest.approx(np.linalg.norm(reached_m - position_m), abs=1e-12)
        assert np.linalg.norm(pin.log3(rotation.T @ reached)) < 1e-4
        assert result.position_error_m <= ik.config.position_tolerance_m
        assert result.rotation_error_rad <= ik.config.rotation_tolerance_rad


def test_a_warm_start_along_a_path_takes_at_most_two_steps(ik: PsmIk) -> None:
    """A 0.1 m/s path through the task box sampled at 1 kHz, the tool turning at up to ~1 rad/s."""
    scene = TaskScene()
    rng = np.random.default_rng(24)
    corners = rng.uniform(scene.box_lower_m, scene.box_upper_m, size=(4, 3))
    path = np.concatenate(
        [np.linspace(a, b, int(np.linalg.norm(b - a) / 1e-4)) for a, b in itertools.pairwise(corners)]
    )
    down = kinematics.forward(np.array([0.0, 0.0, 0.15, 0.0, 0.0, 0.0]))[:3, :3]

    def rotation_at(t_s: float) -> np.ndarray:
        return pin.exp3(np.array([0.3 * np.sin(2.0 * t_s), 0.3 * np.sin(1.5 * t_s + 1.0), 0.0])) @ down

    q = ik.solve(path[0], rotation_at(0.0), np.zeros(6)).q
    for i, position_m in enumerate(path):
        result = ik.solve(position_m, rotation_at(i * 1e-3), q)
        assert result.converged and result.iterations <= 2, (i, result)
        assert np.abs(result.q - q).max() < 0.01  # continuous: no jump to another branch
        q = result.q


def test_a_far_seed_keeps_the_roll_nearest_to_it(ik: PsmIk) -> None:
    """The roll has more than one turn of range: the cold start keeps the turn nearest the seed."""
    q = np.array([0.2, -0.1, 0.15, -2.0, 0.3, 0.2])
    position_m, rotation = ik.forward(q)
    for seed_roll, expected_roll in ((-2.5, -2.0), (4.0, -2.0 + 2.0 * np.pi)):
        seed = np.array([-0.5, 0.5, 0.08, seed_roll, -0.5, -0.5])
        result = ik.solve(position_m, rotation, seed)
        assert result.converged
        assert result.q[3] == pytest.approx(expected_roll, abs=1e-6)


@pytest.mark.parametrize(
    "position_m",
    [
        (0.0, 0.0, -0.5),  # beyond the insertion's reach
        (0.0, 0.0, -0.02),  # the shaft end would be inside the 45 mm safety distance
        (0.3, 0.0, 0.0),  # beside the RCM
    ],
)
def test_an_unreachable_target_reports_failure_without_raising(ik: PsmIk, position_m: tuple) -> None:
    down = kinematics.forward(np.zeros(6))[:3, :3]
    result = ik.solve(np.array(position_m), down, np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
    assert not result.converged
    assert result.position_error_m > ACCURACY_M
    assert np.all(np.isfinite(result.q))
    assert_within_limits(ik, result.q)
    assert result.iterations <= 2 * ik.config.max_iterations


def test_a_target_past_a_wrist_limit_stays_clipped(ik: PsmIk) -> None:
    beyond = np.array([0.1, 0.1, 0.15, 0.0, 1.55, 0.0])  # wrist pitch past its 1.396 rad limit
    position_m, rotation = ik.forward(beyond)
    result = ik.solve(position_m, rotation, np.array([0.1, 0.1, 0.15, 0.0, 1.3, 0.0]))
    assert not result.converged
    assert_within_limits(ik, result.q)
    assert result.q[4] == pytest.approx(ik.upper[4])


def test_bad_input_raises(ik: PsmIk) -> None:
    with pytest.raises(ValueError, match=r"position \(3,\)"):
        ik.solve(np.zeros(2), np.eye(3), np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        ik.solve(np.array([0.0, np.nan, -0.1]), np.eye(3), np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        ik.solve(np.array([0.0, 0.0, -0.1]), np.eye(3), np.full(6, np.inf))


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("max_iterations", 0, r"max_iterations must be in \[1, 1000\], got 0"),
        ("damping", 0.0, "damping must be a finite number > 0, got 0.0"),
        ("position_tolerance_m", float("nan"), "position_tolerance_m must be a finite number > 0"),
        ("min_shaft_end_m", 0.3, r"min_shaft_end_m must be in \[0, 0.2244\) m"),
    ],
)
def test_config_names_the_bad_field(field: str, value: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        IkConfig(**{field: value})
