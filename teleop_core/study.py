"""``telescale study run``: one participant through a study plan, trial by trial, resumable.

A participant's study lives in ``DIR/P/``, and its files are its state:

- ``study.json``: what the study is (participant, plan with its seed and cells, operator, follower,
  metric, population prior, creation time, Telescale version), written once;
- ``practice.csv`` and ``trials.csv``: one row per finished trial, rewritten atomically after each
  one, so a row means the trial is finished and its recording closed;
- ``recordings/NNN_<practice|trial>_<cell>.mcap``: one recording per trial, NNN its number in the
  session: ``Trial.index``, from 0, practice first, as the ``trial`` column, the recording's metadata,
  the follower's own events (started with ``first_trial``) and the offline ``simulate-study`` number
  it. A recording no row names is a trial cut off mid-way: the next run keeps it as
  ``….interrupted.mcap`` and runs the trial again; an aborted trial's is kept as ``….aborted.mcap``.

At the end of the plan the participant's model is fitted against the population prior and written
to ``DIR/P.model.json`` (a model file already there is kept as ``P.model.previous[-n].json``) with
a one-page report ``DIR/P.report.png``.

The runner opens one loopback hub for the session, as the demo does. Each trial is a recorder, a
follower that runs one trial of the task, and a gateway with the cell's delay and scale; the row is
the follower's own trial_end with the live gateway's delay, plus the plan's cell. The runner stops
the follower itself once the trial_end is in rather than passing ``--exit-when-done``: such a
follower (which lets its last messages drain for ``EXIT_DRAIN_S`` before closing) would exit on its
own right after its trial_end, and the wait for the trial would have to tell that exit from a
follower that died. The mouse leader (a person at a window) stays up for the whole session: a
window that closed and reopened every trial would be bad for a participant. The simulated operator is started with each
trial instead: it counts its clicks against the follower's count as first seen, so a persistent
one waits forever for the clicks of the previous follower once a new one starts at 0.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import re
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata, resources
from pathlib import Path
from typing import Any, Literal, NoReturn

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from modeling.calibration import AdaptivePlan
from modeling.figures import participant_report
from modeling.plans import (
    DEFAULT_PRACTICE,
    PAPER_LATENCIES_S,
    PAPER_SCALES,
    Cell,
    FixedOrderPlan,
    Plan,
    Trial,
    make_plan,
    next_trial,
    participant_seed,
)
from modeling.population import DEFAULT_PRIOR_FILE, PopulationPrior, PriorFileError, fit_participant
from modeling.trials import TRIAL_COLUMNS, TrialsTableError, read_trials, write_text_atomic, write_trials
from teleop_core import keys, plugins
from teleop_core.bus import Bus, BusConfig, open_bus
from teleop_core.clock import stop_on_signals
from teleop_core.demo import (
    ProcessGroup,
    follower_command,
    free_tcp_port,
    gateway_command,
    loopback_role_args,
    option_args,
    sim_operator_args,
    start_recorder,
    telescale_command,
)
from teleop_core.messages import GatewayStatus, MessageError, TaskEvent, decode
from teleop_core.session import TrialCollector

log = logging.getLogger(__name__)

STUDY_FORMAT = "telescale-study"
STUDY_VERSION = 1
MAX_PRACTICE = 20
_PARTICIPANT = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
# the follower options the runner sets itself, per trial
_RUNNER_FOLLOWER_OPTIONS = frozenset({"trials", "seed", "first_trial"})
# columns added to the follower's row: the plan's view of the trial, beside the live measurement
PLAN_COLUMNS: tuple[str, ...] = ("practice", "cell_latency_s", "cell_scale", "target_seed", "recording")
_SET_ASIDE = re.compile(r"\.(interrupted|aborted|failed)(-\d+)?\.mcap$")


class StudyError(ValueError):
    """A study that cannot start or continue as asked; the message says why and what to do."""


# ------------------------------------------------------------------------------------- pure parts


@dataclass(frozen=True)
class Operator:
    """Who moves the leader: a person at the mouse window, or the simulated operator of a seed."""

    kind: Literal["mouse", "sim"]
    seed: int | None = None

    @classmethod
    def parse(cls, text: str) -> Operator:
        if text == "mouse":
            return cls("mouse")
        kind, sep, seed = text.partition(":")
        if kind == "sim" and sep and re.fullmatch(r"\d+", seed):
            return cls("sim", int(seed))
        raise StudyError(f"--operator must be mouse or sim:SEED (e.g. sim:3), got {text!r}")

    def __str__(self) -> str:
        return "mouse" if self.kind == "mouse" else f"sim:{self.seed}"

    def leader_args(self, task_dims: int, options: Sequence[str] = ()) -> list[str]:
        """The ``telescale leader`` arguments of this operator (``options``: extra ``-o KEY=VALUE``)."""
        if self.kind == "mouse":
            return ["leader", "--device", "mouse", *option_args(options)]
        return sim_operator_args(self.seed, task_dims, options)


def check_participant(participant: str) -> str:
    """A participant id names files: letters, digits, ``_ . -``, starting with a letter or digit."""
    if not _PARTICIPANT.fullmatch(participant):
        raise StudyError(
            f"--participant must be 1-64 characters of letters, digits, '_', '.' or '-' starting with a "
            f"letter or digit (it names the study's files), got {participant!r}"
        )
    return participant


def practice_cells(count: int) -> tuple[Cell, ...]:
    """``count`` practice trials: the default block, repeated from its start if more are asked."""
    if not 0 <= count <= MAX_PRACTICE:
        raise StudyError(f"--practice must be in [0, {MAX_PRACTICE}], got {count}")
    return tuple(DEFAULT_PRACTICE[i % len(DEFAULT_PRACTICE)] for i in range(count))


def build_grid(latencies_s: Sequence[float], scales: Sequence[float]) -> tuple[Cell, ...]:
    """Every latency with every scale, latency-major (the paper's grid by default)."""
    for name, values in (("--latencies", latencies_s), ("--scales", scales)):
        if not values:
            raise StudyError(f"{name} needs at least one value")
        if len(set(values)) != len(values):
            raise StudyError(f"{name} has a value twice: {','.join(f'{v:g}' for v in values)}")
    try:
        return tuple(Cell(d, s) for d in latencies_s for s in scales)
    except ValueError as exc:
        raise StudyError(str(exc)) from None


def recording_name(trial: Trial) -> str:
    """``006_trial_l0.5s0.2.mcap``: the trial's number in the session (``Trial.index``), its kind and cell."""
    return f"{trial.index:03d}_{'practice' if trial.practice else 'trial'}_{trial.cell.label()}.mcap"


def describe_trial(trial: Trial) -> str:
    return f"{'practice ' if trial.practice else ''}trial {trial.index} ({trial.cell.label()})"


def study_row(measured: Mapping[str, Any], trial: Trial, recording: str) -> dict[str, Any]:
    """The table row of a finished trial: the live measurement, numbered in the session, with its cell."""
    plan_values = (int(trial.practice), trial.cell.latency_s, trial.cell.scale, trial.target_seed, recording)
    return {**measured, "trial": trial.index, **dict(zip(PLAN_COLUMNS, plan_values, strict=True))}


def missing_values(row: Mapping[str, Any]) -> list[str]:
    """The standard columns a row has no finite value in (the trials table needs every one)."""
    missing = []
    for column in TRIAL_COLUMNS[1:]:
        value = row.get(column)
        if not isinstance(value, int | float) or not math.isfinite(value):
            missing.append(column)
    return missing


@dataclass(frozen=True)
class StudySettings:
    """What a study is; a resumed study must be run with the same settings."""

    participant: str
    plan: dict[str, Any]  # the plan's to_json(): name, seed, practice, cells (or grid, budget, …)
    operator: str
    follower: str
    follower_options: dict[str, str]
    metric: str
    prior: dict[str, Any]  # path (None: the shipped prior) and source
    created: str = field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    telescale_version: str = field(default_factory=lambda: _version())

    # what a resumed run is compared on (not when or by which version the study was created)
    COMPARED = ("participant", "plan", "operator", "follower", "follower_options", "metric", "prior")

    def to_json(self) -> dict[str, Any]:
        return {"format": STUDY_FORMAT, "version": STUDY_VERSION, **dataclasses.asdict(self)}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> StudySettings:
        if obj.get("format") != STUDY_FORMAT or obj.get("version") != STUDY_VERSION:
            raise ValueError(
                f"not a Telescale study file (expected format {STUDY_FORMAT!r} version {STUDY_VERSION}, got "
                f"{obj.get('format')!r} version {obj.get('version')!r})"
            )
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(names - set(obj))
        if missing:
            raise ValueError(f"missing field(s) {missing}")
        return cls(**{name: obj[name] for name in names})

    def differences(self, current: StudySettings) -> list[str]:
        """One phrase per setting ``current`` gives otherwise than this (saved) study."""
        saved, now = _plain(self.to_json()), _plain(current.to_json())
        found = []
        for name in self.COMPARED:
            if isinstance(saved[name], dict) and isinstance(now[name], dict) and name != "follower_options":
                keys = sorted(set(saved[name]) | set(now[name]))
                found += [
                    _difference(f"{name}.{key}", saved[name].get(key), now[name].get(key))
                    for key in keys
                    if saved[name].get(key) != now[name].get(key)
                ]
            elif saved[name] != now[name]:
                found.append(_difference(name, saved[name], now[name]))
        return found


def _plain(value: Any) -> Any:
    """As JSON gives it back (tuples become lists, numpy floats plain ones), so saved == now compares."""
    return json.loads(json.dumps(value))


def _difference(name: str, saved: Any, now: Any) -> str:
    return f"{name} is {_short(saved)} in study.json but {_short(now)} now"


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else f"{text[:57]}…"


def _version() -> str:
    try:
        return metadata.version("telescale")
    except metadata.PackageNotFoundError:
        return "unknown"


# ------------------------------------------------------------------------------------ the folder


class StudyFolder:
    """``DIR/P``: the study's settings, its two tables and its recordings (see the module)."""

    def __init__(self, out_dir: Path, participant: str) -> None:
        self.participant = participant
        self.root = out_dir / participant
        self.settings_file = self.root / "study.json"
        self.trials_file = self.root / "trials.csv"
        self.practice_file = self.root / "practice.csv"
        self.recordings = self.root / "recordings"
        self.model_file = out_dir / f"{participant}.model.json"
        self.report_file = out_dir / f"{participant}.report.png"

    def read_settings(self) -> StudySettings | None:
        """The saved settings; None for a folder that does not exist or is empty."""
        if not self.settings_file.exists():
            if self.root.exists() and any(self.root.iterdir()):
                raise StudyError(
                    f"{self.root} exists but is not a study folder (no study.json); use another --out"
                )
            return None
        try:
            return StudySettings.from_json(json.loads(self.settings_file.read_text()))
        except (OSError, ValueError, TypeError) as exc:
            raise StudyError(f"{self.settings_file}: cannot read the study's settings: {exc}") from None

    def create(self, settings: StudySettings) -> None:
        self.recordings.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.settings_file, json.dumps(settings.to_json(), indent=1) + "\n")

    def rows(self, practice: bool) -> list[dict[str, Any]]:
        """The finished (practice) trials' rows, validated, in the order they ran."""
        path = self.practice_file if practice else self.trials_file
        if not path.exists():
            return []
        try:
            return read_trials(path).to_dict("records")
        except TrialsTableError as exc:
            raise StudyError(f"the study's table is damaged: {exc}") from None

    def add_row(self, row: Mapping[str, Any], *, practice: bool) -> None:
        """Rewrite the table with ``row`` added; the rows already there keep their text to the byte."""
        path = self.practice_file if practice else self.trials_file
        old: list[dict[str, Any]] = []
        if path.exists():
            with path.open(newline="") as handle:
                old = list(csv.DictReader(handle))
        write_trials([*old, row], path)

    def recording(self, trial: Trial) -> Path:
        return self.recordings / recording_name(trial)

    def set_aside(self, path: Path, why: Literal["interrupted", "aborted", "failed"]) -> Path | None:
        """Rename a recording that is not a finished trial's to ``….<why>[-n].mcap``; returns the new path.

        None when there is no file: a recorder that died before creating it.
        """
        return keep_as(path, why)

    def set_aside_unfinished(self) -> list[Path]:
        """Set aside as interrupted every recording that no row names; returns their new paths."""
        if not self.recordings.is_dir():
            return []
        finished = {str(row.get("recording")) for practice in (True, False) for row in self.rows(practice)}
        unfinished = sorted(
            p
            for p in self.recordings.glob("*.mcap")
            if p.name not in finished and not _SET_ASIDE.search(p.name)
        )
        kept = (self.set_aside(path, "interrupted") for path in unfinished)
        return [path for path in kept if path is not None]


def keep_as(path: Path, tag: str) -> Path | None:
    """Rename ``x.ext`` to ``x.<tag>.ext`` (``x.<tag>-2.ext``, … if taken) so nothing is overwritten.

    Returns the new path, or None when ``path`` does not exist.
    """
    target = path.with_name(f"{path.stem}.{tag}{path.suffix}")
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.stem}.{tag}-{n}{path.suffix}")
    try:
        path.rename(target)
    except FileNotFoundError:  # the caller says what it means (a recorder that died before writing)
        return None
    return target


# ----------------------------------------------------------------------------------- the runner


@dataclass(frozen=True)
class StudyConfig:
    out_dir: Path
    participant: str
    operator: Operator
    plan: str = "paper-2d"
    budget: int | None = None
    practice: int = len(DEFAULT_PRACTICE)
    latencies_s: tuple[float, ...] = PAPER_LATENCIES_S
    scales: tuple[float, ...] = PAPER_SCALES
    follower: str = "cursor2d"
    follower_options: tuple[str, ...] = ()  # KEY=VALUE of the follower backend's config
    leader_options: tuple[str, ...] = ()  # KEY=VALUE of the leader device's config (not part of the study)
    metric: str | None = None  # None: the prior's
    prior: Path | None = None  # None: the population prior shipped with Telescale
    resume: bool = False
    max_trials: int | None = None
    trial_timeout_s: float = 900.0
    log_level: str = "INFO"

    def __post_init__(self) -> None:
        if self.max_trials is not None and self.max_trials < 1:
            raise StudyError(f"--max-trials must be ≥ 1, got {self.max_trials}")
        if not self.trial_timeout_s > 0:
            raise StudyError(f"--trial-timeout-s must be > 0, got {self.trial_timeout_s}")


@dataclass(frozen=True)
class Study:
    """A study ready to run: its folder, plan, prior and settings, every input checked."""

    config: StudyConfig
    folder: StudyFolder
    plan: Plan
    prior: PopulationPrior
    settings: StudySettings
    task_dims: int


def load_prior(path: Path | None, *, follower: str, metric: str | None) -> PopulationPrior:
    """The population prior, checked against the follower's task and the metric asked for."""
    try:
        prior = PopulationPrior.resolve(path)
    except PriorFileError as exc:
        raise StudyError(f"--prior-file: {exc}") from None
    name = "the shipped population prior" if path is None else f"the prior {path}"
    if prior.task != follower:
        raise StudyError(
            f"{name} is for the {prior.task} task, not the {follower} follower: pass --prior-file FILE fitted on "
            f"{follower} trials ('telescale prior fit TRIALS.csv --task {follower} --out FILE')"
        )
    if metric is not None and prior.metric != metric:
        raise StudyError(
            f"{name} is for the metric {prior.metric}, not {metric}: pass --metric {prior.metric}, or "
            f"--prior-file FILE fitted for {metric} ('telescale prior fit TRIALS.csv --metric {metric} --out FILE')"
        )
    return prior


def default_prior_path() -> str:
    """Where the shipped population prior is (for a message; ``PopulationPrior.default()`` reads it)."""
    return str(resources.files("modeling") / "data" / DEFAULT_PRIOR_FILE)


def open_study(config: StudyConfig) -> Study:
    """Check every input (before the first trial, not after the last) and create or reopen the folder."""
    participant = check_participant(config.participant)
    try:
        backend = plugins.load(plugins.FOLLOWERS, config.follower)
        options = plugins.parse_options(config.follower_options)
        taken = sorted(_RUNNER_FOLLOWER_OPTIONS & set(options))
        if taken:
            raise StudyError(f"--follower-option {taken[0]} is set by the study runner for each trial")
        plugins.make_config(backend.config_class, {**options, "trials": 1, "seed": 0, "first_trial": 0})
        leader = plugins.load(plugins.LEADERS, "mouse" if config.operator.kind == "mouse" else "sim-operator")
        plugins.make_config(leader.config_class, plugins.parse_options(config.leader_options))
    except ValueError as exc:  # a StudyError too: one line either way
        raise StudyError(str(exc)) from None
    prior = load_prior(config.prior, follower=config.follower, metric=config.metric)
    practice, grid = practice_cells(config.practice), build_grid(config.latencies_s, config.scales)
    try:
        plan = make_plan(
            config.plan,
            seed=participant_seed(participant),
            practice=practice,
            grid=grid,
            budget=config.budget,
            prior=prior,
        )
    except ValueError as exc:
        budget = "" if config.budget is None else f" --budget {config.budget}"
        raise StudyError(f"--plan {config.plan}{budget}: {exc}") from None
    settings = StudySettings(
        participant=participant,
        plan=plan.to_json(),
        operator=str(config.operator),
        follower=config.follower,
        follower_options={key: str(value) for key, value in options.items()},
        metric=prior.metric,
        prior={"path": None if config.prior is None else str(config.prior.resolve()), "source": prior.source},
    )
    folder = StudyFolder(config.out_dir, participant)
    saved = folder.read_settings()
    if saved is None:
        folder.create(settings)
        log.info(
            "study of %s in %s: plan %s (seed %d), operator %s",
            participant,
            folder.root,
            plan.name,
            plan.seed,
            config.operator,
        )
        return Study(config, folder, plan, prior, settings, backend.task_dims)
    finished = len(folder.rows(practice=True)) + len(folder.rows(practice=False))
    if finished and not config.resume:
        raise StudyError(
            f"{folder.root} already holds {finished} finished trial{'s' if finished != 1 else ''} of "
            f"{participant}: pass --resume to continue that study, or give another --participant"
        )
    differences = saved.differences(settings)
    if differences:
        where = (
            f"--resume: this command's settings differ from the study in {folder.root}"
            if config.resume
            else f"this command's settings differ from the study already started in {folder.root} (no trial "
            "finished yet)"
        )
        raise StudyError(
            f"{where}: {'; '.join(differences)}. Run it with the flags that study was started with, or give "
            "another --participant or --out"
        )
    for path in folder.set_aside_unfinished():
        log.warning("kept the recording of an interrupted trial as %s; that trial runs again", path)
    return Study(config, folder, plan, prior, saved, backend.task_dims)


def plan_from_json(obj: Mapping[str, Any]) -> Plan:
    """The plan a study.json holds (for ``telescale study status``)."""
    if obj["name"] == "adaptive":
        return AdaptivePlan.from_json(dict(obj))
    return FixedOrderPlan(
        tuple(Cell.from_json(c) for c in obj["cells"]),
        int(obj["seed"]),
        tuple(Cell.from_json(c) for c in obj["practice"]),
        str(obj["name"]),
    )


def study_status(out_dir: Path, participant: str) -> list[str]:
    """Lines saying how far the study of ``participant`` in ``out_dir`` is."""
    folder = StudyFolder(out_dir, check_participant(participant))
    settings = folder.read_settings()
    if settings is None:
        raise StudyError(f"no study of {participant} in {out_dir} (no {folder.settings_file})")
    plan = plan_from_json(settings.plan)
    practice, measured = folder.rows(practice=True), folder.rows(practice=False)
    trial = next_trial(plan, practice_done=len(practice), measured=measured)
    set_aside = sorted(p.name for p in folder.recordings.glob("*.mcap") if _SET_ASIDE.search(p.name))
    lines = [
        f"study of {participant} in {folder.root} (created {settings.created}, Telescale {settings.telescale_version})",
        f"plan {plan.name}, seed {plan.seed}; operator {settings.operator}; follower {settings.follower}; "
        f"metric {settings.metric}; prior {settings.prior['source']}",
        f"practice: {len(practice)} of {len(plan.practice)} done",
        f"trials: {len(measured)} of {plan.planned_trials} done",
    ]
    if trial is not None:
        lines.append(f"next: {describe_trial(trial)}")
    elif folder.model_file.exists():
        lines.append(f"complete: model {folder.model_file}, report {folder.report_file}")
    else:
        lines.append("next: the model fit (run the same command with --resume)")
    if set_aside:
        lines.append(f"set aside (not trials of the table): {', '.join(set_aside)}")
    return lines


class _Stopped(Exception):
    """The session ends before its plan does; the message is its one line."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class TrialWatch:
    """What the bus says of the trial under way: the follower's row once it ends it, or an abort."""

    def __init__(self, participant: str) -> None:
        self.collector = TrialCollector(participant)
        self.row: dict[str, Any] | None = None
        self.aborted = False
        self.settled = threading.Event()
        self._lock = threading.Lock()

    def on_event(self, event: TaskEvent) -> None:
        with self._lock:
            if event.kind == "trial_abort":
                self.aborted = self.row is None  # an abort after the trial's end changes nothing
            elif self.row is None:
                self.row = self.collector.on_event(event)
            if self.aborted or self.row is not None:
                self.settled.set()

    def on_status(self, status: GatewayStatus) -> None:
        with self._lock:
            self.collector.on_status(status)


class StudyRunner:
    """Runs a study's remaining trials as processes over one loopback hub, then fits the model."""

    def __init__(self, study: Study, stop: threading.Event) -> None:
        self.study = study
        self.stop = stop
        self.session = f"study-{os.getpid()}"
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        # the roles' INFO lines (four startups a trial) would bury the study's own progress
        level = "DEBUG" if study.config.log_level == "DEBUG" else "WARNING"
        self.common = [*loopback_role_args(self.session, self.endpoint), "--log-level", level]
        self.watch = TrialWatch(study.settings.participant)
        self.practice_rows = study.folder.rows(practice=True)
        self.measured_rows = study.folder.rows(practice=False)
        self.running: Trial | None = None  # the trial whose processes are up; None between trials
        self._recorders_started = 0

    @property
    def finished(self) -> int:
        return len(self.practice_rows) + len(self.measured_rows)

    def next_trial(self) -> Trial | None:
        return next_trial(self.study.plan, practice_done=len(self.practice_rows), measured=self.measured_rows)

    def run(self) -> int:
        """0 when the plan is done and the model fitted (or a ``--max-trials`` break), 1 on a failure
        (a process or the operator's window gone, the fit failed), 130 when stopped by a signal."""
        config, plan = self.study.config, self.study.plan
        hub = BusConfig(session=self.session, listen=(self.endpoint,), multicast_scouting=False)
        trial = self.next_trial()
        ran = 0
        try:
            with (
                open_bus(hub) as bus,
                ProcessGroup() as session_group,
                logging_redirect_tqdm(),
                tqdm(
                    total=len(plan.practice) + plan.planned_trials,
                    initial=self.finished,
                    desc=self.study.settings.participant,
                    unit="trial",
                    disable=None,  # a progress bar on a terminal only, not in a log file
                ) as progress,
            ):
                bus.subscribe(keys.task_events(self.session), self._on_event)
                bus.subscribe(keys.gateway_status(self.session), self._on_status)
                if config.operator.kind == "mouse":
                    leader = config.operator.leader_args(self.study.task_dims, config.leader_options)
                    session_group.start("leader", telescale_command(*leader, *self.common))
                while trial is not None:
                    if config.max_trials is not None and ran == config.max_trials:
                        log.info(
                            "session break after %d trials, as --max-trials asked: %s", ran, self._saved()
                        )
                        return 0
                    row = self._run_trial(bus, session_group, trial)
                    if row is not None:
                        ran += 1
                        progress.update(1)
                        progress.set_postfix_str(f"{trial.cell.label()}: {row['throughput']:.2f} bit/s")
                        trial = self.next_trial()
                    if self.stop.is_set():
                        raise KeyboardInterrupt
        except KeyboardInterrupt:
            # the stop may come between trials: name the one under way, not the next one
            where = " between trials" if self.running is None else f" during {describe_trial(self.running)}"
            log.warning("study interrupted%s; stopped every process it started; %s", where, self._saved())
            return 130
        except _Stopped as stopped:
            log.error("%s", stopped)
            return stopped.exit_code
        return self._fit()

    def _saved(self) -> str:
        n = self.finished
        return (
            f"{n} finished trial{'s are' if n != 1 else ' is'} saved in {self.study.folder.root}; "
            "run the same command with --resume to continue"
        )

    def _on_event(self, key: str, payload: bytes) -> None:
        try:
            self.watch.on_event(decode(payload, TaskEvent))
        except MessageError:
            return

    def _on_status(self, key: str, payload: bytes) -> None:
        try:
            self.watch.on_status(decode(payload, GatewayStatus))
        except MessageError:
            return

    def _run_trial(self, bus: Bus, session_group: ProcessGroup, trial: Trial) -> dict[str, Any] | None:
        """Run one trial; its row once saved, None when the operator aborted it (it runs again)."""
        config, folder = self.study.config, self.study.folder
        path = folder.recording(trial)
        self.watch = watch = TrialWatch(self.study.settings.participant)
        self.running = trial
        self._recorders_started += 1
        log.info("%s: starting", describe_trial(trial))
        # numbered from first_trial, the follower's events carry the session's number of the trial
        follower_options = [
            *config.follower_options,
            "trials=1",
            f"seed={trial.target_seed}",
            f"first_trial={trial.index}",
        ]
        # the recorder is stopped last, once the roles have exited: it records to their very end
        with ProcessGroup(last={"recorder"}) as group:
            recorder_id = f"recorder-{self._recorders_started}"
            if not start_recorder(
                group, bus, path, self._meta(trial), self.common, self.stop, recorder_id=recorder_id
            ):
                raise _Stopped(f"the recorder did not start for {describe_trial(trial)}; {self._saved()}", 1)
            group.start("follower", follower_command(config.follower, follower_options, self.common))
            group.start(
                "gateway", gateway_command(self.common, delay_s=trial.cell.latency_s, scale=trial.cell.scale)
            )
            if config.operator.kind == "sim":
                leader = config.operator.leader_args(self.study.task_dims, config.leader_options)
                group.start("leader", telescale_command(*leader, *self.common))
            self._wait(watch, group, session_group, trial)
        self.running = None  # its processes are stopped: whatever comes next, it is not under way
        if watch.row is None:
            kept = _kept(folder.set_aside(path, "aborted"))
            log.warning("%s aborted by the operator; %s; it runs again", describe_trial(trial), kept)
            return None
        if watch.row["trial"] != trial.index:
            self._fail(
                trial,
                path,
                f"the follower numbered it trial {watch.row['trial']} (first_trial={trial.index})",
            )
        row = study_row(watch.row, trial, path.name)
        missing = missing_values(row)
        if missing:
            self._fail(trial, path, f"it ended without a value for {', '.join(missing)}")
        folder.add_row(row, practice=trial.practice)
        (self.practice_rows if trial.practice else self.measured_rows).append(row)
        log.info(
            "%s done: throughput %.2f bit/s, total error %.1f, %d clutches (measured %.3g s round trip, scale %.3g)",
            describe_trial(trial),
            row["throughput"],
            row["total_error"],
            row["clutches"],
            row["latency_s"],
            row["scale"],
        )
        return row

    def _fail(self, trial: Trial, path: Path, why: str) -> NoReturn:
        """Set the trial's recording aside as failed and stop the session, saying ``why``."""
        kept = _kept(self.study.folder.set_aside(path, "failed"))
        raise _Stopped(f"{describe_trial(trial)} cannot be saved: {why} ({kept}); {self._saved()}", 1)

    def _wait(
        self, watch: TrialWatch, group: ProcessGroup, session_group: ProcessGroup, trial: Trial
    ) -> None:
        """Until the trial ends or is aborted; raises ``_Stopped`` when a process or the window is gone."""
        deadline_s = time.monotonic() + self.study.config.trial_timeout_s
        while not watch.settled.wait(0.2):
            if self.stop.is_set():
                raise KeyboardInterrupt
            leader_exit = session_group.dead().get("leader")  # the mouse leader, up for the session
            if leader_exit is not None:
                # closing the window ends it normally; any other code is a failure (no display, …)
                gone = (
                    "the operator's window was closed"
                    if leader_exit == 0
                    else f"the mouse leader exited with code {leader_exit} (see its error above)"
                )
                raise _Stopped(f"{gone} during {describe_trial(trial)}; {self._saved()}", 1)
            dead = group.dead()
            if dead:
                exits = " and ".join(f"the {name} exited with code {code}" for name, code in dead.items())
                raise _Stopped(f"{exits} during {describe_trial(trial)}; {self._saved()}", 1)
            if time.monotonic() > deadline_s:
                raise _Stopped(
                    f"{describe_trial(trial)} did not end within --trial-timeout-s "
                    f"{self.study.config.trial_timeout_s:g}; {self._saved()}",
                    1,
                )

    def _meta(self, trial: Trial) -> dict[str, object]:
        settings, plan = self.study.settings, self.study.plan
        return {
            "user": settings.participant,
            "plan": plan.name,
            "plan_seed": plan.seed,
            "trial": trial.index,
            "practice": trial.practice,
            "latency_s": trial.cell.latency_s,
            "scale": trial.cell.scale,
            "target_seed": trial.target_seed,
            "operator": settings.operator,
            "follower": settings.follower,
        }

    def _fit(self) -> int:
        folder, settings, prior = self.study.folder, self.study.settings, self.study.prior
        frame = read_trials(folder.trials_file)
        try:
            model = fit_participant(frame, settings.participant, prior)
            # it may be another study's (the same participant id under the same DIR): never overwrite one
            previous = keep_as(folder.model_file, "previous") if folder.model_file.exists() else None
            if previous is not None:
                log.warning("kept the model file that was already there as %s", previous)
            model.save(folder.model_file)
            participant_report(frame, model, folder.report_file, prior=prior)
        except (ValueError, OSError) as exc:
            prior_file = settings.prior["path"] or default_prior_path()
            log.error(
                "the %d trials of %s are complete in %s, but the model fit failed: %s; refit with "
                "'telescale fit %s --user %s --metric %s --prior-file %s --out %s'",
                len(frame),
                settings.participant,
                folder.trials_file,
                exc,
                folder.trials_file,
                settings.participant,
                settings.metric,
                prior_file,
                folder.model_file,
            )
            return 1
        optimum = ", ".join(
            f"{d:g} s → {model.optimal_scale(d).scale:.2f}" for d in sorted(set(frame["latency_s"].round(3)))
        )
        log.info(
            "study of %s complete: %d trials; model %s (s* %s); report %s",
            settings.participant,
            len(frame),
            folder.model_file,
            optimum,
            folder.report_file,
        )
        return 0


def _kept(aside: Path | None) -> str:
    """What became of a trial's recording that was set aside."""
    return "its recording was never written" if aside is None else f"its recording is kept as {aside.name}"


def run_study(config: StudyConfig) -> int:
    """Open (or reopen) the study and run it until done, a break, a failure or a signal (exit code)."""
    study = open_study(config)
    return StudyRunner(study, stop_on_signals()).run()
