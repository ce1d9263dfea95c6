"""sero sweep: SPEC checks (no Ray), and a tiny grid through Ray with skip-on-rerun."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from sero_ros import cli
from sero_ros.core.checkpoint import CheckpointHeader, save_checkpoint
from sero_ros.run_dir import FINAL_FILE, RESUME_FILE
from sero_ros.resources import shipped_checkpoint
from sero_ros.sweep import SpecError, load_spec

SHIPPED = shipped_checkpoint("hopper")

TINY_OPTIONS = "{eval_every: 100, eval_episodes: 1, batch_size: 32, replay: 2000, random_steps: 50, save_every: 100}"


def _spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    return path


def test_a_spec_becomes_cli_runs_with_defaults_and_dependencies(tmp_path: Path) -> None:
    spec = _spec(tmp_path, f"""\
defaults:
  steps: 200
  options: {TINY_OPTIONS}
runs:
  - {{task: hopper, method: sac, options: {{hidden: 32}}}}
  - {{task: hopper, method: sero, seed: 2, steps: 100, checkpoint: {tmp_path}/runs/hopper-sac-seed0/final.safetensors,
     options: {{keep_learner_state: true}}}}
""")
    train, retrain = load_spec(spec, tmp_path / "runs")
    assert train.name == str(tmp_path / "runs" / "hopper-sac-seed0") and train.out == tmp_path / "runs" / "hopper-sac-seed0"
    assert train.argv[:7] == ["train", "--task", "hopper", "--seed", "0", "--steps", "200"]
    assert "--hidden" in train.argv and "--eval-every" in train.argv and train.needs == []
    assert retrain.argv[0] == "retrain" and retrain.argv[retrain.argv.index("--method") + 1] == "sero"
    assert "--keep-learner-state" in retrain.argv and "--hidden" not in retrain.argv
    assert retrain.needs == [train.name] and retrain.steps == 100


@pytest.mark.parametrize("run, reason", [
    ("{task: hoper, method: sac, steps: 10}", r"spec.yaml:3: unknown task 'hoper'"),
    ("{task: hopper, method: sero-x, steps: 10}", r"spec.yaml:3: unknown method 'sero-x'"),
    ("{task: hopper, method: sac}", r"spec.yaml:3: missing field 'steps'"),
    ("{task: hopper, method: sac, steps: ten}", r"spec.yaml:3: 'steps' must be int, got 'ten'"),
    ("{task: hopper, method: sac, steps: 10, sed: 1}", r"spec.yaml:3: unknown field 'sed'"),
    ("{task: hopper, method: sac, steps: 10, options: {hiden: 3}}", r"spec.yaml:3: unrecognized arguments: --hiden 3"),
    ("{task: hopper, method: sac, steps: 10, options: {dropout: 2}}", r"spec.yaml:3: argument --dropout: must be in"),
    ("{task: hopper, method: sac, steps: 10, checkpoint: x}", r"spec.yaml:3: 'checkpoint' is for retraining runs"),
    ("{task: hopper, method: sac, steps: 10, seed: 1, options: {out: runs/x}}",
     r"spec.yaml:3: option 'out' is the run's field 'out': give it beside 'options'"),
    ("{task: hopper, method: sac, steps: 10, seed: 1, options: {seed: 5}}", r"spec.yaml:3: option 'seed' is the run's field"),
    ("{task: hopper, method: sac, steps: 10, seed: 1, options: {no-progress: true}}",
     r"spec.yaml:3: option 'no-progress' is set by the sweep"),
    ("{task: hopper, method: sac, steps: 20}", r"spec.yaml:3: writes to runs/hopper-sac-seed0 like the run on line 2"),
    ("{task: hopper, method: sero, steps: 10, checkpoint: runs/hopper-sac-seed9/final.safetensors}",
     r"spec.yaml:3: checkpoint .*hopper-sac-seed9/final.safetensors does not exist, and no run of this SPEC writes it"),
    # argparse takes abbreviations: these would set the sweep's own options
    ("{task: hopper, method: sac, steps: 10, seed: 1, options: {ou: runs/elsewhere}}",
     r"spec.yaml:3: an option of this run sets 'out' to .*elsewhere.* the sweep sets it"),
    ("{task: hopper, method: sac, steps: 10, seed: 1, options: {ste: 5}}", r"spec.yaml:3: .*sets 'steps' to 5"),
    ("{task: hopper, method: sac, steps: 10, seed: 1, options: {help: true}}", r"spec.yaml:3: 'help' is no option"),
    ("{task: hopper, method: sac, steps: 10, seed: 1, options: [save_every, 10]}",
     r"spec.yaml:3: 'options' must be dict"),
    ("{task: hopper, method: sac, steps: 10, seed: 1, options: {save_every: false}}",
     r"spec.yaml:3: option 'save_every' takes a value, got false"),
    ("{task: hopper, method: sac, steps: 10, seed: 1, steps: 20}", r"key 'steps' given twice \(first on line 3\)"),
    ("{task: hopper, method: sero, steps: 10, seed: 1, out: runs/loop, checkpoint: runs/loop/final.safetensors}",
     r"spec.yaml:3: starts from its own final checkpoint, through runs/loop -> runs/loop"),
])
def test_a_bad_run_is_refused_with_its_line_and_reason(tmp_path: Path, run: str, reason: str) -> None:
    spec = _spec(tmp_path, f"runs:\n  - {{task: hopper, method: sac, steps: 10}}\n  - {run}\n")
    with pytest.raises(SpecError, match=reason):
        load_spec(spec)


def test_the_committed_specs_load_on_a_fresh_clone(tmp_path: Path, monkeypatch) -> None:
    """experiments/*.yaml start from the shipped checkpoints (all four 1M-step policies since
    session 25) or from nothing (training entries), so they load with no runs/ at all."""
    repo = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "checkpoints").symlink_to(repo / "checkpoints")
    grid = load_spec(repo / "experiments" / "grid.yaml")
    assert load_spec(repo / "experiments" / "protocol.yaml")
    assert not (tmp_path / "runs").exists()
    continued = {run.name for run in load_spec(repo / "experiments" / "grid_1m.yaml")}
    assert continued == {f"runs/{task}-sero-seed0" for task in ("hopper", "walker2d", "ant", "half_cheetah")}
    # Where the grid still lists a SeRO seed-0 run (the others finished on a machine that lost
    # runs/, so the 1M runs start them again), the continuation writes the same directory.
    assert {run.name for run in grid if run.name.endswith("-sero-seed0")} <= continued


def test_the_cli_refuses_a_bad_spec_before_starting_anything(tmp_path: Path, capsys) -> None:
    spec = _spec(tmp_path, "runs:\n  - {task: hopper, method: sac, steps: 10, seed: -1}\n")
    assert cli.main(["sweep", str(spec), "--runs-dir", str(tmp_path / "runs")]) == 2
    error = capsys.readouterr().err
    assert error.startswith("sero: error: ") and "spec.yaml:2: argument --seed: must be in" in error, error
    assert not (tmp_path / "runs").exists()
    assert cli.main(["sweep", str(tmp_path / "missing.yaml")]) == 2
    assert "cannot read the SPEC" in capsys.readouterr().err


def test_a_spec_that_is_not_utf8_is_refused_with_the_byte(tmp_path: Path, capsys) -> None:
    spec = tmp_path / "spec.yaml"
    spec.write_bytes(b"runs:\n  - {task: hopper, method: sac, steps: 10}  # caf\xe9\n")
    assert cli.main(["sweep", str(spec), "--dry-run"]) == 2
    assert capsys.readouterr().err == f"sero: error: {spec}: not a SPEC: not UTF-8 text (byte 55: invalid continuation byte)\n"


def test_a_tiny_grid_runs_through_ray_and_a_rerun_skips_it(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)   # relative paths of the SPEC are the sweep's working directory's
    _spec(tmp_path, f"""\
defaults:
  options: {TINY_OPTIONS}
runs:
  - {{task: hopper, method: sac, steps: 200, options: {{hidden: 32, mc_samples: 5}}}}
  - {{task: hopper, method: sero, steps: 100, checkpoint: runs/hopper-sac-seed0/final.safetensors}}
""")
    assert cli.main(["sweep", "spec.yaml", "--max-parallel", "2"]) == 0
    output = capsys.readouterr().out
    for name in ("hopper-sac-seed0", "hopper-sero-seed0"):
        run = tmp_path / "runs" / name
        assert (run / FINAL_FILE).exists() and (run / "progress.csv").exists(), output
        assert f"{name}: finished" in output
    # the retraining run started from the training run's final checkpoint, after it
    assert output.index("hopper-sac-seed0: finished") < output.index("hopper-sero-seed0: started")
    stamp = (tmp_path / "runs" / "hopper-sero-seed0" / FINAL_FILE).stat().st_mtime_ns
    assert cli.main(["sweep", "spec.yaml"]) == 0
    output = capsys.readouterr().out
    assert output.count("skipped") >= 2 and "started" not in output, output
    assert (tmp_path / "runs" / "hopper-sero-seed0" / FINAL_FILE).stat().st_mtime_ns == stamp


def test_an_out_that_is_a_file_is_refused_at_load(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("not a run\n")
    for out, reason in ((tmp_path / "afile", "is a file, not a run directory"),
                        (tmp_path / "afile" / "run", f"lies in {tmp_path / 'afile'}, which is a file")):
        with pytest.raises(SpecError, match=r"spec.yaml:2: out .* " + re.escape(reason)):
            load_spec(_spec(tmp_path, f"runs:\n  - {{task: hopper, method: sac, steps: 10, out: {out}}}\n"))


def test_a_run_whose_task_fails_is_failed_and_the_others_go_on(tmp_path: Path, monkeypatch) -> None:
    """A Ray task that raises (here: its log's directory is a file, as when the directory is
    replaced after the SPEC was loaded) fails its run only; the other run finishes."""
    from sero_ros.sweep import Run, run_sweep

    monkeypatch.chdir(tmp_path)
    (good,) = load_spec(_spec(tmp_path, f"runs:\n  - {{task: hopper, method: sac, steps: 100, options: {TINY_OPTIONS}}}\n"),
                        tmp_path / "runs")
    (tmp_path / "afile").write_text("not a run\n")
    bad = Run(str(tmp_path / "afile"), good.argv, tmp_path / "afile", steps=100, line=3)
    said: list[str] = []
    outcome = run_sweep([bad, good], max_parallel=2, say=said.append)
    assert outcome[good.name] == "finished", (outcome, said)
    assert outcome[bad.name].startswith("failed (error FileExistsError: "), outcome
    assert (good.out / FINAL_FILE).exists() and (tmp_path / "afile").read_text() == "not a run\n"


@pytest.mark.parametrize("address, reason", [("127.0.0.1:1", " (Connection refused)"),
                                             ("localhost", ": give its head's host:port, 'auto' or ray://host:port")])
def test_an_address_with_no_ray_cluster_is_refused_at_once(tmp_path: Path, address: str, reason: str) -> None:
    """Ray itself would retry it for minutes."""
    _spec(tmp_path, "runs:\n  - {task: hopper, method: sac, steps: 10}\n")
    child = subprocess.run([sys.executable, "-m", "sero_ros.cli", "sweep", "spec.yaml", "--address", address],
                           cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert (child.returncode, child.stderr) == (2, f"sero: error: no Ray cluster at {address}{reason}\n")
    assert not (tmp_path / "runs").exists()


def test_a_dry_run_lists_each_run_where_it_stands_and_starts_nothing(tmp_path: Path, capsys) -> None:
    spec = _spec(tmp_path, f"""\
runs:
  - {{task: hopper, method: sac, steps: 200}}
  - {{task: hopper, method: sero, steps: 100, checkpoint: {tmp_path}/runs/hopper-sac-seed0/final.safetensors}}
""")
    train = tmp_path / "runs" / "hopper-sac-seed0"
    train.mkdir(parents=True)
    (train / "progress.csv").write_text("step,eval_return_mean,wall_s\n100,12.5,2.0\n")
    assert cli.main(["sweep", str(spec), "--runs-dir", str(tmp_path / "runs"), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{train}: to run (step 100 of 200, last evaluation 12.5): sero train --task hopper")
    assert lines[1].startswith(f"{tmp_path / 'runs' / 'hopper-sero-seed0'}: to run after {train}: sero retrain")
    assert sorted(p.name for p in train.iterdir()) == ["progress.csv"]
    assert not (tmp_path / "runs" / "hopper-sero-seed0").exists()


def _checkpoint(path: Path, task: str = "hopper", method: str = "sac", updates: int = 50, **extra) -> None:
    """A checkpoint file with only a header: what the sweep reads of a run's files."""
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, CheckpointHeader(task=task, obs_size=11, action_size=3, hidden_size=8, dropout_p=0.1,
                                           mc_samples=2, updates=updates, method=method, extra=extra), {})


def test_a_finished_run_asked_for_more_steps_is_not_finished(tmp_path: Path) -> None:
    from sero_ros.sweep import Run

    out = tmp_path / "run"
    _checkpoint(out / FINAL_FILE, run_step=100)
    _checkpoint(out / RESUME_FILE, run_step=100)
    (out / "progress.csv").write_text("step,eval_return_mean,wall_s\n100,1.0,2.0\n")
    assert Run("r", [], out, steps=100, line=1).finished
    assert not Run("r", [], out, steps=200, line=1).finished
    # Continued to 200 since: its log goes past the final's step, then its resume file too.
    (out / "progress.csv").write_text("step,eval_return_mean,wall_s\n100,1.0,2.0\n150,1.0,2.0\n")
    assert not Run("r", [], out, steps=100, line=1).finished
    _checkpoint(out / FINAL_FILE)                        # a final of before run_step was recorded
    assert Run("r", [], out, steps=100, line=1).finished
    _checkpoint(out / RESUME_FILE, updates=70, run_step=170)
    assert not Run("r", [], out, steps=100, line=1).finished
    (out / FINAL_FILE).write_bytes(b"")                  # not a checkpoint: not a finished run
    (out / RESUME_FILE).unlink()
    assert not Run("r", [], out, steps=100, line=1).finished


def test_spec_errors_in_defaults_and_twice_given_lists_name_their_line(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match=r"spec.yaml:2: defaults: unknown field 'stepz'"):
        load_spec(_spec(tmp_path, "# a grid\ndefaults: {stepz: 5}\nruns:\n  - {task: hopper, method: sac, steps: 10}\n"))
    with pytest.raises(SpecError, match=r"spec.yaml:1: 'options' must be dict, got 'fast'"):
        load_spec(_spec(tmp_path, "defaults: {options: fast}\nruns:\n  - {task: hopper, method: sac, steps: 10}\n"))
    with pytest.raises(SpecError, match=r"key 'runs' given twice \(first on line 1\)"):
        load_spec(_spec(tmp_path, "runs:\n  - {task: hopper, method: sac, steps: 10}\n"
                                  "runs:\n  - {task: ant, method: sac, steps: 10}\n"))


def test_a_final_checkpoint_of_another_run_in_the_runs_directory_is_refused(tmp_path: Path) -> None:
    """Else the sweep would skip the run as finished and keep the other run's results."""
    out = tmp_path / "runs" / "hopper-sero-seed1"
    spec = _spec(tmp_path, f"runs:\n  - {{task: hopper, method: sero, steps: 10, seed: 1, "
                           f"checkpoint: {SHIPPED}}}\n")
    _checkpoint(out / FINAL_FILE, method="sero", seed=1, checkpoint=str(SHIPPED), learner_start="fresh")
    (run,) = load_spec(spec, tmp_path / "runs")                        # its own final: fine
    _checkpoint(out / FINAL_FILE, method="sero", seed=1, checkpoint=str(SHIPPED), learner_start="kept")
    with pytest.raises(SpecError, match=r"spec.yaml:2: .*final.safetensors is another run's: learner start "
                                        r"'kept' \(this run: 'fresh'\)"):
        load_spec(spec, tmp_path / "runs")
    _checkpoint(out / FINAL_FILE, method="sero", seed=1, checkpoint="checkpoints/hopper_300k.safetensors")
    with pytest.raises(SpecError, match=r"is another run's: checkpoint .*hopper_300k"):
        load_spec(spec, tmp_path / "runs")
    (out / FINAL_FILE).write_bytes(b"garbage")
    with pytest.raises(SpecError, match=r"final.safetensors is there but is no checkpoint"):
        load_spec(spec, tmp_path / "runs")


@pytest.mark.parametrize("make, reason", [
    (lambda tmp: shipped_checkpoint("ant"), "ant.safetensors: checkpoint is for task 'ant', not 'hopper'"),
    (lambda tmp: _written(tmp / "three.safetensors", b"abc"), "three.safetensors: truncated checkpoint (3 bytes)"),
    (lambda tmp: _without_sigma_max(tmp / "resume.safetensors"), "resume.safetensors: checkpoint has no sigma_max"),
    (lambda tmp: _made_dir(tmp / "adir"), "checkpoint " + "{tmp}/adir is a directory, not a checkpoint file"),
    (lambda tmp: _with_diverged_critic(tmp / "diverged.safetensors"), "the learner had diverged when it was saved"),
])
def test_a_checkpoint_no_run_could_start_from_is_refused_at_load(tmp_path: Path, make, reason: str) -> None:
    """What `sero retrain` would refuse the moment the run starts: a checkpoint of another robot,
    a file that is no checkpoint, one without sigma_max (a resume file), a directory."""
    checkpoint = make(tmp_path)
    spec = _spec(tmp_path, f"runs:\n  - {{task: hopper, method: sero, steps: 10, checkpoint: {checkpoint}}}\n")
    with pytest.raises(SpecError, match=r"spec.yaml:2: .*" + re.escape(reason.format(tmp=tmp_path))):
        load_spec(spec, tmp_path / "runs")
    assert load_spec(_spec(tmp_path, f"runs:\n  - {{task: hopper, method: sero, steps: 10, checkpoint: {SHIPPED}}}\n"),
                     tmp_path / "runs")


def _written(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _made_dir(path: Path) -> Path:
    path.mkdir()
    return path


def _without_sigma_max(path: Path) -> Path:
    from sero_ros.core.checkpoint import load_checkpoint

    header, tensors = load_checkpoint(SHIPPED)
    save_checkpoint(path, header, {name: t for name, t in tensors.items() if name != "sigma_max"})
    return path


def _with_diverged_critic(path: Path) -> Path:
    import torch

    from sero_ros.core.checkpoint import load_checkpoint

    header, tensors = load_checkpoint(SHIPPED)
    critic = next(name for name in tensors if name.startswith("critic."))
    save_checkpoint(path, header, {**tensors, critic: torch.full_like(tensors[critic], float("nan"))})
    return path


def test_a_resume_file_the_run_would_refuse_is_refused_at_load(tmp_path: Path) -> None:
    """`sero retrain` refuses it the moment the run starts: the same refusal, before anything starts."""
    out = tmp_path / "runs" / "hopper-sero-seed0"
    spec = _spec(tmp_path, f"runs:\n  - {{task: hopper, method: sero, steps: 100, checkpoint: {SHIPPED}}}\n")
    _checkpoint(out / RESUME_FILE, method="sero", seed=0, run_step=50)
    (run,) = load_spec(spec, tmp_path / "runs")                        # its own, within its steps
    _checkpoint(out / RESUME_FILE, method="sero", seed=0, run_step=500)
    with pytest.raises(SpecError, match=r"spec.yaml:2: .*resume.safetensors is at step 500, beyond --steps 100"):
        load_spec(spec, tmp_path / "runs")
    _checkpoint(out / RESUME_FILE, method="sac-env", seed=3, run_step=50)
    with pytest.raises(SpecError, match=r"spec.yaml:2: .*resume.safetensors holds another run \(seed 3 where --seed asks "
                                        r"for 0; method 'sac-env' where --method asks for 'sero'\)"):
        load_spec(spec, tmp_path / "runs")


def test_a_finished_run_asked_for_fewer_steps_is_skipped_not_refused(tmp_path: Path) -> None:
    """A finished run's resume file is at its last step: a SPEC asking fewer steps starts
    nothing for it, so its resume file is no reason to refuse the SPEC."""
    out = tmp_path / "runs" / "hopper-sac-seed0"
    spec = _spec(tmp_path, "runs:\n  - {task: hopper, method: sac, steps: 100}\n")
    _checkpoint(out / FINAL_FILE, seed=0, run_step=200)
    _checkpoint(out / RESUME_FILE, seed=0, run_step=200)
    (out / "progress.csv").write_text("step,eval_return_mean,wall_s\n200,12.5,2.0\n")
    (run,) = load_spec(spec, tmp_path / "runs")
    assert run.state == "finished"


def test_a_spec_loads_and_its_runs_say_where_they_stand_without_torch(tmp_path: Path) -> None:
    """`sero sweep --dry-run` computes nothing, so it loads no torch (seconds to import): its runs'
    final and resume files are read by their headers. Only a --checkpoint outside the SPEC is
    loaded as `sero retrain` loads it, with torch."""
    spec = _spec(tmp_path, f"""\
runs:
  - {{task: hopper, method: sac, steps: 200}}
  - {{task: hopper, method: sero, steps: 100, checkpoint: {tmp_path}/runs/hopper-sac-seed0/final.safetensors}}
""")
    train, retrain = tmp_path / "runs" / "hopper-sac-seed0", tmp_path / "runs" / "hopper-sero-seed0"
    _checkpoint(train / FINAL_FILE, seed=0, run_step=200)
    (train / "progress.csv").write_text("step,eval_return_mean,wall_s\n200,12.5,2.0\n")
    _checkpoint(retrain / RESUME_FILE, method="sero", seed=0, run_step=50)
    code = ("import sys; from pathlib import Path; from sero_ros.sweep import load_spec; "
            f"runs = load_spec(Path({str(spec)!r}), Path({str(tmp_path / 'runs')!r})); "
            "print('|'.join(run.state for run in runs), 'torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout == "finished|to run False\n", result.stdout + result.stderr


def test_a_run_another_process_runs_is_not_started_and_says_by_whom(tmp_path: Path, capsys) -> None:
    import fcntl

    from sero_ros.sweep import run_sweep

    (run,) = load_spec(_spec(tmp_path, "runs:\n  - {task: hopper, method: sac, steps: 10}\n"), tmp_path / "runs")
    assert run.state == "to run"
    run.out.mkdir(parents=True)
    (run.out / "run.lock").write_text("4242")
    assert run.state == "to run"                                       # a lock file no process holds
    with (run.out / "run.lock").open() as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert run.state == "running (process 4242)"
        assert run_sweep([run], max_parallel=1, say=lambda line: None) == {
            run.name: "not started (running (process 4242))"}
        spec = tmp_path / "spec.yaml"
        assert cli.main(["sweep", str(spec), "--runs-dir", str(tmp_path / "runs"), "--dry-run"]) == 0
        assert f"{run.name}: running (process 4242): sero " in capsys.readouterr().out
    assert run.state == "to run"


def test_a_run_yields_by_its_nice_level_and_its_session_group() -> None:
    """--nice lowers the run's priority, and with autogroup scheduling its session's group too
    (a run is a session of its own, and nice alone ranks only within a session's group)."""
    from sero_ros.sweep import _child_setup

    probe = ("import os; print(os.nice(0)); p = '/proc/self/autogroup'; "
             "print(open(p).read().strip() if os.path.exists(p) else 'none')")
    child = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, start_new_session=True,
                           preexec_fn=lambda: _child_setup(7), timeout=60)
    nice, group = child.stdout.splitlines()
    assert int(nice) == 7
    autogroup = Path("/proc/sys/kernel/sched_autogroup_enabled")
    if autogroup.exists() and autogroup.read_text().strip() == "1":
        assert group.endswith("nice 7"), group


@pytest.mark.parametrize("rate, step, updates, expected", [
    ("25.0", 100_000, "90000", ", 25.0 steps/s (10.0 h to go at that rate)"),
    ("25.0", 990_000, "980000", ", 25.0 steps/s (7 min to go at that rate)"),
    ("nan", 100_000, "90000", ""),   # no rate yet: nothing made up
    ("25.0", 1_000_000, "990000", ""),   # done
    # the random phase runs many times faster than learning: its rate says nothing of the rest
    ("248.8", 10_000, "0", ", 248.8 steps/s (random actions, no updates yet)"),
])
def test_a_progress_line_says_how_long_a_run_has_to_go(tmp_path: Path, rate: str, step: int, updates: str,
                                                       expected: str) -> None:
    from sero_ros.sweep import Run, progress_line

    (tmp_path / "progress.csv").write_text(f"step,eval_return_mean,updates,steps_per_s,wall_s\n"
                                           f"{step},12.5,{updates},{rate},60.0\n")
    assert progress_line(Run("r", [], tmp_path, steps=1_000_000, line=1)) == (
        f"step {step} of 1000000, last evaluation 12.5" + expected)
