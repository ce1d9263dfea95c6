"""``sero sweep SPEC``: a grid of ``sero train`` / ``sero retrain`` runs as Ray tasks.

A SPEC is a YAML file with a list of runs (and optional defaults for all of them):

    defaults: {steps: 200000, options: {save_every: 10000}}
    runs:
      - {task: hopper, method: sac, seed: 0, steps: 1000000}            # the training phase
      - {task: hopper, method: sero, seed: 0,                           # retraining from it
         checkpoint: runs/hopper-sac-seed0/final.safetensors}

Each run is the CLI command it names (``method: sac`` is ``sero train``, any other method
``sero retrain --method``) in its own process, inside a Ray task that holds one CPU. Its
directory is ``out`` (default ``<runs-dir>/<task>-<method>-seed<seed>``): a run whose
``final.safetensors`` exists and whose log reached its ``steps`` is skipped, one that was cut
off (or is asked for more steps) continues from its resume file, and a run whose
``checkpoint`` is another run's final file waits for that run.
"""
from __future__ import annotations

import contextlib
import fcntl
import functools
import io
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from sero_ros.core.checkpoint import CheckpointError, read_header
from sero_ros.core.methods import RETRAIN_METHODS
from sero_ros.resources import checkpoint_or_shipped
from sero_ros.run_dir import (FINAL_FILE, LOCK_FILE, RESUME_FILE, check_resume, last_progress, learner_start,
                              run_dir_name, run_finished)
from sero_ros.stop_signals import interrupt_on_stop_signals
from sero_ros.tasks import TASK_NAMES

RUN_FIELDS = {"task": str, "method": str, "seed": int, "steps": int, "checkpoint": str, "out": str,
              "options": dict}
REQUIRED_FIELDS = ("task", "method", "steps")
SWEEP_SET = {"task", "method", "seed", "steps", "checkpoint", "out", "threads", "no_progress"}
"""Options of ``sero train`` / ``sero retrain`` the sweep writes itself: not options of a run."""
SWEEP_METHODS = ("sac", *RETRAIN_METHODS)
"""What a run's ``method`` may be: ``sac`` (``sero train``) or a retraining method."""
STOP_TIMEOUT_S = 120.0
"""How long a stopped run may take to write its resume file before it is killed."""
POLL_S = 1.0
"""How often a task looks at its child and at the stop flag."""
ADDRESS_TIMEOUT_S = 5.0
"""How long the sweep waits for the head of a Ray cluster (``--address host:port``) to answer."""


class SpecError(ValueError):
    """A SPEC that cannot run; the message names the file, the line and the reason."""


@dataclass
class Run:
    """One run of a SPEC: the CLI arguments it stands for and where it writes."""

    name: str
    """Its directory, as the SPEC gives it (or as the default makes it)."""
    argv: list[str]
    out: Path
    steps: int
    line: int
    needs: list[str] = field(default_factory=list)
    """Names of the runs whose final checkpoint this one starts from."""

    @property
    def finished(self) -> bool:
        """It ended (``run_dir.run_finished``) and its log reached ``steps`` (a SPEC that asks a
        finished run for more steps continues it from its resume file)."""
        row = last_progress(self.out)
        return run_finished(self.out) and row is not None and int(row["step"]) >= self.steps

    @property
    def holder(self) -> str | None:
        """The process that holds the run's directory (``run.lock``, as ``sero train`` /
        ``retrain`` take it), None when no process does."""
        try:
            lock = (self.out / LOCK_FILE).open()
        except OSError:
            return None
        with lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_SH | fcntl.LOCK_NB)   # released as the file closes
            except BlockingIOError:
                return lock.read().strip() or "?"
        return None

    @property
    def state(self) -> str:
        """Where the run stands before a sweep: finished, running (process N) or to run."""
        if self.finished:
            return "finished"
        holder = self.holder
        return f"running (process {holder})" if holder else "to run"


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML that refuses a key given twice in one mapping (PyYAML keeps the last, silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        first_line: dict[object, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in first_line:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice (first on line {first_line[key]})", key_node.start_mark)
            first_line[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep)


def load_spec(path: Path, runs_dir: Path = Path("runs")) -> list[Run]:
    """The runs of the SPEC at ``path``, each checked by the CLI's own parser; raises
    ``SpecError`` naming the line and the reason before anything starts."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise SpecError(f"{path}: cannot read the SPEC ({error.strerror or error})") from error
    except UnicodeDecodeError as error:
        raise SpecError(f"{path}: not a SPEC: not UTF-8 text (byte {error.start}: {error.reason})") from None
    try:
        document = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader
        root = yaml.compose(text)
    except yaml.YAMLError as error:
        raise SpecError(f"{path}: not YAML ({error})") from error
    if not isinstance(document, dict) or not isinstance(document.get("runs"), list) or not document["runs"]:
        raise SpecError(f"{path}: a SPEC is a mapping with a non-empty list 'runs'")
    unknown = set(document) - {"defaults", "runs"}
    if unknown:
        raise SpecError(f"{path}: unknown top-level key(s) {sorted(unknown)}; a SPEC has 'defaults' and 'runs'")
    defaults = document.get("defaults") or {}
    lines = _key_lines(root)
    where = f"{path}:{lines.get('defaults', 1)}"
    if not isinstance(defaults, dict):
        raise SpecError(f"{where}: 'defaults' must be a mapping")
    for name, value in defaults.items():
        _check_field(where, f"defaults: unknown field '{name}'", name, value)
    runs = [_run(path, line, defaults, entry, runs_dir) for line, entry in zip(lines["runs"], document["runs"])]
    outs: dict[Path, Run] = {}
    for run in runs:
        other = outs.setdefault(run.out.resolve(), run)
        if other is not run:
            raise SpecError(f"{path}:{run.line}: writes to {run.out} like the run on line {other.line}; "
                            "give one of them another seed or 'out'")
    finals = {(run.out / FINAL_FILE).resolve(): run.name for run in runs}
    for run in runs:
        if "--checkpoint" in run.argv:
            checkpoint = Path(_argument(run, "--checkpoint")).resolve()
            if checkpoint in finals:
                run.needs.append(finals[checkpoint])
            elif checkpoint.is_dir():
                raise SpecError(f"{path}:{run.line}: checkpoint {checkpoint} is a directory, not a checkpoint file")
            elif not checkpoint.is_file():
                raise SpecError(f"{path}:{run.line}: checkpoint {checkpoint} does not exist, and no run of "
                                "this SPEC writes it")
            else:
                _check_trained(f"{path}:{run.line}", checkpoint, _argument(run, "--task"))
    by_name = {run.name: run for run in runs}
    for run in runs:
        chain = _cycle(run, by_name, [])
        if chain:
            raise SpecError(f"{path}:{run.line}: starts from its own final checkpoint, through "
                            + " -> ".join(chain) + "; no run of the cycle could start")
    return runs


def _argument(run: Run, flag: str) -> str:
    """The value ``run.argv`` gives ``flag``."""
    return run.argv[run.argv.index(flag) + 1]


def _check_trained(where: str, checkpoint: Path, task: str) -> None:
    """A retraining run's checkpoint must be a finished training checkpoint of its task, which
    ``sero retrain`` checks only once the run has started (offline.retrain): loaded as it
    loads it (to learn: its learner state is checked too), with the same reasons."""
    reason = _why_not_trained(checkpoint.resolve(), task)
    if reason is not None:
        raise SpecError(f"{where}: {reason}")


@functools.cache
def _why_not_trained(checkpoint: Path, task: str) -> str | None:
    """Once per checkpoint and task: a grid names the same few policies in many runs."""
    from sero_ros.core.agent import load_for_task   # torch: only where a checkpoint is loaded

    try:
        load_for_task(checkpoint, task, learning=True)
    except CheckpointError as error:
        return str(error)
    return None


def _cycle(run: Run, by_name: dict[str, Run], path: list[str]) -> list[str]:
    """The names of a dependency cycle through ``run`` ([] when none)."""
    if run.name in path:
        return [*path[path.index(run.name):], run.name]
    for need in run.needs:
        found = _cycle(by_name[need], by_name, [*path, run.name])
        if found:
            return found
    return []


def _key_lines(root: yaml.Node) -> dict:
    """1-based line of the top-level 'defaults' key, and of each entry of the 'runs' list."""
    lines: dict = {}
    for key, value in root.value:
        if key.value == "defaults":
            lines["defaults"] = key.start_mark.line + 1
        elif key.value == "runs":
            lines["runs"] = [item.start_mark.line + 1 for item in value.value]
    return lines


def _check_field(where: str, unknown: str, name: object, value: object) -> None:
    if name not in RUN_FIELDS:
        raise SpecError(f"{where}: {unknown} (fields: {', '.join(RUN_FIELDS)})")
    kind = RUN_FIELDS[name]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise SpecError(f"{where}: '{name}' must be {kind.__name__}, got {value!r}")


def _run(path: Path, line: int, defaults: dict, entry: object, runs_dir: Path) -> Run:
    where = f"{path}:{line}"
    if not isinstance(entry, dict):
        raise SpecError(f"{where}: a run is a mapping of {', '.join(RUN_FIELDS)}")
    for name, value in entry.items():
        _check_field(where, f"unknown field '{name}'", name, value)
    options = {**(defaults.get("options") or {}), **(entry.get("options") or {})}
    run = {**{k: v for k, v in defaults.items() if k != "options"}, **entry, "options": options}
    for name in REQUIRED_FIELDS:
        if name not in run:
            raise SpecError(f"{where}: missing field '{name}'")
    if run["task"] not in TASK_NAMES:
        raise SpecError(f"{where}: unknown task {run['task']!r} (tasks: {', '.join(TASK_NAMES)})")
    if run["method"] not in SWEEP_METHODS:
        raise SpecError(f"{where}: unknown method {run['method']!r} (methods: {', '.join(SWEEP_METHODS)})")
    training = run["method"] == "sac"
    if training and "checkpoint" in run:
        raise SpecError(f"{where}: 'checkpoint' is for retraining runs; method sac trains from scratch")
    seed = run.get("seed", 0)
    out = Path(run["out"]) if "out" in run else runs_dir / run_dir_name(run["task"], run["method"], seed)
    argv = ["train" if training else "retrain", "--task", run["task"], "--seed", str(seed),
            "--steps", str(run["steps"]), "--out", str(out), "--threads", "1", "--no-progress"]
    if not training:
        argv += ["--method", run["method"]]
        if "checkpoint" in run:
            argv += ["--checkpoint", run["checkpoint"]]
    for option, value in options.items():
        name = str(option).replace("-", "_")
        if name in SWEEP_SET:
            # given twice, argparse keeps the last: a run could write another run's directory
            raise SpecError(f"{where}: option '{option}' is "
                            + (f"the run's field '{name}': give it beside 'options'" if name in RUN_FIELDS
                               else "set by the sweep (one thread per run, no progress bar)"))
        if name == "help":
            raise SpecError(f"{where}: 'help' is no option of a run (see sero {argv[0]} --help)")
        flag = "--" + str(option).replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is False:
            # a flag left off; an option that takes a value has no 'false'
            if _parse(argv + [flag])[1] is not None:
                raise SpecError(f"{where}: option '{option}' takes a value, got false")
        else:
            argv += [flag, str(value)]
    parsed = _check_arguments(where, argv, set_by_sweep={
        "task": run["task"], "seed": seed, "steps": run["steps"], "out": out, "threads": 1, "no_progress": True,
        **({} if training else {"method": run["method"]}),
        **({"checkpoint": Path(run["checkpoint"])} if "checkpoint" in run else {})})
    result = Run(name=str(out), argv=argv, out=out, steps=run["steps"], line=line)
    _check_out(where, out)
    _check_final(where, result, parsed)
    if not result.finished:   # a finished run is skipped: its resume file is at its last step, whatever steps asks
        _check_resume_file(where, result, parsed)
    return result


def _parse(argv: list[str]):
    """The CLI parser's namespace for ``argv``, or its reason for refusing it."""
    from sero_ros.cli import build_parser

    errors = io.StringIO()
    with contextlib.redirect_stderr(errors), contextlib.redirect_stdout(io.StringIO()):
        try:
            return build_parser().parse_args(argv), None
        except SystemExit:
            lines = errors.getvalue().strip().splitlines()
            return None, (lines[-1].split("error: ", 1)[-1] if lines else "it exits without running")


def _check_arguments(where: str, argv: list[str], set_by_sweep: dict[str, object]):
    """Refuse what ``sero train`` / ``sero retrain`` itself would refuse, with its reason, and
    an option that argparse takes for one the sweep sets (an abbreviation: ``ou`` is --out)."""
    parsed, reason = _parse(argv)
    if reason is not None:
        raise SpecError(f"{where}: {reason}")
    for name, value in set_by_sweep.items():
        if getattr(parsed, name) != value:
            raise SpecError(f"{where}: an option of this run sets '{name}' to {getattr(parsed, name)!r} "
                            f"(argparse takes abbreviations): the sweep sets it, as {value!r}")
    return parsed


def _check_out(where: str, out: Path) -> None:
    """A run's directory is a directory, or can be made: a file there would fail the run as it starts."""
    existing = next(p for p in (out.absolute(), *out.absolute().parents) if p.exists())
    if existing.is_dir():
        return
    if existing == out.absolute():
        raise SpecError(f"{where}: out {out} is a file, not a run directory")
    raise SpecError(f"{where}: out {out} lies in {existing}, which is a file, not a directory")


def _check_final(where: str, run: Run, parsed) -> None:
    """A final checkpoint already in the run's directory must be this run's, or the sweep would
    skip the run and keep another's results."""
    final = run.out / FINAL_FILE
    if not final.exists():
        return
    try:
        header = read_header(final)
    except CheckpointError as error:
        raise SpecError(f"{where}: {final} is there but is no checkpoint ({error}); move it away to run "
                        "this run") from None
    wanted = {"task": parsed.task, "method": "sac" if parsed.command == "train" else parsed.method,
              "seed": parsed.seed}
    found = {"task": header.task, "method": header.method, "seed": header.extra.get("seed")}
    if parsed.command == "retrain":
        wanted["learner start"] = learner_start(parsed.keep_learner_state)
        found["learner start"] = header.extra.get("learner_start")
        wanted["checkpoint"] = checkpoint_or_shipped(parsed.checkpoint, parsed.task).resolve()
        found["checkpoint"] = Path(header.extra["checkpoint"]).resolve() if "checkpoint" in header.extra else None
    differ = [f"{what} {found[what]!r} (this run: {wanted[what]!r})" for what in wanted
              if found[what] is not None and found[what] != wanted[what]]
    if differ:
        raise SpecError(f"{where}: {final} is another run's: " + ", ".join(differ)
                        + "; give this run another 'out', or move that directory away")


def _check_resume_file(where: str, run: Run, parsed) -> None:
    """A resume file in the run's directory must be this run's, at a step within its ``steps``,
    or ``sero train`` / ``retrain`` refuses it as the run starts (offline._resume): the same
    refusal, before anything starts."""
    resume = run.out / RESUME_FILE
    if not resume.exists():
        return
    try:
        header = read_header(resume)
        step = int(header.extra.get("run_step", 0))
        if step > run.steps:
            raise CheckpointError(f"{resume} is at step {step}, beyond --steps {run.steps}: give steps: {step} "
                                  "or more to continue the run")
        phase = ({"method": "sac", "hidden_size": parsed.hidden, "dropout_p": parsed.dropout,
                  "mc_samples": parsed.mc_samples} if parsed.command == "train" else
                 {"method": parsed.method, "divergence": parsed.divergence,
                  "keep_learner_state": parsed.keep_learner_state})
        check_resume(resume, header, task=parsed.task, seed=parsed.seed, replay_capacity=parsed.replay,
                     random_steps=parsed.random_steps, batch_size=parsed.batch_size, bf16_matmuls=parsed.bf16,
                     **phase)
    except CheckpointError as error:
        raise SpecError(f"{where}: {error}") from None


class StopFlag:
    """Set by the driver on Ctrl-C, polled by every running task (a Ray actor: it reaches
    tasks on other machines of a cluster too)."""

    def __init__(self) -> None:
        self.requested = False

    def set(self) -> None:
        self.requested = True

    def get(self) -> bool:
        return self.requested


def _child_setup(nice: int) -> None:
    """In the child before exec: Ray's workers block or ignore SIGINT, and a child inherits
    that; the run must see it to stop with its resume file. ``nice`` lowers its priority."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.nice(nice)
    if nice:
        # With autogroup scheduling (Linux's default) nice ranks threads only within their session's
        # group, and the run has a session of its own: its group gets the same nice, so that the run
        # also yields to the other sessions (a demo, a test suite) of the machine.
        with contextlib.suppress(OSError):
            Path("/proc/self/autogroup").write_text(f"{nice}\n")


def _run_command(argv: list[str], log: str, cwd: str, stop_flag, nice: int = 0) -> int:
    """Body of a run's Ray task: the CLI in a child process, in the sweep's working directory
    (relative paths of the SPEC mean the same there). When the stop flag is set the child
    gets SIGINT: it finishes its step, writes its resume file and exits 130."""
    import ray

    log_path = Path(cwd) / log
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("a", encoding="utf-8") as output:
        child = subprocess.Popen([sys.executable, "-m", "sero_ros.cli", *argv], stdout=output,
                                 stderr=subprocess.STDOUT, cwd=cwd, start_new_session=True,
                                 preexec_fn=lambda: _child_setup(nice))
        try:
            while child.poll() is None:
                time.sleep(POLL_S)
                if ray.get(stop_flag.get.remote()):
                    break
        except KeyboardInterrupt:
            pass
        if child.returncode is None:
            child.send_signal(signal.SIGINT)
            try:
                child.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        return child.returncode


def run_sweep(runs: list[Run], max_parallel: int, address: str | None = None,
              report_every_s: float = 60.0, nice: int = 0, say=print) -> dict[str, str]:
    """Run ``runs`` on Ray, at most ``max_parallel`` at once; returns each run's outcome
    (finished, skipped, failed (exit N), stopped, not started). Ctrl-C stops the running
    ones with their resume files written (SIGTERM and SIGHUP too), and returns."""
    import ray

    outcome = {}
    for run in runs:
        state = run.state
        if state == "finished":
            outcome[run.name] = "skipped (finished before)"
            say(f"sweep: {run.name}: skipped, {FINAL_FILE} exists")
        elif state != "to run":
            outcome[run.name] = f"not started ({state})"
            say(f"sweep: {run.name}: {outcome[run.name]}")
    waiting = [run for run in runs if run.name not in outcome]
    if not waiting:
        return outcome
    _check_address(address)
    ray.init(address=address, num_cpus=None if address else max_parallel, include_dashboard=False,
             log_to_driver=False, configure_logging=False)
    task = ray.remote(num_cpus=1, max_retries=0)(_run_command)
    stop_flag = ray.remote(num_cpus=0)(StopFlag).remote()
    running: dict[object, Run] = {}
    last_report = time.monotonic()
    # SIGTERM (a `kill`, a job scheduler) and SIGHUP (a closed terminal, unless under nohup) stop
    # the sweep as Ctrl-C does: resume files written.
    with interrupt_on_stop_signals():
        try:
            while waiting or running:
                for run in [r for r in waiting if all(outcome.get(n, "").startswith(("finished", "skipped"))
                                                       for n in r.needs)]:
                    if len(running) >= max_parallel:
                        break
                    waiting.remove(run)
                    say(f"sweep: {run.name}: started (sero {' '.join(run.argv)})")
                    running[task.remote(run.argv, str(run.out / "sweep.log"), os.getcwd(), stop_flag, nice)] = run
                blocked = [r for r in waiting if any(outcome.get(n, "").startswith(("failed", "not started"))
                                                     for n in r.needs)]
                for run in blocked:
                    waiting.remove(run)
                    outcome[run.name] = "not started (a run it starts from failed or did not start)"
                if not running:
                    break
                done, _ = ray.wait(list(running), num_returns=1, timeout=5.0)
                for ref in done:
                    run = running.pop(ref)
                    try:
                        code = ray.get(ref)
                    except Exception as error:  # noqa: BLE001 - the task itself failed: that run only, the others go on
                        cause = getattr(error, "cause", None) or error   # a RayTaskError carries the task's exception
                        outcome[run.name] = f"failed (error {type(cause).__name__}: {cause})"
                        say(f"sweep: {run.name}: {outcome[run.name]}")
                        continue
                    outcome[run.name] = "finished" if code == 0 and run.finished else f"failed (exit {code})"
                    say(f"sweep: {run.name}: {outcome[run.name]}; log {run.out / 'sweep.log'}")
                if time.monotonic() - last_report >= report_every_s:
                    last_report = time.monotonic()
                    for run in running.values():
                        say(f"sweep: {run.name}: {progress_line(run) or f'step 0 of {run.steps}'}")
        except KeyboardInterrupt:
            ray.get(stop_flag.set.remote())   # first: a message could fail (a terminal gone)
            say(f"sweep: stopping {len(running)} run(s); each writes its resume file (up to {STOP_TIMEOUT_S:.0f} s)")
            for ref, run in running.items():
                try:
                    code = ray.get(ref, timeout=STOP_TIMEOUT_S + 10 * POLL_S)
                except Exception as error:  # noqa: BLE001 - report each run, whatever became of it
                    code = f"no exit code: {type(error).__name__}"
                outcome[run.name] = (f"stopped at {progress_line(run) or f'step 0 of {run.steps}'} (exit {code}); "
                                     "the same command continues it")
                say(f"sweep: {run.name}: {outcome[run.name]}")
        finally:
            for run in waiting:
                outcome.setdefault(run.name, "not started")
            ray.shutdown()
    return outcome


def _check_address(address: str | None) -> None:
    """ConnectionError unless something answers at a ``host:port`` address: Ray retries an
    address with no cluster for minutes, saying only that it cannot reach it. ``auto`` and
    ``ray://`` addresses are left to Ray."""
    if address is None or address == "auto" or address.startswith("ray://"):
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ConnectionError(f"no Ray cluster at {address}: give its head's host:port, 'auto' or ray://host:port")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=ADDRESS_TIMEOUT_S).close()
    except OSError as error:
        raise ConnectionError(f"no Ray cluster at {address} ({error.strerror or error})") from None


def progress_line(run: Run) -> str:
    """Where a run stands by its progress log ('' when it has logged nothing yet)."""
    row = last_progress(run.out)
    if row is None:
        return ""
    line = f"step {row['step']} of {run.steps}, last evaluation {float(row['eval_return_mean']):.1f}"
    try:
        rate = float(row.get("steps_per_s") or "nan")
    except ValueError:
        rate = math.nan
    left = run.steps - int(row["step"])
    if not (rate > 0 and left > 0):   # the rate of the process that wrote the row (NaN fails the test)
        return line
    if row.get("updates") == "0":
        # Random actions without updates run several times faster than learning: no estimate.
        return line + f", {rate:.1f} steps/s (random actions, no updates yet)"
    return line + f", {rate:.1f} steps/s ({_duration(left / rate)} to go at that rate)"


def _duration(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 5400 else f"{max(1, round(seconds / 60))} min"
