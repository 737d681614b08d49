"""The telescale command: help, TOML defaults, and one-line errors with exit code 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from teleop_core.cli import build_parser, main
from teleop_core.cli.loop import gateway_config

SUBCOMMANDS = [
    "leader",
    "gateway",
    "follower",
    "router",
    "plugins",
    "demo",
    "import",
    "fit",
    "predict",
    "optimal",
    "anova",
    "analyze",
    "louo",
]


def test_every_subcommand_has_help() -> None:
    _, registry = build_parser()
    assert set(SUBCOMMANDS) <= set(registry)
    for name in SUBCOMMANDS:
        text = registry[name].format_help()
        assert "--config" in text and len(text) > 200, name


def test_console_script_runs_help() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "teleop_core", "--help"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0
    assert "demo" in result.stdout and "gateway" in result.stdout


def _gateway_args(argv: list[str]):
    parser, registry = build_parser()
    return parser, registry, parser.parse_args(["gateway", *argv])


def test_gateway_flags_build_the_delay_lines_and_policy() -> None:
    _, _, args = _gateway_args(
        ["--delay", "0.25", "--jitter", "0.01", "--jitter-dist", "pareto", "--scale", "0.4"]
    )
    config = gateway_config(args)
    assert config.forward.delay_s == pytest.approx(0.125) and config.back.delay_s == pytest.approx(0.125)
    assert config.forward.distribution == "pareto" and config.forward.jitter_s == 0.01
    assert config.policy.scale_for(trial=0, rtt_s=None, now_s=0.0) == 0.4


def test_gateway_trace_is_split_between_directions(tmp_path: Path) -> None:
    trace = tmp_path / "trace.csv"
    trace.write_text("time_s,delay_s\n0,0.1\n5,0.7\n")
    _, _, args = _gateway_args(["--trace", str(trace)])
    config = gateway_config(args)
    assert config.forward.delay_at(1.0) == pytest.approx(0.05)
    assert config.back.delay_at(6.0) == pytest.approx(0.35)
    assert config.forward.nominal_s + config.back.nominal_s == pytest.approx(0.4)


def test_toml_supplies_defaults_and_flags_override(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "telescale.toml"
    config.write_text('[gateway]\ndelay = 0.5\npolicy = "schedule"\nschedule = "1.0,0.2"\n')
    parser, registry = build_parser()
    from teleop_core.cli import _apply_toml_defaults

    _apply_toml_defaults(registry["gateway"], "gateway", config)
    args = parser.parse_args(["gateway", "--schedule", "0.7"])
    assert args.delay == 0.5 and args.policy == "schedule" and args.schedule == "0.7"


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("[gateway]\ndelya = 0.5\n", "unknown option(s) ['delya']"),
        ("[gateway\n", "is not valid TOML"),
    ],
)
def test_bad_toml_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], toml: str, message: str
) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(toml)
    assert main(["gateway", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(config) in err[0]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["gateway", "--scale", "-1"], "scale must be in (0, 10]"),
        (["gateway", "--loss", "1.5"], "loss must be"),
        (["gateway", "--policy", "schedule", "--schedule", ""], "at least one scale"),
        (["gateway", "--session", "Bad/Name"], "session must be"),
        (["gateway", "--frame-rotation", "rpy:90"], "a rotation is 'w,x,y,z'"),
        (["follower", "--backend", "nope"], "unknown follower 'nope'; installed: cursor2d"),
        (["follower", "-o", "trials=many"], "Cursor2DConfig.trials"),
        (["follower", "-o", "colour=red"], "has no option ['colour']"),
        (["leader", "--device", "scripted", "-o", "path=/nonexistent.csv"], "/nonexistent.csv: cannot read"),
        (["leader", "--mode", "client"], "client mode needs --connect"),
        (["demo", "--trials", "0"], "--trials must be"),
        (["demo", "--follower", "nope"], "unknown follower 'nope'; installed: cursor2d"),
        (["gateway", "--config", "/nonexistent.toml"], "cannot read config /nonexistent.toml"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert message in err[0]


SHARED_2D = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "motionscaling" / "2d"


@pytest.mark.skipif(not SHARED_2D.is_dir(), reason=f"the published study data is not at {SHARED_2D}")
def test_import_published_tables_writes_a_readable_trials_table(tmp_path: Path) -> None:
    from modeling.trials import TRIAL_COLUMNS, read_trials

    out = tmp_path / "published.csv"
    assert main(["import", "motionscaling-tables", str(SHARED_2D), "--out", str(out)]) == 0
    frame = read_trials(out)
    assert list(frame.columns[: len(TRIAL_COLUMNS)]) == list(TRIAL_COLUMNS)
    # every metric_df.csv row of the seven users of the main design (lizzie1 is a pilot on another grid)
    assert frame.groupby("user").size().to_dict() == {
        "colin": 24,
        "jason": 28,
        "lizzie2": 22,
        "shreya": 24,
        "sujaan": 24,
        "xiao": 24,
        "yutong": 24,
    }


def test_import_raw_needs_a_user(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["import", "motionscaling", str(tmp_path), "--out", str(tmp_path / "x.csv")]) == 2
    assert "needs --user" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_leader_seed_flag_is_the_device_seed_and_a_device_without_one_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trajectory = tmp_path / "t.csv"
    trajectory.write_text("t_s,x,y\n0,0,0\n1,1,1\n")
    assert main(["leader", "--device", "scripted", "-o", f"path={trajectory}", "--seed", "3"]) == 2
    assert "has no option ['seed']" in capsys.readouterr().err


def test_toml_values_are_checked_against_the_choices(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "c.toml"
    config.write_text('[gateway]\npolicy = "adaptive"\n')
    assert main(["gateway", "--config", str(config)]) == 2
    assert "policy = 'adaptive' is not one of ['fixed', 'model', 'schedule']" in capsys.readouterr().err
