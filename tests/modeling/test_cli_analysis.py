"""The modeling subcommands, run through their own parser exactly as teleop_core.cli.main runs them."""

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from modeling_synthetic import synthetic_trials

from modeling.trials import write_trials
from teleop_core.cli import UserError, _config_parent, analysis


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser(prog="telescale")
    analysis.register(parser.add_subparsers(dest="command", required=True), _config_parent())
    args = parser.parse_args(argv)
    try:
        code = args.handler(args)
    except UserError as exc:  # what teleop_core.cli.main does with it
        print(f"telescale {args.command}: error: {exc}", file=sys.stderr)
        code = 2
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def trials(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "trials.csv"
    write_trials(synthetic_trials(4).to_dict("records"), path)
    return path


@pytest.fixture(scope="module")
def model_file(trials: Path) -> Path:
    out = trials.parent / "u0.model.json"
    parser = argparse.ArgumentParser()
    analysis.register(parser.add_subparsers(dest="command"), _config_parent())
    args = parser.parse_args(["fit", str(trials), "--user", "u0", "--metric", "wp", "--out", str(out)])
    assert args.handler(args) == 0
    return out


def test_fit_predict_optimal(model_file: Path, capsys):
    code, out, _ = run(["predict", str(model_file), "--latency", "0.3", "--scale", "0.4", "--json"], capsys)
    result = json.loads(out)
    assert code == 0 and result["dof"] > 2 and result["t_scale"] > 0 and result["mean"] == result["loc"]
    code, out, _ = run(["optimal", str(model_file), "--latency", "0.5", "--json"], capsys)
    result = json.loads(out)
    assert code == 0 and result["clamped"] is False
    assert sum(p["p_best"] for p in result["probabilities"]) == pytest.approx(1.0)
    code, out, err = run(["optimal", str(model_file), "--latency", "2.0", "--clamp"], capsys)
    assert code == 0 and "clamped to 0.75 s" in err and out.startswith("s*(0.75 s)")


def test_anova_json_terms(trials: Path, capsys):
    code, out, _ = run(["anova", str(trials), "--dv", "throughput", "--json"], capsys)
    assert code == 0
    assert [row["term"] for row in json.loads(out)] == ["latency", "scale", "latency:scale", "residual"]


def _bad_table(tmp_path: Path, edit) -> Path:
    frame = edit(synthetic_trials(3))
    path = tmp_path / "bad.csv"
    frame.to_csv(path, index=False)
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda f: f.drop(columns=["throughput"]), r"missing columns \['throughput'\]"),
        (
            lambda f: f.assign(scale=f["scale"].astype(object).where(f.index != 3, "abc")),
            "'scale' has non-numeric",
        ),
        (lambda f: f.assign(throughput=f["throughput"].where(f.index != 5, float("inf"))), "non-finite"),
        (
            lambda f: f[(f["user"] != "u0") | (f.index % 24 < 5)],
            r"user 'u0' \(5 points\): .*at least 7 points",
        ),
        (lambda f: f[(f["user"] != "u0") | (f["latency_s"] <= 0.25)], r"user 'u0' .*cannot identify"),
        (lambda f: f.assign(user="zz"), "unknown user 'u0'"),
    ],
)
def test_bad_tables_exit_2_with_one_line_and_no_output(tmp_path: Path, capsys, edit, message):
    bad = _bad_table(tmp_path, edit)
    out_file = tmp_path / "u0.model.json"
    argv = ["fit", str(bad), "--user", "u0", "--metric", "throughput", "--prior", "noninformative"]
    code, _, err = run([*argv, "--out", str(out_file)], capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert str(bad) in err
    assert re.search(message, err)
    assert not out_file.exists() and list(tmp_path.iterdir()) == [bad]


def test_bad_model_and_latency_exit_2(model_file: Path, tmp_path: Path, capsys):
    code, _, err = run(["predict", str(model_file), "--latency", "0.9", "--scale", "0.4"], capsys)
    assert code == 2 and "outside the range user 'u0' was trained on (0–0.75 s)" in err
    code, _, err = run(["optimal", str(model_file), "--latency", "nan"], capsys)
    assert code == 2 and "finite" in err
    broken = tmp_path / "broken.json"
    broken.write_text('{"format": "telescale-scale-model", "version": 0}')
    code, _, err = run(["optimal", str(broken), "--latency", "0.3"], capsys)
    assert code == 2 and str(broken) in err and "version 0" in err


def test_bad_arguments_exit_2(trials: Path, tmp_path: Path, capsys):
    out_file = tmp_path / "m.json"
    code, _, err = run(
        ["fit", str(trials), "--user", "u0", "--metric", "wp", "--w", "2", "--out", str(out_file)], capsys
    )
    assert code == 2 and "--w must be in [0, 1]" in err and not out_file.exists()
    code, _, err = run(["anova", str(trials), "--dv", "speed"], capsys)
    assert code == 2 and "no column 'speed'" in err
    code, _, err = run(["analyze", str(trials), "--out", str(tmp_path / "results"), "--jobs", "0"], capsys)
    assert code == 2 and "--jobs must be ≥ 1, got 0" in err and not (tmp_path / "results").exists()
    code, _, err = run(
        ["fit", str(tmp_path / "absent.csv"), "--user", "u0", "--metric", "wp", "--out", str(out_file)],
        capsys,
    )
    assert code == 2 and "no such file" in err


def test_louo_and_analyze(trials: Path, tmp_path: Path, capsys):
    code, out, _ = run(["louo", str(trials), "--metric", "throughput", "--repeats", "3"], capsys)
    lines = out.strip().splitlines()
    assert code == 0 and lines[0].startswith("n_train,metric,mse_informative,mse_noninformative")
    assert len(lines) == 1 + 22
    out_dir = tmp_path / "results"
    code, out, _ = run(["analyze", str(trials), "--out", str(out_dir), "--repeats", "2"], capsys)
    assert code == 0
    names = {p.name for p in out_dir.iterdir()}
    assert {"anova_wp.csv", "ttests_total_error.csv", "louo_mse.png", "heatmap_u0.png", "ttests.png"} <= names
    assert {"optimal_scale_vs_latency.png", "rm_anova_throughput.csv", "optimal_scales.csv"} <= names
    assert {"mixed_wp.csv", "mixed_throughput.csv", "optimal_scale_probabilities.csv"} <= names
    mixed = pd.read_csv(out_dir / "mixed_wp.csv")
    assert list(mixed["kind"].unique()) == ["wald", "fixed", "variance"]
    assert (
        "mixed model (random intercept per user, REML) on all 4 users" in (out_dir / "notes.txt").read_text()
    )
    optimal = pd.read_csv(out_dir / "optimal_scales.csv")
    assert (optimal["s_star_q05"] <= optimal["s_star_model"]).all()
    assert (optimal["s_star_model"] <= optimal["s_star_q95"]).all()
    assert optimal["p_best_model"].between(0, 1).all()
    p_best = pd.read_csv(out_dir / "optimal_scale_probabilities.csv")
    np.testing.assert_allclose(p_best.groupby(["user", "latency_s"])["p_best"].sum(), 1.0)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".results")]  # staging removed


def test_prior_fit_show_and_fit_against_it(trials: Path, tmp_path: Path, capsys):
    prior_file = tmp_path / "prior.json"
    argv = ["prior", "fit", str(trials), "--users", "u1", "u2", "u3", "--out", str(prior_file)]
    code, out, _ = run(argv, capsys)
    assert code == 0 and out.startswith(f"wrote {prior_file}: trials.csv (3 users), task cursor2d, metric wp")
    code, out, _ = run(["prior", "show", str(prior_file), "--json"], capsys)
    summary = json.loads(out)
    assert code == 0 and summary["users"] == ["u1", "u2", "u3"] and summary["w"] == 0.5
    assert [row["latency_s"] for row in summary["optimal"]] == [0.0, 0.25, 0.5, 0.75]
    code, out, _ = run(["prior", "show", "default"], capsys)
    assert code == 0 and "published MotionScaling 2D data (7 users)" in out and "0.75 s: " in out
    model_file = tmp_path / "u0.model.json"
    argv = ["fit", str(trials), "--user", "u0", "--metric", "wp", "--prior-file", str(prior_file)]
    code, out, _ = run([*argv, "--out", str(model_file)], capsys)
    assert code == 0 and f"population prior {prior_file}" in out
    model = json.loads(model_file.read_text())
    assert model["prior"]["kind"] == "population" and model["prior"]["users"] == ["u1", "u2", "u3"]
    assert model["task"] == "cursor2d" and model["n_points"] == 24


def test_prior_errors_exit_2_with_one_line(trials: Path, tmp_path: Path, capsys):
    prior_file = tmp_path / "prior.json"
    code, _, err = run(["prior", "fit", str(trials), "--users", "u1", "--out", str(prior_file)], capsys)
    assert code == 2 and "at least 2 users, the table has 1 (u1)" in err and not prior_file.exists()
    prior_fit = ["prior", "fit", str(trials), "--out", str(prior_file), "--users"]
    code, _, err = run([*prior_fit, "u1", "zed"], capsys)
    assert code == 2 and "no user(s) zed; the table has u0, u1, u2, u3" in err
    assert run([*prior_fit, "u1", "u2"], capsys)[0] == 0
    model_file = tmp_path / "m.json"
    fit = ["fit", str(trials), "--user", "u0", "--out", str(model_file), "--prior-file", str(prior_file)]
    for extra, message in (
        (["--metric", "throughput"], "is a prior for metric 'wp', not --metric throughput"),
        (["--metric", "wp", "--task", "psm-mujoco"], "is a prior for task 'cursor2d', not --task psm-mujoco"),
        (["--metric", "wp", "--w", "0.3"], "WP with w = 0.5, not --w 0.3"),
        (["--metric", "wp", "--prior", "noninformative"], "--prior noninformative and --prior-file exclude"),
    ):
        code, _, err = run([*fit, *extra], capsys)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not model_file.exists()
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_text('{"format": "telescale-population-prior", "version": 1}')
    code, _, err = run(["prior", "show", str(corrupt)], capsys)
    assert code == 2 and f"{corrupt}: malformed population prior (missing field" in err
    code, _, err = run([*fit[:-1], str(tmp_path / "absent.json"), "--metric", "wp"], capsys)
    assert code == 2 and "absent.json: no such population prior file" in err


def test_scale_feature_flags(trials: Path, tmp_path: Path, capsys):
    from modeling.bpr import SCALE_FEATURES

    assert analysis.SCALE_FEATURES == SCALE_FEATURES  # the CLI's copy, kept so startup needs no numpy
    fit = ["fit", str(trials), "--user", "u0", "--metric", "wp"]
    log_model = tmp_path / "u0.log.model.json"
    assert run([*fit, "--scale-feature", "log", "--out", str(log_model)], capsys)[0] == 0
    assert json.loads(log_model.read_text())["feature_scaling"]["scale_feature"] == "log"
    code, out, _ = run(["predict", str(log_model), "--latency", "0.3", "--scale", "0.4", "--json"], capsys)
    assert code == 0 and json.loads(out)["dof"] > 2
    code, _, err = run(["predict", str(log_model), "--latency", "0.3", "--scale", "0"], capsys)
    assert code == 2 and "log scale feature needs --scale > 0, got 0" in err
    prior_file = tmp_path / "log_prior.json"
    argv = ["prior", "fit", str(trials), "--users", "u1", "u2", "u3", "--scale-feature", "log"]
    assert run([*argv, "--out", str(prior_file)], capsys)[0] == 0
    code, out, _ = run(["prior", "show", str(prior_file)], capsys)
    assert code == 0 and "(log scale feature)" in out
    against = [*fit, "--prior-file", str(prior_file), "--out", str(tmp_path / "m.json")]
    assert run(against, capsys)[0] == 0  # no flag needed: the prior's feature
    assert json.loads((tmp_path / "m.json").read_text())["feature_scaling"]["scale_feature"] == "log"
    code, _, err = run([*against, "--scale-feature", "linear"], capsys)
    assert code == 2 and "the log scale feature, not --scale-feature linear" in err
    louo = ["louo", str(trials), "--metric", "wp", "--repeats", "2", "--scale-feature", "log"]
    code, out, _ = run(louo, capsys)
    assert code == 0 and out.startswith("n_train,metric,mse_informative")
