"""``sero report``: the plots and tables of docs/RESULTS.md, rebuilt from the committed results.

Inputs (one directory, ``docs/results`` by default), named by this scheme:

- ``train_<task>_seed<s>.csv``: ``progress.csv`` of a training run (``runs/<task>-sac-seed<s>``);
- ``retrain_<task>_<method>_seed<s>.csv``: ``progress.csv`` of a retraining run
  (``runs/<task>-<method>-seed<s>``);
- ``eval_<task>.json``: ``sero eval --json`` of the trained policy.

``collect`` copies the ``progress.csv`` of every run directory into that scheme. ``build_report``
writes one PNG per task and phase (with the plotted numbers as a CSV beside it) and rewrites
the blocks of the results page that sit between ``<!-- report:NAME -->`` and
``<!-- /report:NAME -->``; everything outside those markers is left as it is. The output
depends only on the inputs: running it twice gives the same bytes.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from sero_ros.core.checkpoint import read_header, write_atomically  # noqa: E402 - no torch
from sero_ros.core.methods import RECOVERED_FRACTION  # noqa: E402 - no torch
from sero_ros.run_dir import FINAL_FILE, PROGRESS_FILE, parse_run_dir_name, run_finished  # noqa: E402 - no torch
from sero_ros.tasks import TASK_NAMES, get_task  # noqa: E402 - numpy only, no torch

# The study's Table 1 (average return after 1M training steps of SAC, 100 episodes x 5 seeds),
# as docs/METHOD.md quotes them, "What the study reported". (Normal, OOD)
STUDY_TABLE1: dict[str, tuple[float, float]] = {
    "half_cheetah": (11896, -635),
    "hopper": (3411, 758),
    "walker2d": (4070, 576),
    "ant": (5555, 0.86),
}

TASK_TITLES = {**{name: get_task(name).spec.env_prefix for name in TASK_NAMES},
               "walker2d_study": "Walker2d, the study's model"}   # experiments/study_walker2d.py
METHOD_ORDER = ("sero", "sero-oc", "sac-zero", "sac-env", "sero-aux", "sero-upc", "sero-bf16")
METHOD_TITLES = {"sero": "SeRO", "sero-oc": "SeRO+OC", "sac-zero": "SAC-zero", "sac-env": "SAC-env",
                 "sero-aux": "SeRO-aux", "sero-upc": "SeRO-UPC", "sero-bf16": "SeRO, --bf16"}
"""``sero-bf16``: not one of the study's methods; SeRO run with ``--bf16`` (out dir so named)."""
RUN_METHODS = {"sac": "sac", **{method: method for method in METHOD_ORDER}, "sero-bf16": "sero"}
"""The method of a run directory's name (``sac``: a training run), and the method its final
checkpoint records."""
BACK_FRACTION = 0.1
"""A retraining run has come back (the robot in-distribution and scoring: the OOD task pays
nothing out of distribution) once its evaluation return reaches this share of it."""
FINDING_STEPS = 200_000
"""The grid's retraining length: the study's findings are judged on runs at least this long."""
GRID_SEEDS = {"sero": 3, "sac-zero": 3}
"""The grid's seeds of SeRO and SAC-zero (experiments/grid.yaml; SeRO+OC and SAC-env have one):
a finding on them waits for them unless the seeds run so far already decide it."""

BLOCKS = ("training-table", "training-figures", "table1", "retraining-table", "retraining-figures",
          "findings-table", "retrained-table", "detection-table", "online-recovery-table")
REQUIRED_COLUMNS = ("step", "eval_return_mean")
LEARNER_COLUMNS = {"alpha": "alpha", "critic_loss": "critic loss", "q_at_spawn": "Q at the OOD spawn",
                   "ood_share_below_1": "share of OOD states with d^u < 1",
                   "ood_median_unclamped": "median d^u of OOD states, unclamped"}
"""What a retraining run logs beside its returns, drawn per robot under its return curves."""

_TRAIN_NAME = re.compile(r"train_(?P<task>[a-z0-9_]+?)_seed(?P<seed>\d+)\.csv")
_RETRAIN_NAME = re.compile(r"retrain_(?P<task>[a-z0-9_]+?)_(?P<method>[a-z0-9-]+)_seed(?P<seed>\d+)\.csv")
_EVAL_NAME = re.compile(r"eval_(?P<task>[a-z0-9_]+?)(?P<retrained>_retrained)?\.json")
_CALIBRATE_NAME = re.compile(r"calibrate_(?P<task>[a-z0-9_]+)\.json")
CALIBRATE_KEYS = ("auroc", "false_switches_per_hour", "normal_hours", "pushes", "pushes_detected",
                  "detection_delay_median_s", "detection_delay_max_s", "settings")
_ONLINE_NAME = re.compile(rf"online_recovery_(?P<task>{'|'.join(TASK_NAMES)})(?:_(?P<variant>[a-z0-9_]+))?\.json")
ONLINE_KEYS = ("recovered", "steps_to_detect", "steps_to_in_distribution", "steps_to_task", "steps_since_push",
               "wall_s", "final_task_return", "normal_return", "settings")
_MARKER = re.compile(r"<!-- (/?)report:([a-z0-9-]+) -->")


class ReportError(Exception):
    """Missing or malformed input; the message names the file and the problem."""


@dataclass(frozen=True)
class Curve:
    """One run's evaluations: steps ascending, one row per step (the last one logged wins,
    as a resumed run logs the evaluations after its resume point again)."""

    path: Path
    steps: tuple[int, ...]
    returns: tuple[float, ...]
    episodes: int | None = None
    learner: dict[str, tuple[float, ...]] = field(default_factory=dict)
    """LEARNER_COLUMNS the file has, one value per step (nan where a row left it empty)."""

    @property
    def last_step(self) -> int:
        return self.steps[-1]


@dataclass(frozen=True)
class Stat:
    mean: float
    std: float


@dataclass(frozen=True)
class EvalResult:
    path: Path
    training_steps: int | None
    episodes: int
    normal: Stat
    ood: Stat
    ood_raw: Stat
    method: str = ""
    """The checkpoint's method: sac (trained) or the retraining method."""
    uncertainty: dict[str, tuple[float, float]] | None = None
    """d^u along the episodes per variant ("normal", "ood"): (median, p99); None in files
    written before `sero eval` recorded it."""


@dataclass
class Results:
    directory: Path
    train: dict[str, dict[int, Curve]] = field(default_factory=dict)
    retrain: dict[str, dict[str, dict[int, Curve]]] = field(default_factory=dict)
    evals: dict[str, EvalResult] = field(default_factory=dict)
    retrained_evals: dict[str, EvalResult] = field(default_factory=dict)
    """``sero eval`` of the shipped retrained policies (eval_<task>_retrained.json)."""
    calibrations: dict[str, dict] = field(default_factory=dict)
    """``sero calibrate --json`` per robot (calibrate_<task>.json)."""
    online: list[tuple[str, dict]] = field(default_factory=list)
    """``sero demo --until-recovered --json`` summaries (online_recovery_<task>[_<variant>].json)."""

    def tasks(self) -> list[str]:
        return _task_order(set(self.train) | set(self.retrain) | set(self.evals))


def _task_order(tasks) -> list[str]:
    known = list(STUDY_TABLE1)
    return sorted(tasks, key=lambda t: (known.index(t) if t in known else len(known), t))


def _method_order(methods) -> list[str]:
    return sorted(methods, key=lambda m: (METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER), m))


def _title(task: str) -> str:
    return TASK_TITLES.get(task, task)


# ---------------------------------------------------------------------------------------------
# reading


def read_curve(path: Path) -> Curve:
    """A progress.csv: ReportError naming the file, and the line, for anything malformed."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ReportError(f"{path}: cannot read: {error.strerror or error}") from None
    except UnicodeDecodeError as error:
        raise ReportError(f"{path}: not UTF-8 text (byte {error.start})") from None
    return parse_curve(path, text)


def parse_curve(path: Path, text: str, finite: bool = True) -> Curve:
    """The progress.csv ``text`` of ``path``: ReportError naming the file, and the line, for
    anything malformed; ``finite=False`` keeps a NaN or inf return (a diverged run's log)."""
    rows = csv.DictReader(io.StringIO(text))
    if not rows.fieldnames:
        raise ReportError(f"{path}: empty file (no header line)")
    missing = [name for name in REQUIRED_COLUMNS if name not in rows.fieldnames]
    if missing:
        raise ReportError(f"{path}: header lacks column(s) {', '.join(missing)} "
                          f"(has {', '.join(rows.fieldnames)})")
    by_step: dict[int, float] = {}
    learner_by_step: dict[int, dict[str, float]] = {}
    columns = [name for name in LEARNER_COLUMNS if name in rows.fieldnames]
    episodes = None
    for row in rows:
        line = rows.line_num
        if None in row or None in row.values():
            raise ReportError(f"{path}, line {line}: wrong number of fields")
        try:
            step = int(row["step"])
        except ValueError:
            raise ReportError(f"{path}, line {line}: step {row['step']!r} is not an integer") from None
        try:
            value = float(row["eval_return_mean"])
        except ValueError:
            raise ReportError(f"{path}, line {line}: eval_return_mean {row['eval_return_mean']!r} "
                              "is not a number") from None
        if (finite and not math.isfinite(value)) or step < 0:
            raise ReportError(f"{path}, line {line}: step {step} / eval_return_mean {value} out of range")
        by_step[step] = value
        learner_by_step[step] = {}
        for name in columns:
            try:
                learner_by_step[step][name] = float(row[name] or "nan")
            except ValueError:
                raise ReportError(f"{path}, line {line}: {name} {row[name]!r} is not a number") from None
        if row.get("episodes"):
            try:
                episodes = int(row["episodes"])
            except ValueError:
                raise ReportError(f"{path}, line {line}: episodes {row['episodes']!r} "
                                  "is not an integer") from None
    if not by_step:
        raise ReportError(f"{path}: no evaluation rows")
    steps = tuple(sorted(by_step))
    learner = {name: tuple(learner_by_step[s][name] for s in steps) for name in columns}
    return Curve(path, steps, tuple(by_step[s] for s in steps), episodes, learner)


def read_eval(path: Path) -> EvalResult:
    try:
        payload = json.loads(path.read_text())
    except OSError as error:
        raise ReportError(f"{path}: cannot read: {error.strerror or error}") from None
    except json.JSONDecodeError as error:
        raise ReportError(f"{path}: not valid JSON ({error})") from None

    def number(*keys: str) -> float:
        value = payload
        for key in keys:
            if not isinstance(value, dict) or key not in value:
                raise ReportError(f"{path}: missing key {'.'.join(keys)}")
            value = value[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ReportError(f"{path}: {'.'.join(keys)} is not a number: {value!r}")
        return float(value)

    steps = payload.get("training_steps") if isinstance(payload, dict) else None
    method = payload.get("method") if isinstance(payload, dict) else None
    normal = Stat(number("normal", "mean"), number("normal", "std"))  # checks payload["normal"] is a dict
    uncertainty = None
    if "uncertainty_distance" in payload["normal"]:
        uncertainty = {variant: (number(variant, "uncertainty_distance", "median"),
                                 number(variant, "uncertainty_distance", "p99")) for variant in ("normal", "ood")}
    return EvalResult(path, int(steps) if isinstance(steps, (int, float)) else None, int(number("episodes")),
                      normal, Stat(number("ood", "mean"), number("ood", "std")),
                      Stat(number("ood", "task_reward_mean"), number("ood", "task_reward_std")),
                      method if isinstance(method, str) else "", uncertainty)


def read_json_with(path: Path, what: str, keys: tuple[str, ...]) -> dict:
    """A results JSON that must hold ``keys`` (``what`` names its kind in the error)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ReportError(f"{path}: not {what} ({error})") from error
    missing = [key for key in keys if key not in data]
    if missing:
        raise ReportError(f"{path}: lacks {', '.join(missing)}")
    return data


def read_calibration(path: Path) -> dict:
    """The JSON of ``sero calibrate``, with the keys the detection table reads."""
    return read_json_with(path, "a calibration JSON", CALIBRATE_KEYS)


def read_online_recovery(path: Path) -> dict:
    """The summary of ``sero demo --until-recovered``, with the keys the online table reads."""
    return read_json_with(path, "an online recovery JSON", ONLINE_KEYS)


def load_results(directory: Path) -> Results:
    """Every file of ``directory`` that follows the naming scheme (others are ignored)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ReportError(f"results directory {directory} does not exist")
    results = Results(directory)
    for path in sorted(directory.iterdir()):
        name = path.name
        if match := _RETRAIN_NAME.fullmatch(name):
            results.retrain.setdefault(match["task"], {}).setdefault(match["method"], {})[
                int(match["seed"])] = read_curve(path)
        elif match := _TRAIN_NAME.fullmatch(name):
            results.train.setdefault(match["task"], {})[int(match["seed"])] = read_curve(path)
        elif match := _EVAL_NAME.fullmatch(name):
            (results.retrained_evals if match["retrained"] else results.evals)[match["task"]] = read_eval(path)
        elif match := _CALIBRATE_NAME.fullmatch(name):
            results.calibrations[match["task"]] = read_calibration(path)
        elif match := _ONLINE_NAME.fullmatch(name):
            results.online.append((match["task"], read_online_recovery(path)))
        elif name.startswith(("train_", "retrain_", "eval_", "calibrate_", "online_recovery_")) and not (
                name.endswith(".tmp")):   # a write of this tool that was cut off, not a result
            raise ReportError(f"{path}: name does not follow the scheme train_<task>_seed<s>.csv, "
                              "retrain_<task>_<method>_seed<s>.csv, eval_<task>[_retrained].json, "
                              "calibrate_<task>.json or online_recovery_<task>[_<variant>].json")
    if not (results.train or results.retrain or results.evals):
        raise ReportError(f"results directory {directory} holds no train_*.csv, retrain_*.csv or eval_*.json")
    return results


def collect(runs: Path, results: Path) -> list[str]:
    """Copies the complete lines of the progress.csv of each finished run (``run_finished``)
    into ``results`` under the naming scheme. Left out, each with a line that says why: a run
    still in progress (the findings judge a log as final), one whose log is shorter than the one
    there already (the log of a run lost with its machine), one that retrained another policy
    than the one Table 1 evaluates (``eval_<task>.json``'s training steps), and one whose log
    holds a non-finite evaluation (a diverged run, for its own log to show), one whose name has
    an unknown task or method, or whose final checkpoint records another task, method or seed
    than its name (it would be filed under the wrong name), and one whose log is
    malformed (not UTF-8, a step that is no integer, ...: the note names the file and line).
    Returns one line per run."""
    runs, results = Path(runs), Path(results)
    if not runs.is_dir():
        raise ReportError(f"runs directory {runs} does not exist")
    results.mkdir(parents=True, exist_ok=True)
    notes = []
    for run in sorted(p for p in runs.iterdir() if p.is_dir()):
        named = parse_run_dir_name(run.name)
        progress = run / PROGRESS_FILE
        if named is None or not progress.is_file():
            continue
        task, method, seed = named
        if task not in TASK_TITLES or method not in RUN_METHODS:
            notes.append(f"skipped {run}: its name says task {task!r}, method {method!r}; known tasks: "
                         f"{', '.join(TASK_TITLES)}; methods: {', '.join(RUN_METHODS)}")
            continue
        data = progress.read_bytes()
        data = data[:data.rfind(b"\n") + 1]  # a run still writing may have a partial last line
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as error:
            notes.append(f"skipped {run}: {progress}: not UTF-8 text (byte {error.start})")
            continue
        rows = list(csv.DictReader(io.StringIO(text)))
        if not rows:
            notes.append(f"skipped {run}: no evaluation yet")
            continue
        try:
            parse_curve(progress, text, finite=False)   # a diverged run is left out below, saying so
        except ReportError as error:
            notes.append(f"skipped {run}: {error}")
            continue
        name = f"train_{task}_seed{seed}.csv" if method == "sac" else f"retrain_{task}_{method}_seed{seed}.csv"
        last = int(rows[-1]["step"])
        why = ("in progress (collected once it finishes)" if not run_finished(run)
               else _not_collected(run, (task, method, seed), results / f"eval_{task}.json", rows))
        if why is None and (results / name).is_file() and (kept := read_curve(results / name).steps[-1]) > last:
            why = f"{results / name} reaches further (step {kept:,}); remove it to replace it"
        if why is not None:
            notes.append(f"skipped {run} (step {last:,}): {why}")
            continue
        changed = _write_if_changed(results / name, data)
        notes.append(f"{'copied' if changed else 'unchanged'} {progress} -> {results / name} (finished, step {last:,})")
    return notes


def _not_collected(run: Path, named: tuple[str, str, int], evaluated: Path, rows: list[dict]) -> str | None:
    """Why the finished run in ``run`` is not collected, None when it is; ``named``: the task,
    method and seed of its directory's name."""
    final = read_header(run / FINAL_FILE)
    task, method, seed = named
    recorded = {"task": (final.task, task), "method": (final.method, RUN_METHODS[method]),
                "seed": (final.extra.get("seed"), seed)}   # finals of before the seed was recorded: None
    differ = [f"{what} {found!r}" for what, (found, wanted) in recorded.items() if found not in (None, wanted)]
    if differ:
        return (f"its {FINAL_FILE} is of another run ({', '.join(differ)}) than its name says "
                f"(task {task!r}, method {method!r}, seed {seed}); rename the directory")
    for row in rows:
        try:
            value = float(row["eval_return_mean"])
        except (TypeError, ValueError):
            value = math.nan
        if not math.isfinite(value):
            return f"eval_return_mean {row['eval_return_mean']!r} at step {row['step']} (diverged?)"
    if method != "sac" and evaluated.is_file():
        started_from = final.training_steps
        evaluated_steps = read_eval(evaluated).training_steps
        if started_from != evaluated_steps:
            return (f"it retrained a {kilo(started_from)}-step policy, {evaluated.name} evaluates the "
                    f"{kilo(evaluated_steps)}-step one")
    return None


# ---------------------------------------------------------------------------------------------
# numbers


@dataclass(frozen=True)
class Point:
    step: int
    seeds: int
    mean: float
    low: float
    high: float


def aggregate(curves: list[Curve]) -> list[Point]:
    """Mean, min and max over the runs that have an evaluation at each step."""
    steps = sorted({s for c in curves for s in c.steps})
    lookup = [dict(zip(c.steps, c.returns)) for c in curves]
    points = []
    for step in steps:
        values = [table[step] for table in lookup if step in table]
        points.append(Point(step, len(values), sum(values) / len(values), min(values), max(values)))
    return points


def aggregate_learner(curves: list[Curve], column: str) -> list[Point]:
    """Mean, min and max of a LEARNER_COLUMNS column over the runs with a finite value at each step."""
    lookup = [dict(zip(c.steps, c.learner[column])) for c in curves if column in c.learner]
    points = []
    for step in sorted({s for table in lookup for s in table}):
        values = [table[step] for table in lookup if math.isfinite(table.get(step, math.nan))]
        if values:
            points.append(Point(step, len(values), sum(values) / len(values), min(values), max(values)))
    return points


def reference_return(results: Results, task: str) -> tuple[float, str] | None:
    """The trained policy's Normal-task return and where it comes from: the eval JSON, else
    the last evaluation of the training run (mean over seeds)."""
    if task in results.evals:
        result = results.evals[task]
        return result.normal.mean, f"{_rel_name(result.path)}, {result.episodes} episodes"
    if task in results.train:
        curves = list(results.train[task].values())
        value = sum(c.returns[-1] for c in curves) / len(curves)
        return value, "last evaluation of the training run"
    return None


def first_reach(curve: Curve, threshold: float) -> int | None:
    """The first step at which the evaluation return is at least ``threshold``."""
    return next((s for s, r in zip(curve.steps, curve.returns) if r >= threshold), None)


@dataclass(frozen=True)
class RetrainSummary:
    task: str
    method: str
    seeds: tuple[int, ...]
    last_steps: tuple[int, ...]
    final_mean: float
    final_low: float
    final_high: float
    best_mean: float
    """Mean over seeds of each seed's best evaluation."""
    reach: tuple[int | None, ...] | None
    """Per seed, the first step at RECOVERED_FRACTION of the reference return (None: not reached);
    None when there is no reference return."""
    back: tuple[int | None, ...] | None
    """Per seed, the first step at BACK_FRACTION of it, likewise."""


def retrain_summary(results: Results, task: str, method: str) -> RetrainSummary:
    runs = results.retrain[task][method]
    seeds = tuple(sorted(runs))
    curves = [runs[s] for s in seeds]
    finals = [c.returns[-1] for c in curves]
    reference = reference_return(results, task)
    reach = back = None
    if reference is not None:
        reach = tuple(first_reach(c, RECOVERED_FRACTION * reference[0]) for c in curves)
        back = tuple(first_reach(c, BACK_FRACTION * reference[0]) for c in curves)
    return RetrainSummary(task, method, seeds, tuple(c.last_step for c in curves), sum(finals) / len(finals),
                          min(finals), max(finals), sum(max(c.returns) for c in curves) / len(curves), reach, back)


@dataclass(frozen=True)
class Finding:
    """One of the study's retraining findings on one robot, judged on our runs."""

    task: str
    claim: str
    evidence: str
    verdict: str
    """``reproduced``, ``not reproduced``, or ``open: <why>`` (runs missing or too short)."""


def _reach_within(curve: Curve, threshold: float, horizon: int) -> int | None:
    step = first_reach(curve, threshold)
    return step if step is not None and step <= horizon else None


def findings(results: Results, task: str, min_steps: int = FINDING_STEPS) -> list[Finding]:
    """The study's four retraining findings (docs/METHOD.md, "What the study reported") on
    one robot's runs. Runs are compared within a common horizon: the shortest of the runs a
    finding looks at, which must be at least ``min_steps``; a step a run did not reach
    within it counts as never."""
    runs = results.retrain.get(task, {})
    reference = reference_return(results, task)
    out = []
    for claim, methods, judge in _finding_judges(task):
        missing = [METHOD_TITLES[m] for m in methods if m not in runs]
        if reference is None:
            out.append(Finding(task, claim, "", "open: no Normal return to compare with"))
            continue
        if missing:
            out.append(Finding(task, claim, "", f"open: no {' or '.join(missing)} run yet"))
            continue
        curves = {m: [runs[m][s] for s in sorted(runs[m])] for m in methods}
        horizon = min(c.last_step for cs in curves.values() for c in cs)
        if horizon < min_steps:
            out.append(Finding(task, claim, f"shortest run at {kilo(horizon)}",
                               f"open: runs shorter than {kilo(min_steps)}"))
            continue
        steps_to = {fraction: {m: [_reach_within(c, fraction * reference[0], horizon) for c in cs]
                               for m, cs in curves.items()}
                    for fraction in (BACK_FRACTION, RECOVERED_FRACTION)}
        evidence, verdict = judge(steps_to[RECOVERED_FRACTION], steps_to[BACK_FRACTION], f"within {kilo(horizon)}")
        out.append(Finding(task, claim, evidence, verdict))
    return out


Steps = dict[str, list[int | None]]
"""Per method, per seed: the first step at a share of the Normal return, None for never."""


def _finding_judges(task: str):
    """(claim, the methods it compares, its judge) per finding; a judge takes the steps to
    RECOVERED_FRACTION and to BACK_FRACTION and the horizon's words, and gives the evidence and
    the verdict."""
    sac_zero = (("SAC-zero fails to recover", ("sac-zero",), _judge_sac_zero_fails) if task == "half_cheetah" else
                ("SAC-zero recovers slower than SeRO", ("sac-zero", "sero"), _judge_sac_zero_slower))
    return [("SAC-env stays stuck (never back in distribution)", ("sac-env",), _judge_sac_env_stuck), sac_zero,
            ("SeRO recovers and restores the training return", ("sero",), _judge_sero_recovers),
            ("SeRO+OC matches SeRO", ("sero-oc", "sero"), _judge_sero_oc_matches)]


def _judge_sac_env_stuck(reach: Steps, back: Steps, within: str) -> tuple[str, str]:
    stuck = sum(s is None for s in back["sac-env"])
    return (f"{stuck} of {len(back['sac-env'])} seeds never at {BACK_FRACTION:.0%} {within} "
            f"(first at it: {_per_seed(back['sac-env'])})"), _verdict(stuck == len(back["sac-env"]))


def _judge_sac_zero_fails(reach: Steps, back: Steps, within: str) -> tuple[str, str]:
    failed = sum(s is None for s in reach["sac-zero"])
    evidence = (f"{failed} of {len(reach['sac-zero'])} seeds never at {RECOVERED_FRACTION:.0%} {within} "
                f"(first at it: {_per_seed(reach['sac-zero'])})")
    if failed < len(reach["sac-zero"]):
        return evidence, _verdict(False)
    return evidence, _open_while_to_run(reach, "sac-zero") or _verdict(True)


def _judge_sac_zero_slower(reach: Steps, back: Steps, within: str) -> tuple[str, str]:
    sac_zero, sero = _median_steps(reach["sac-zero"]), _median_steps(reach["sero"])
    evidence = (f"median step to {RECOVERED_FRACTION:.0%} {within}: SAC-zero {_steps_or_never(sac_zero)} "
                f"({_per_seed(reach['sac-zero'])}), SeRO {_steps_or_never(sero)} ({_per_seed(reach['sero'])})")
    # Each median over the grid's seeds lies between its value with the seeds still to run
    # all at once (step 0) and all never.
    sero_low, sero_high = _median_range(reach["sero"], GRID_SEEDS["sero"])
    zero_low, zero_high = _median_range(reach["sac-zero"], GRID_SEEDS["sac-zero"])
    if sero_high < zero_low:
        return evidence, _verdict(True)
    if math.isinf(sero_low) and math.isinf(zero_low):
        return evidence, "not shown: neither recovered"
    if sero_low >= zero_high and not math.isinf(zero_high):
        return evidence, _verdict(False)
    if math.isinf(sero_low):
        # SeRO's median is never whatever its seeds still to run do: no SAC-zero can be slower
        return evidence, "not shown: SeRO did not recover"
    return evidence, _open_while_to_run(reach, "sero", "sac-zero")


def _judge_sero_recovers(reach: Steps, back: Steps, within: str) -> tuple[str, str]:
    recovered, seeds = sum(s is not None for s in reach["sero"]), len(reach["sero"])
    evidence = f"{recovered} of {seeds} seeds at {RECOVERED_FRACTION:.0%} {within} (first at it: {_per_seed(reach['sero'])})"
    # at least 2 seeds and a majority, counting the grid's seeds still to run either way
    to_run = max(GRID_SEEDS["sero"] - seeds, 0)
    if recovered >= 2 and 2 * recovered > seeds + to_run:
        return evidence, _verdict(True)
    if recovered + to_run < 2 or 2 * (recovered + to_run) <= seeds + to_run:
        return evidence, _verdict(False)
    return evidence, _open_while_to_run(reach, "sero")


def _judge_sero_oc_matches(reach: Steps, back: Steps, within: str) -> tuple[str, str]:
    sero = [math.inf if s is None else s for s in reach["sero"]]
    oc = [math.inf if s is None else s for s in reach["sero-oc"]]
    inside = all(min(sero) <= s <= max(sero) for s in oc)
    evidence = (f"step to {RECOVERED_FRACTION:.0%} {within}: SeRO+OC {_per_seed(reach['sero-oc'])}, "
                f"SeRO {_per_seed(reach['sero'])} (inside SeRO's seed range: {'yes' if inside else 'no'})")
    if inside and not all(math.isinf(s) for s in sero + oc):
        return evidence, _verdict(True)
    # SeRO's seeds still to run can only widen its range
    return evidence, _open_while_to_run(reach, "sero") or (
        "not shown: neither recovered" if inside else _verdict(False))


def _open_while_to_run(reach: Steps, *methods: str) -> str:
    """'open: ...' while one of ``methods`` has run fewer seeds than the grid's, else ''."""
    short = [f"{len(reach[m])} of the grid's {GRID_SEEDS[m]} {METHOD_TITLES[m]} seeds run" for m in methods
             if len(reach[m]) < GRID_SEEDS[m]]
    return f"open: {', '.join(short)}" if short else ""


def _verdict(reproduced: bool) -> str:
    return "reproduced" if reproduced else "not reproduced"


def _per_seed(values: list[int | None]) -> str:
    return " / ".join("never" if s is None else kilo(s) for s in values)


def _median_steps(values: list[int | None]) -> float:
    """The median step, a seed that never got there counting as infinitely late."""
    ordered = sorted(math.inf if v is None else v for v in values)
    middle = len(ordered) // 2
    return ordered[middle] if len(ordered) % 2 else (ordered[middle - 1] + ordered[middle]) / 2


def _median_range(values: list[int | None], grid_seeds: int) -> tuple[float, float]:
    """The lowest and highest median step over ``grid_seeds`` seeds that ``values`` (the seeds
    run) leave possible: the seeds still to run at step 0, or never."""
    to_run = max(grid_seeds - len(values), 0)
    return _median_steps([*values, *[0] * to_run]), _median_steps([*values, *[None] * to_run])


def _steps_or_never(value: float) -> str:
    return "never" if math.isinf(value) else kilo(int(value))


# ---------------------------------------------------------------------------------------------
# formatting


def _num(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text  # no "-0.0"


def mean_std(stat: Stat) -> str:
    """``8314 ± 115``; one decimal when the std is below 10."""
    decimals = 0 if stat.std >= 10 else 1
    return f"{_num(stat.mean, decimals)} ± {_num(stat.std, decimals)}"


def _ret(value: float) -> str:
    return _num(value, 0 if abs(value) >= 100 else 1)


def _study(value: float) -> str:
    return f"{value:g}"


def kilo(step: int) -> str:
    """300000 -> ``300k``, 12500 -> ``12.5k``."""
    if step % 1000 == 0:
        return f"{step // 1000}k"
    return f"{step / 1000:g}k" if step >= 1000 else str(step)


def _span(values) -> str:
    low, high = min(values), max(values)
    return kilo(low) if low == high else f"{kilo(low)}–{kilo(high)}"


def _rel_name(path: Path) -> str:
    return f"{path.parent.name}/{path.name}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def training_table(results: Results, link: str) -> str:
    rows = []
    for task in _task_order(results.train):
        for seed, curve in sorted(results.train[task].items()):
            best = max(range(len(curve.steps)), key=lambda i: curve.returns[i])
            rows.append([_title(task), str(seed), kilo(curve.last_step), _ret(curve.returns[-1]),
                         f"{_ret(curve.returns[best])} at {kilo(curve.steps[best])}",
                         f"`{link}/{curve.path.name}`"])
    if not rows:
        return "No training runs in the results yet."
    return _table(["robot", "seed", "steps so far", "last evaluation", "best evaluation", "data"], rows)


def table1(results: Results) -> str:
    rows = []
    for task in _task_order(set(results.evals) | set(STUDY_TABLE1)):
        study = STUDY_TABLE1.get(task)
        study_cells = [_study(study[0]), _study(study[1])] if study else ["", ""]
        result = results.evals.get(task)
        if result is None:
            rows.append([_title(task), "not evaluated yet", "", "", ""] + study_cells + [""])
            continue
        steps = kilo(result.training_steps) if result.training_steps is not None else "?"
        uncertainty = (" / ".join(f"{median:.2f} ({p99:.2f})" for median, p99 in result.uncertainty.values())
                       if result.uncertainty else "")
        rows.append([_title(task), steps, mean_std(result.normal), mean_std(result.ood),
                     mean_std(result.ood_raw)] + study_cells + [uncertainty])
    return _table(["robot", "training steps", "Normal", "OOD", "OOD, raw r^e",
                   "study (1M steps): Normal", "study: OOD, raw r^e", "d^u median (p99): Normal / OOD"], rows)


def detection_table(results: Results) -> str:
    """``sero calibrate`` per robot: how well d^u tells the states apart, and what the chosen
    rule did on Normal running, pushes and falls it was not chosen on (calibrations from
    before ``--falls``: not measured)."""
    rows = []
    for task in _task_order(set(results.calibrations) | set(STUDY_TABLE1)):
        result = results.calibrations.get(task)
        if result is None:
            rows.append([_title(task), "not calibrated yet"] + [""] * 7)
            continue
        rule = result["settings"]
        steps = result.get("training_steps")
        rows.append([
            _title(task), kilo(steps) if isinstance(steps, int) else "?", f"{result['auroc']:.4f}",
            f"{rule['threshold']:g} / {rule['confirm_states']} / {rule['smoothing_states']} / {rule['hysteresis']:g}",
            f"{result['false_switches_per_hour']:.2f} in {result['normal_hours']:.2f} h",
            f"{result['pushes_detected']} of {result['pushes']}",
            f"{_num(result['detection_delay_median_s'], 3)} / {_num(result['detection_delay_max_s'], 3)}",
            "yes" if result.get("targets_met") else "no",
            f"{result['falls_detected']} of {result['falls']}" if "falls" in result else "not measured"])
    return _table(["robot", "policy steps", "AUROC (per state)", "rule: threshold / confirm / smoothing / hysteresis",
                   "false switches per hour (Normal running)", "pushes detected", "delay median / max (s)",
                   "targets met", "falls noticed (not a target)"], rows)


def online_recovery_table(results: Results) -> str:
    """``sero demo --until-recovered`` per robot and loop, beside the offline run of the same
    settings and seed (``offline_run``: a progress CSV in the results directory), judged by
    the same bar: RECOVERED_FRACTION of the online run's Normal return."""
    known = list(STUDY_TABLE1)

    def order(item: tuple[str, dict]) -> tuple:
        task, settings = item[0], item[1]["settings"]
        return (known.index(task) if task in known else len(known), settings.get("lockstep") is False,
                settings.get("updates_per_step", 1))

    rows = []
    for task, summary in sorted(results.online, key=order):
        settings = summary["settings"]
        loop = "lock-step" if settings.get("lockstep", True) else f"real time, {settings.get('rate_hz', '?')} Hz"
        if settings.get("min_retraining_steps"):
            loop += f", retraining >= {settings['min_retraining_steps']:,} steps"
        if "in_distribution_exit_s" in settings:
            loop += f", to task after {settings['in_distribution_exit_s']:g} s in distribution"
        steps = lambda key: "not reached" if summary[key] is None else f"{summary[key]:,}"  # noqa: E731
        final = summary["final_task_return"]
        offline = "none"
        if summary.get("offline_run"):
            path = results.directory / summary["offline_run"]
            if not path.is_file():
                raise ReportError(f"online recovery of {task}: offline run {path} does not exist")
            curve = read_curve(path)
            # The online run's own bar: its Normal return is the policy it started from, which
            # need not be the one shipped now (eval_<task>.json).
            reached = first_reach(curve, RECOVERED_FRACTION * summary["normal_return"])
            offline = (f"{reached:,}" if reached is not None else
                       f"not within {curve.last_step:,} (best {max(curve.returns):.0f})")
        rows.append([
            _title(task), f"{loop}, {settings.get('updates_per_step', 1):g} update/step", str(settings.get("seed", "?")),
            kilo(settings["training_steps"]) if isinstance(settings.get("training_steps"), int) else "?",
            f"{settings.get('random_steps', '?'):,}" if isinstance(settings.get("random_steps"), int) else "?",
            "yes" if summary["recovered"] else "no", steps("steps_to_detect"), steps("steps_to_in_distribution"),
            steps("steps_to_task"), str(summary.get("switch_backs_not_kept", "?")),
            "none" if final is None else f"{final:.0f} of {summary['normal_return']:.0f}",
            f"{summary['steps_since_push']:,}", f"{summary['wall_s'] / 60:.0f} min", offline])
    if not rows:
        return "No online recovery measured yet."
    return _table(["robot", "loop", "seed", "policy steps", "random steps", "recovered", "steps to detection",
                   "to first in-distribution state", "to task mode by itself",
                   "switches back not kept (the robot left distribution before the episode's end)",
                   "last whole task-mode episode",
                   "steps run after the flip", "wall time", f"offline, same settings and seed: first evaluation at {RECOVERED_FRACTION:.0%} of the online run's Normal return"],
                  rows)


def _retrained_from(results: Results, task: str, retrained: EvalResult) -> EvalResult | None:
    """The eval of the trained policy ``retrained`` started from: the shipped one's when its
    training steps match, else the one a successor moved to ``<task>_<steps>/`` (as
    experiments/ship_policy.sh does), else None."""
    shipped = results.evals.get(task)
    if shipped is None or retrained.training_steps is None or shipped.training_steps == retrained.training_steps:
        return shipped
    moved = results.directory / f"{task}_{kilo(retrained.training_steps)}" / f"eval_{task}.json"
    return read_eval(moved) if moved.is_file() else None


def retrained_table(results: Results) -> str:
    """The shipped retrained policies on Normal and OOD, beside the trained ones they started from."""
    rows = []
    for task in _task_order(results.retrained_evals):
        retrained = results.retrained_evals[task]
        trained = _retrained_from(results, task, retrained)
        for label, result in (("trained", trained), (f"retrained ({METHOD_TITLES.get(retrained.method, retrained.method)})",
                                                     retrained)):
            if result is not None:
                steps = kilo(result.training_steps) if result.training_steps is not None else "?"
                rows.append([_title(task), label, steps, mean_std(result.normal), mean_std(result.ood),
                             mean_std(result.ood_raw)])
    if not rows:
        return "No retrained policy evaluated yet."
    return _table(["robot", "policy", "training steps", "Normal", "OOD", "OOD, raw r^e"], rows)


def findings_table(results: Results) -> str:
    """Per robot with retraining runs, the study's four findings and whether ours reproduce them."""
    rows = [[_title(f.task), f.claim, f.evidence, f.verdict]
            for task in _task_order(results.retrain) for f in findings(results, task)]
    if not rows:
        return "No retraining runs in the results yet."
    return _table(["robot", "the study's finding", "our runs", "verdict"], rows)


def retraining_table(results: Results) -> str:
    rows = []
    for task in _task_order(results.retrain):
        reference = reference_return(results, task)
        for method in _method_order(results.retrain[task]):
            summary = retrain_summary(results, task, method)
            n = len(summary.seeds)
            final = _ret(summary.final_mean)
            if n > 1:
                final += f" ({_ret(summary.final_low)} to {_ret(summary.final_high)})"
            per_seed = lambda values: (  # noqa: E731
                "no Normal return" if values is None else
                " / ".join(kilo(s) if s is not None else "not reached" for s in values))
            target = f"{_ret(RECOVERED_FRACTION * reference[0])}" if reference else "–"
            rows.append([_title(task), METHOD_TITLES.get(method, method),
                         ", ".join(str(s) for s in summary.seeds), _span(summary.last_steps), final,
                         _ret(summary.best_mean), per_seed(summary.back), target, per_seed(summary.reach)])
    if not rows:
        return "No retraining runs in the results yet."
    table = _table(["robot", "method", "seeds", "steps so far", "last evaluation (mean; min to max over seeds)",
                    "best evaluation (mean over seeds of each seed's best)",
                    f"first step at {BACK_FRACTION:.0%} of Normal (per seed)", f"{RECOVERED_FRACTION:.0%} of Normal",
                    "first step at it (per seed)"], rows)
    sources = []
    for task in _task_order(results.retrain):
        reference = reference_return(results, task)
        if reference:
            sources.append(f"{_title(task)} {_ret(reference[0])} ({reference[1]})")
    if sources:
        table += "\n\nNormal return of the trained policy: " + "; ".join(sources) + "."
    return table


# ---------------------------------------------------------------------------------------------
# figures

_RC = {"font.size": 9, "axes.titlesize": 10, "legend.fontsize": 8, "svg.hashsalt": "sero-report",
       "path.simplify": True}
_COLORS = {m: f"C{i}" for i, m in enumerate(METHOD_ORDER)}


def _png(figure: Figure) -> bytes:
    buffer = io.BytesIO()
    FigureCanvasAgg(figure)
    # No Software/date entries: the bytes depend on the data only.
    figure.savefig(buffer, format="png", dpi=100, metadata={"Software": None})
    return buffer.getvalue()


def _seeds_label(points: list[Point]) -> str:
    counts = sorted({p.seeds for p in points})
    return f"n={counts[0]}" if len(counts) == 1 else f"n={counts[0]}–{counts[-1]}"


def _draw(axes, points: list[Point], color: str, label: str) -> None:
    x = [p.step / 1000 for p in points]
    axes.plot(x, [p.mean for p in points], color=color, linewidth=1.4, label=f"{label} ({_seeds_label(points)})")
    if any(p.seeds > 1 for p in points):
        axes.fill_between(x, [p.low for p in points], [p.high for p in points], color=color, alpha=0.2,
                          linewidth=0)


def _figure(title: str, xlabel: str, series: list[tuple[str, str, list[Point]]],
            reference: tuple[float, str] | None) -> bytes:
    with matplotlib.rc_context(_RC):
        figure = Figure(figsize=(7.6, 3.4), layout="constrained")
        axes = figure.add_subplot()
        for label, color, points in series:
            _draw(axes, points, color, label)
        if reference is not None:
            axes.axhline(reference[0], color="0.35", linestyle="--", linewidth=1,
                         label=f"trained policy,\nNormal task ({reference[0]:.0f})")
        axes.set_title(title)
        axes.set_xlabel(xlabel)
        axes.set_ylabel("evaluation return")
        axes.set_xlim(left=0)
        axes.grid(alpha=0.3)
        if any(p.seeds > 1 for _, _, s in series for p in s):
            axes.plot([], [], " ", label="line: mean over seeds\nband: min–max over seeds")
        figure.legend(loc="outside right upper", frameon=False)
        return _png(figure)


def _learner_figure(title: str, series: dict[str, list[tuple[str, str, list[Point]]]]) -> bytes:
    """One panel per LEARNER_COLUMNS column: per method, the mean over seeds with its band."""
    with matplotlib.rc_context(_RC):
        figure = Figure(figsize=(11.0, 5.6), layout="constrained")
        panels = figure.subplots(2, 3).ravel()
        for unused in panels[len(LEARNER_COLUMNS):]:
            unused.set_axis_off()
        for axes, (column, label) in zip(panels, LEARNER_COLUMNS.items()):
            for name, color, points in series[column]:
                _draw(axes, points, color, name)
            if not series[column]:
                axes.text(0.5, 0.5, "not logged by these runs", ha="center", va="center", transform=axes.transAxes)
            if column in ("alpha", "critic_loss", "ood_median_unclamped") and any(
                    p.low > 0 for _, _, ps in series[column] for p in ps):
                axes.set_yscale("log")
            axes.set_title(label)
            axes.set_xlabel("retraining steps (thousands)")
            axes.set_xlim(left=0)
            axes.grid(alpha=0.3)
        handles, labels = panels[0].get_legend_handles_labels()
        figure.legend(handles, labels, loc="outside right upper", frameon=False)
        figure.suptitle(title)
        return _png(figure)


def _curve_csv(rows: list[tuple[str, Point]]) -> bytes:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["series", "step", "seeds", "mean", "min", "max"])
    for name, p in rows:
        writer.writerow([name, p.step, p.seeds, f"{p.mean:.3f}", f"{p.low:.3f}", f"{p.high:.3f}"])
    return out.getvalue().encode()


def _write_if_changed(path: Path, data: bytes) -> bool:
    if path.exists() and path.read_bytes() == data:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, data)
    return True


def figures(results: Results, media: Path) -> dict[str, list[tuple[str, Path, Path]]]:
    """Writes the PNGs (and the plotted numbers as CSV beside them) into ``media``.
    Returns, per phase, (task, png, csv) of every figure; the paths are relative to ``media``."""
    out: dict[str, list[tuple[str, Path, Path]]] = {"training": [], "retraining": [], "learner": []}
    for task in _task_order(results.train):
        points = aggregate([results.train[task][s] for s in sorted(results.train[task])])
        png = _figure(f"{_title(task)}: training phase (Normal task)", "training steps (thousands)",
                      [("SAC", "C0", points)], _eval_reference(results, task))
        out["training"].append((task, *_save(media, f"train_{task}", png, [("sac", p) for p in points])))
    for task in _task_order(results.retrain):
        series, rows = [], []
        for method in _method_order(results.retrain[task]):
            runs = results.retrain[task][method]
            points = aggregate([runs[s] for s in sorted(runs)])
            series.append((METHOD_TITLES.get(method, method), _COLORS.get(method, "C9"), points))
            rows += [(method, p) for p in points]
        png = _figure(f"{_title(task)}OOD: retraining (reward of OOD states zeroed)", "retraining steps (thousands)",
                      series, _eval_reference(results, task))
        out["retraining"].append((task, *_save(media, f"retrain_{task}", png, rows)))
        learner, rows = {column: [] for column in LEARNER_COLUMNS}, []
        for method in _method_order(results.retrain[task]):
            runs = results.retrain[task][method]
            for column in LEARNER_COLUMNS:
                points = aggregate_learner([runs[s] for s in sorted(runs)], column)
                if points:
                    learner[column].append((METHOD_TITLES.get(method, method), _COLORS.get(method, "C9"), points))
                    rows += [(f"{method}:{column}", p) for p in points]
        if rows:
            png = _learner_figure(f"{_title(task)}OOD: the learner during retraining", learner)
            out["learner"].append((task, *_save(media, f"retrain_{task}_learner", png, rows)))
    return out


def _eval_reference(results: Results, task: str) -> tuple[float, str] | None:
    reference = reference_return(results, task)
    return reference if task in results.evals else None


def _save(media: Path, stem: str, png: bytes, rows: list[tuple[str, Point]]) -> tuple[Path, Path]:
    _write_if_changed(media / f"{stem}.png", png)
    _write_if_changed(media / f"{stem}.csv", _curve_csv(rows))
    return Path(f"{stem}.png"), Path(f"{stem}.csv")


def _figure_block(phase: str, entries, results: Results, media_link: str, learner=()) -> str:
    if not entries:
        return f"No {phase} runs in the results yet."
    parts = []
    for task, png, data in entries:
        episodes = {c.episodes for runs in _curves_of(results, phase, task) for c in runs if c.episodes}
        each = f"{episodes.pop()} deterministic episodes" if len(episodes) == 1 else "deterministic episodes"
        what = ("evaluation return on the Normal task" if phase == "training" else
                "evaluation return on the OOD task with the reward of OOD states zeroed, vs retraining steps")
        caption = f"{_title(task)}: {what} (each point: mean of {each}, every evaluation of `progress.csv`)"
        if any(len(runs) > 1 for runs in _curves_of(results, phase, task)):
            caption += "; line: mean over the seeds that reached each step, band: min–max over seeds"
        caption += "; n in the legend: seeds"
        if task in results.evals:
            caption += (f"; dashed: the trained policy's Normal-task return "
                        f"(`{_rel_name(results.evals[task].path)}`)")
        parts.append(f"![{_title(task)} {phase}]({media_link}/{png})\n\n{caption}. "
                     f"Plotted numbers: `{media_link}/{data}`.")
        for learner_task, learner_png, learner_data in learner:
            if learner_task == task:
                parts.append(f"![{_title(task)} learner]({media_link}/{learner_png})\n\n{_title(task)}: what the "
                             "learner logged at each evaluation (alpha, the critic loss of the last minibatch before it "
                             "(summed over the two critics), Q of the OOD spawn state, "
                             "share of the OOD states retraining visited since the evaluation before with "
                             "d^u < 1 and their median d^u before the clamp at 1); line: mean over the seeds "
                             "with a value at that step, band: min–max. Plotted numbers: "
                             f"`{media_link}/{learner_data}`.")
    return "\n\n".join(parts)


def _curves_of(results: Results, phase: str, task: str):
    if phase == "training":
        return [list(results.train[task].values())]
    return [list(runs.values()) for runs in results.retrain[task].values()]


# ---------------------------------------------------------------------------------------------
# the page


def rewrite_blocks(text: str, blocks: dict[str, str], source: str = "document") -> tuple[str, list[str]]:
    """Replaces what sits between each ``<!-- report:NAME -->`` and ``<!-- /report:NAME -->``
    with ``blocks[NAME]``. Returns the new text and the names of the blocks it did not find."""
    out, position, open_name, found = [], 0, None, set()
    for match in _MARKER.finditer(text):
        closing, name = match.group(1) == "/", match.group(2)
        line = text.count("\n", 0, match.start()) + 1
        if not closing:
            if open_name is not None:
                raise ReportError(f"{source}, line {line}: <!-- report:{name} --> inside the open block {open_name}")
            if name not in blocks:
                raise ReportError(f"{source}, line {line}: unknown block report:{name} "
                                  f"(known: {', '.join(blocks)})")
            if name in found:
                raise ReportError(f"{source}, line {line}: block report:{name} appears twice")
            out.append(text[position:match.end()])
            open_name = name
        else:
            if name != open_name:
                raise ReportError(f"{source}, line {line}: <!-- /report:{name} --> closes no open block")
            out.append("\n" + blocks[name].strip("\n") + "\n" + match.group(0))
            found.add(name)
            open_name = None
        position = match.end()
    if open_name is not None:
        raise ReportError(f"{source}: block report:{open_name} is never closed (<!-- /report:{open_name} -->)")
    out.append(text[position:])
    return "".join(out), [name for name in blocks if name not in found]


def _link(target: Path, base: Path) -> str:
    return Path(os.path.relpath(target.resolve(), base.resolve())).as_posix()


def check_page(doc: Path) -> None:
    """ReportError unless ``doc`` exists with well-formed markers of at least one block (a block
    it lacks is a note of ``build_report``), checked before anything is written (``--collect``
    and the figures included)."""
    doc = Path(doc)
    if not doc.is_file():
        raise ReportError(f"results page {doc} does not exist")
    try:
        text = doc.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ReportError(f"results page {doc}: not UTF-8 text (byte {error.start})") from None
    _, missing = rewrite_blocks(text, {name: "" for name in BLOCKS}, str(doc))
    if len(missing) == len(BLOCKS):
        raise ReportError(f"results page {doc} has none of the report's blocks (<!-- report:NAME --> ... "
                          f"<!-- /report:NAME -->, NAME one of {', '.join(BLOCKS)}): nothing there to rebuild")


def build_report(results_dir: Path, doc: Path, media: Path | None = None) -> list[str]:
    """Figures into ``media`` (default: ``media/`` beside ``doc``) and the generated blocks of
    ``doc``. Returns notes (what was written, blocks the page lacks)."""
    results_dir, doc = Path(results_dir), Path(doc)
    media = Path(media) if media is not None else doc.parent / "media"
    check_page(doc)
    results = load_results(results_dir)
    text = doc.read_text()
    drawn = figures(results, media)
    media_link, results_link = _link(media, doc.parent), _link(results_dir, doc.parent)
    blocks = {
        "training-table": training_table(results, results_link),
        "training-figures": _figure_block("training", drawn["training"], results, media_link),
        "table1": table1(results),
        "retraining-table": retraining_table(results),
        "retraining-figures": _figure_block("retraining", drawn["retraining"], results, media_link, drawn["learner"]),
        "findings-table": findings_table(results),
        "retrained-table": retrained_table(results),
        "detection-table": detection_table(results),
        "online-recovery-table": online_recovery_table(results),
    }
    new_text, missing = rewrite_blocks(text, blocks, str(doc))
    changed = _write_if_changed(doc, new_text.encode())
    notes = [f"{sum(len(entries) for entries in drawn.values())} figures in {media}",
             f"{'rewrote' if changed else 'unchanged'} {doc}"]
    notes += [f"note: {doc} has no <!-- report:{name} --> block; not written" for name in missing]
    return notes
