"""End to end: a short SAC run that has to learn, and the `sero` CLI on tiny step counts."""
from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from sero_ros import cli
from sero_ros.core.agent import Agent
from sero_ros.core.checkpoint import load_checkpoint, read_header
from sero_ros.core.methods import RETRAIN_METHODS
from sero_ros.core.uncertainty import UncertaintyEstimator
from sero_ros.offline import RunLog, RunOptions, train
from sero_ros.run_dir import FINAL_FILE, RESUME_FILE
from sero_ros.tasks import get_task
from sim_bridge.envs import make_env


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """2 shared cores: one torch thread is faster here, and leaves the other core to the rest."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


# -- SAC learns ---------------------------------------------------------------------------------

def _random_policy_return(task: str, episodes: int, seed: int) -> float:
    env = make_env(task, "normal")
    env.action_space.seed(seed)
    returns = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += reward
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


LEARN_STEPS = 3000
LEARN_RANDOM_STEPS = 300
LEARN_MARGIN = 75.0
"""Hopper, SAC, 3000 steps (the first 300 uniform random, without updates), hidden 64, batch
128, one thread.

Measured on the 2-core machine (Intel Xeon; the run's own final evaluation: deterministic,
3 episodes; a uniform random policy over 10 episodes), seeds 0-5:
    trained  213.5 212.3 192.0 191.5 176.5 113.1
    random    31.1  16.4  10.8  12.4  34.3  12.5     (gap >= 100, median ~180)
about 25 s each with two training runs on the cores. With 1000 random steps (2000 updates)
seed 0 reached only 51 against 31. The margin, 75, is below the smallest gap seen.
"""


def test_sac_beats_the_random_policy(tmp_path: Path) -> None:
    options = RunOptions(task="hopper", steps=LEARN_STEPS, out_dir=tmp_path, seed=0, eval_every=LEARN_STEPS,
                         eval_episodes=3, save_every=10 ** 9, replay_capacity=LEARN_STEPS, random_steps=LEARN_RANDOM_STEPS,
                         batch_size=128, progress=False)
    final = train(options, hidden_size=64)
    (row,) = _rows(tmp_path / "progress.csv")
    trained = float(row["eval_return_mean"])
    random_return = _random_policy_return("hopper", 10, seed=0)
    assert trained > random_return + LEARN_MARGIN, (trained, random_return)
    assert int(row["updates"]) == LEARN_STEPS - LEARN_RANDOM_STEPS  # none during the random steps
    header = read_header(final)
    assert header.training_steps == LEARN_STEPS and header.extra["sigma_max_states"] == LEARN_STEPS


# -- the CLI ------------------------------------------------------------------------------------

TINY = ["--batch-size", "32", "--eval-episodes", "1", "--replay", "2000", "--no-progress", "--threads", "1"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`sero train` on Hopper for 300 steps; the run directory."""
    out = tmp_path_factory.mktemp("train") / "run"
    code = cli.main(["train", "--task", "hopper", "--steps", "300", "--random-steps", "100", "--eval-every", "150",
                     "--hidden", "32", "--mc-samples", "5", "--seed", "3", "--out", str(out), *TINY])
    assert code == 0
    return out


def test_train_writes_progress_and_checkpoints(trained: Path) -> None:
    rows = _rows(trained / "progress.csv")
    assert [int(r["step"]) for r in rows] == [150, 300]
    assert list(rows[0]) == list(RunLog.FIELDS)
    # One update per step once the buffer holds a batch (from step 32 on).
    assert [int(r["updates"]) for r in rows] == [150 - 100, 300 - 100]  # none in the random phase
    for row in rows:
        assert np.isfinite(float(row["eval_return_mean"])) and float(row["eval_return_std"]) == 0.0
        assert int(row["episodes"]) == 1 and float(row["alpha"]) > 0
        assert np.isfinite(float(row["critic_loss"])) and float(row["steps_per_s"]) > 0
    assert list((trained / "tb").glob("events.out.tfevents.*"))
    header, tensors = load_checkpoint(trained / FINAL_FILE, task="hopper")
    assert (header.task, header.method, header.training_steps, header.hidden_size, header.mc_samples) == \
        ("hopper", "sac", 300, 32, 5)
    assert header.extra["sigma_max_states"] == 300 and header.extra["seed"] == 3
    assert tensors["sigma_max"].shape == (32,) and (tensors["sigma_max"] >= 0).all()
    assert tensors["sigma_max"].sum() > 0
    assert not any(name.startswith("replay.") for name in tensors)      # final: small, shippable
    _, resume = load_checkpoint(trained / RESUME_FILE)
    assert resume["replay.obs"].shape == (300, 11)                     # resume: everything


def test_the_replay_holds_each_transition_with_its_own_flags(trained: Path) -> None:
    """Hopper falls often: every stored row's terminated flag is the task's predicate on s',
    in_distribution its predicate on s, and a new episode starts after each termination."""
    _, resume = load_checkpoint(trained / RESUME_FILE)
    obs, next_obs = resume["replay.obs"].numpy(), resume["replay.next_obs"].numpy()
    terminated, in_distribution = resume["replay.terminated"].numpy(), resume["replay.in_distribution"].numpy()
    task = get_task("hopper")

    def inside(observation: np.ndarray) -> bool:  # Hopper's obs is qpos[1:] then qvel (clipped to 10)
        return task.is_in_distribution(np.concatenate([[0.0], observation[:5]]), observation[5:])

    assert terminated.sum() >= 3
    for t in range(len(obs)):
        assert terminated[t] == (not inside(next_obs[t])), t
        assert in_distribution[t] == inside(obs[t]), t
        if t + 1 < len(obs):
            continues = np.array_equal(obs[t + 1], next_obs[t])
            assert continues != bool(terminated[t]), t   # no truncation within 300 steps


def test_a_time_limit_is_stored_as_no_termination(trained: Path, tmp_path: Path) -> None:
    """HopperOOD: lying on its back under random actions the hopper does not get up, so its
    episode runs into the 1000-step limit, stored as no termination (the critic bootstraps
    through it), with d^u(s) and d^u(s') in each row."""
    out = tmp_path / "run"
    code = cli.main(["retrain", "--task", "hopper", "--method", "sero", "--checkpoint", str(trained / FINAL_FILE),
                     "--steps", "1010", "--random-steps", "1010", "--eval-every", "100000", "--out", str(out),
                     *TINY])
    assert code == 0
    _, resume = load_checkpoint(out / RESUME_FILE)
    obs, next_obs = resume["replay.obs"].numpy(), resume["replay.next_obs"].numpy()
    uncertainty, next_uncertainty = resume["replay.uncertainty"].numpy(), resume["replay.next_uncertainty"].numpy()
    assert resume["replay.terminated"].sum() == 0 and resume["replay.in_distribution"].sum() == 0
    boundaries = [t for t in range(len(obs) - 1) if not np.array_equal(obs[t + 1], next_obs[t])]
    assert boundaries == [999]
    continuing = [t for t in range(len(obs) - 1) if t != 999]
    np.testing.assert_array_equal(uncertainty[1:][continuing], next_uncertainty[:-1][continuing])
    assert uncertainty[1000] != next_uncertainty[999]   # a fresh spawn, its own d^u


def test_train_resumes(trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import shutil

    out = tmp_path / "run"
    shutil.copytree(trained, out)
    code = cli.main(["train", "--task", "hopper", "--steps", "400", "--random-steps", "100", "--eval-every", "150",
                     "--hidden", "32", "--mc-samples", "5", "--seed", "3", "--out", str(out), *TINY])
    assert code == 0
    assert "resuming" in capsys.readouterr().out
    rows = _rows(out / "progress.csv")
    assert [int(r["step"]) for r in rows] == [150, 300, 400]
    assert int(rows[-1]["updates"]) == 400 - 100
    assert read_header(out / FINAL_FILE).training_steps == 400


@pytest.mark.parametrize("method", RETRAIN_METHODS)
def test_retrain_each_method(trained: Path, tmp_path: Path, method: str) -> None:
    out = tmp_path / method
    code = cli.main(["retrain", "--task", "hopper", "--method", method, "--checkpoint", str(trained / FINAL_FILE),
                     "--steps", "60", "--random-steps", "40", "--eval-every", "60", "--out", str(out), *TINY])
    assert code == 0
    (row,) = _rows(out / "progress.csv")
    header, tensors = load_checkpoint(out / FINAL_FILE, task="hopper")
    # The study's start: a new learner, and its first update at step 41, after the random phase.
    assert int(row["step"]) == 60 and int(row["updates"]) == header.updates == 60 - 40
    # Beside the returns: Q at the OOD spawn and how d^u is spread over the OOD states visited.
    assert math.isfinite(float(row["q_at_spawn"])) and int(row["ood_states"]) > 0
    assert 0.0 <= float(row["ood_share_below_1"]) <= 1.0 and float(row["ood_median_unclamped"]) >= 0.0
    assert header.method == method and header.learner_config["reward"] == {
        "sac-env": "task", "sac-zero": "zero"}.get(method, "sero")
    _, original = load_checkpoint(trained / FINAL_FILE)
    assert torch.equal(tensors["sigma_max"], original["sigma_max"])     # frozen in retraining
    # pi_org is the trained policy, unchanged; the policy itself has moved.
    assert torch.equal(tensors["policy_org.heads.weight"], original["policy.heads.weight"])
    assert not torch.equal(tensors["policy.heads.weight"], original["policy.heads.weight"])


def test_a_non_finite_d_u_is_stored_as_1_with_a_warning_and_the_run_goes_on(
        trained: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """As the nodes act on it (UncertaintyEstimator.acting_distance): a glitch never looks
    in-distribution, and it does not end a long run."""
    real = UncertaintyEstimator.__call__
    calls = iter(range(10**6))

    def every_third_nan(self, obs, clamp=True):
        return torch.tensor(math.nan) if next(calls) % 3 == 2 else real(self, obs, clamp)

    monkeypatch.setattr(UncertaintyEstimator, "__call__", every_third_nan)
    out = tmp_path / "run"
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--steps", "30",
                     "--random-steps", "30", "--eval-every", "30", "--out", str(out), *TINY]) == 0
    _, resume = load_checkpoint(out / RESUME_FILE)
    stored = np.concatenate([resume["replay.uncertainty"].numpy(), resume["replay.next_uncertainty"].numpy()])
    assert np.isfinite(stored).all() and ((stored >= 0) & (stored <= 1)).all()
    assert (stored == 1.0).sum() >= 10                     # about a third of 60 values were NaN
    assert "non-finite d^u, stored as 1" in capsys.readouterr().err
    (row,) = _rows(out / "progress.csv")
    assert math.isfinite(float(row["ood_median_unclamped"]))


def test_bf16_is_a_learner_setting_of_the_run(trained: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--bf16",
                     "--steps", "40", "--eval-every", "40", "--out", str(out), *TINY]) == 0
    assert read_header(out / FINAL_FILE).learner_config["bf16_matmuls"] is True
    assert read_header(trained / FINAL_FILE).learner_config["bf16_matmuls"] is False


def test_eval_prints_both_tasks(trained: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["eval", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--episodes", "1",
                     "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["task"] == "hopper" and result["training_steps"] == 300 and result["episodes"] == 1
    for variant in ("normal", "ood"):
        assert np.isfinite(result[variant]["mean"]) and result[variant]["std"] == 0.0
        spread = result[variant]["uncertainty_distance"]
        assert spread["states"] >= 1 and 0.0 <= spread["median"] <= spread["p99"] <= spread["max"] <= 1.0
        assert spread["threshold"] == 0.4 and 0.0 <= spread["fraction_above_threshold"] <= 1.0
    assert result["ood"]["uncertainty_distance"]["states"] == 1000   # lying down it never gets up: the time limit
    assert cli.main(["eval", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--episodes", "1"]) == 0
    table = capsys.readouterr().out
    assert "Normal" in table and "OOD" in table and "hopper" in table
    assert "d^u on Normal  median" in table and "of 1000 states" in table


def test_recording_d_u_leaves_the_evaluation_episodes_as_they_were(trained: Path) -> None:
    """The episodes' policy draws dropout from torch's global generator; d^u with its own
    generator does not touch it, with the global one it would."""
    from sero_ros.core.agent import Agent
    from sero_ros.offline import evaluate

    agent, _ = Agent.load(trained / FINAL_FILE, "hopper", 11, 3)
    env = make_env("hopper", "normal")

    def returns(estimator) -> list[float]:
        torch.manual_seed(5)
        uncertainty = (lambda obs: float(estimator(torch.as_tensor(obs)))) if estimator else None
        evaluation = evaluate(agent, env, 2, seed=0, uncertainty=uncertainty)
        assert bool(evaluation.uncertainty_distances) == (estimator is not None)
        return evaluation.returns

    alone = returns(None)
    assert returns(agent.uncertainty_estimator(torch.Generator().manual_seed(0))) == alone
    assert returns(agent.uncertainty_estimator()) != alone


def test_eval_on_the_wrong_task_exits_2_naming_both(trained: Path, capsys: pytest.CaptureFixture) -> None:
    code = cli.main(["eval", "--task", "half_cheetah", "--checkpoint", str(trained / FINAL_FILE), "--episodes", "1"])
    assert code == 2
    error = capsys.readouterr().err
    assert "hopper" in error and "half_cheetah" in error and error.startswith("sero: error:")


def test_cli_rejects_unknown_tasks_and_methods(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as caught:
        cli.main(["eval", "--task", "humanoid"])
    assert caught.value.code == 2
    assert "half_cheetah" in capsys.readouterr().err
    with pytest.raises(SystemExit) as caught:
        cli.main(["retrain", "--task", "hopper", "--method", "sero-xyz"])
    assert caught.value.code == 2 and "sero-oc" in capsys.readouterr().err


def test_missing_checkpoint_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["eval", "--task", "hopper", "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert "not found" in capsys.readouterr().err


# -- resuming: only the run that was started ----------------------------------------------------

def _snapshot(directory: Path) -> dict[str, tuple[bytes, int]]:
    """Every file of the run under ``directory``: its bytes and modification time (run.lock,
    which says which process holds the directory, is no part of the run)."""
    return {str(path.relative_to(directory)): (path.read_bytes(), path.stat().st_mtime_ns)
            for path in sorted(directory.rglob("*")) if path.is_file() and path.name != "run.lock"}


def _copy_run(run: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(run, tmp_path / "run"))


TRAIN_RUN = ["--steps", "400", "--random-steps", "100", "--eval-every", "150", "--hidden", "32", "--mc-samples", "5",
             "--seed", "3", *TINY]
"""The options of ``trained`` (but --steps)."""


@pytest.fixture(scope="module")
def retrained(trained: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`sero retrain --method sero` of ``trained`` for 60 steps; the run directory."""
    out = tmp_path_factory.mktemp("retrain") / "run"
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--steps", "60",
                     "--random-steps", "20", "--eval-every", "60", "--out", str(out), *TINY]) == 0
    return out


def _retrain_start(trained: Path, out: Path, *options: str) -> tuple[dict, dict]:
    """The learner tensors of a retraining run of ``trained`` stopped before its first update
    (all steps random), and those of the trained checkpoint."""
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--steps", "30",
                     "--random-steps", "30", "--eval-every", "30", "--out", str(out), *TINY, *options]) == 0
    return load_checkpoint(out / FINAL_FILE, task="hopper")[1], load_checkpoint(trained / FINAL_FILE)[1]


def test_retraining_starts_as_the_study_from_the_trained_actor_only(trained: Path, tmp_path: Path) -> None:
    started, original = _retrain_start(trained, tmp_path / "run")
    assert read_header(tmp_path / "run" / FINAL_FILE).updates == 0
    for name in original:
        if name.startswith("policy."):
            assert torch.equal(started[name], original[name]), name          # the actor carries over
            assert torch.equal(started["policy_org." + name[len("policy."):]], original[name])
        elif name.startswith(("critic.", "target_critic.")):
            assert not torch.equal(started[name], original[name]), name      # a new critic and target
    critic = [name for name in started if name.startswith("critic.")]
    assert critic and all(torch.equal(started[name], started["target_" + name]) for name in critic)
    assert started["log_alpha"].item() == 0.0 and original["log_alpha"].item() != 0.0   # alpha = 1
    assert not any(name.startswith("optimizer.") for name in started)          # fresh Adam, no step yet


def test_keep_learner_state_retrains_with_the_trained_critic_alpha_and_adam(trained: Path, tmp_path: Path) -> None:
    started, original = _retrain_start(trained, tmp_path / "run", "--keep-learner-state")
    assert read_header(tmp_path / "run" / FINAL_FILE).updates == read_header(trained / FINAL_FILE).updates
    for name in original:
        if name.startswith(("policy.", "critic.", "target_critic.", "log_alpha", "optimizer.")):
            assert torch.equal(started[name], original[name]), name
    # And a resume must ask for the same start.
    code = cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--steps", "40",
                     "--random-steps", "30", "--eval-every", "40", "--out", str(tmp_path / "run"), *TINY])
    assert code == 2


def test_keep_learner_state_refuses_an_acting_only_checkpoint(trained: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    """A policy_node beside a remote learner saves no learner state: there is nothing to keep."""
    spec = get_task("hopper").spec
    agent, header = Agent.load(trained / FINAL_FILE, "hopper", spec.obs_size, spec.action_size)
    agent.freeze_policy_org()
    acting = agent.save_acting(tmp_path / "acting.safetensors", "sero", header.updates, agent.learner.config)
    arguments = ["retrain", "--task", "hopper", "--checkpoint", str(acting), "--steps", "30", "--random-steps",
                 "30", "--eval-every", "30", "--out", str(tmp_path / "run"), *TINY]
    assert cli.main([*arguments, "--keep-learner-state"]) == 2
    assert "holds the acting policy only" in capsys.readouterr().err
    assert not (tmp_path / "run" / FINAL_FILE).exists()
    assert cli.main(arguments) == 0   # the study's start needs none


def test_train_resume_with_other_network_settings_exits_2_naming_each_and_leaves_the_run(
        trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = _copy_run(trained, tmp_path)
    before = _snapshot(out)
    argv = ["train", "--task", "hopper", "--out", str(out), *TRAIN_RUN]
    argv[argv.index("--hidden") + 1] = "64"
    argv[argv.index("--mc-samples") + 1] = "6"
    assert cli.main([*argv, "--dropout", "0.2"]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"sero: error: {out / RESUME_FILE} holds another run (") and error.count("\n") == 1
    for named in ("hidden size 32 where --hidden asks for 64", "dropout p 0.1 where --dropout asks for 0.2",
                  "MC samples 5 where --mc-samples asks for 6", "use a new --out"):
        assert named in error, error
    assert "seed" not in error and "batch size" not in error       # the rest is as started
    assert _snapshot(out) == before


def test_a_resume_file_without_seed_and_replay_capacity_resumes_with_the_same_options(
        trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Resume files written before these were recorded (runs under way) still continue."""
    from sero_ros.core.checkpoint import save_checkpoint

    out = _copy_run(trained, tmp_path)
    header, tensors = load_checkpoint(out / RESUME_FILE)
    assert (header.extra["seed"], header.extra["replay_capacity"]) == (3, 2000)
    del header.extra["seed"], header.extra["replay_capacity"]
    save_checkpoint(out / RESUME_FILE, header, tensors)
    assert cli.main(["train", "--task", "hopper", "--out", str(out), *TRAIN_RUN]) == 0
    assert "resuming" in capsys.readouterr().out
    assert [int(r["step"]) for r in _rows(out / "progress.csv")] == [150, 300, 400]
    assert read_header(out / RESUME_FILE).extra["seed"] == 3           # recorded from now on


def test_retrain_resumes_with_the_same_options_and_more_steps(retrained: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    out = _copy_run(retrained, tmp_path)
    checkpoint = read_header(out / FINAL_FILE).extra["checkpoint"]
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", checkpoint, "--steps", "90", "--eval-every", "30",
                     "--random-steps", "20", "--save-every", "40", "--out", str(out), *TINY]) == 0
    assert "resuming" in capsys.readouterr().out
    assert [int(r["step"]) for r in _rows(out / "progress.csv")] == [60, 90]
    header = read_header(out / FINAL_FILE)
    assert header.method == "sero" and header.updates == read_header(retrained / FINAL_FILE).updates + 30


def _other_trained_policy(trained: Path, tmp_path: Path) -> str:
    """``trained``'s final checkpoint with another sigma_max."""
    from sero_ros.core.agent import Agent

    agent, header = Agent.load(trained / FINAL_FILE, "hopper", 11, 3)
    agent.sigma_max = agent.sigma_max * 2
    agent.training_steps = header.training_steps
    return str(agent.save(tmp_path / "other.safetensors", "sac"))


@pytest.mark.parametrize("change, named", [
    (["--method", "sac-zero"], "method 'sero' where --method asks for 'sac-zero'"),
    (["--divergence", "kl"], "UPC divergence 'sampled' where --divergence asks for 'kl'"),
    (["--seed", "1"], "seed 0 where --seed asks for 1"),
    (["--replay", "3000"], "replay capacity 2000 where --replay asks for 3000"),
    (["--batch-size", "16"], "batch size 32 where --batch-size asks for 16"),
    (["--bf16"], "bf16 matmuls False where --bf16 asks for True"),
    (["--random-steps", "0"], "random steps 20 where --random-steps asks for 0"),
    (["--keep-learner-state"], "learner start 'fresh' where --keep-learner-state asks for 'kept'"),
    (["--checkpoint", None], "retrained from another trained policy than --checkpoint"),
])
def test_retrain_resume_that_asks_for_another_run_exits_2_and_leaves_the_run(
        retrained: Path, tmp_path: Path, capsys: pytest.CaptureFixture, change: list, named: str) -> None:
    out = _copy_run(retrained, tmp_path)
    checkpoint = read_header(out / FINAL_FILE).extra["checkpoint"]
    if change[0] == "--checkpoint":
        checkpoint = _other_trained_policy(Path(checkpoint).parent, tmp_path)
        change = []
    before = _snapshot(out)
    argv = ["retrain", "--task", "hopper", "--checkpoint", checkpoint, "--steps", "90", "--random-steps", "20",
            "--out", str(out), *TINY]
    assert cli.main([*argv, *change]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"sero: error: {out / RESUME_FILE} holds ") and named in error, error
    assert "use a new --out" in error
    assert _snapshot(out) == before


def test_the_cli_process_reports_a_resume_mismatch_in_one_line(retrained: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    out = _copy_run(retrained, tmp_path)
    before = _snapshot(out)
    result = subprocess.run([sys.executable, "-m", "sero_ros.cli", "retrain", "--task", "hopper", "--method",
                             "sac-zero", "--checkpoint", read_header(out / FINAL_FILE).extra["checkpoint"],
                             "--out", str(out), *TINY], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and result.stdout == "", result.stdout + result.stderr
    assert result.stderr.startswith("sero: error:") and result.stderr.count("\n") == 1, result.stderr
    assert "'sac-zero'" in result.stderr and _snapshot(out) == before


def test_retrain_from_a_checkpoint_without_sigma_max_exits_2_saying_so(trained: Path, tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    code = cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / RESUME_FILE), "--steps", "60",
                     "--out", str(out), *TINY])
    assert code == 2
    error = capsys.readouterr().err
    assert error.startswith(f"sero: error: {trained / RESUME_FILE}: checkpoint has no sigma_max"), error
    assert "mid-training resume" in error and not out.exists()


# -- stopping and restarting ------------------------------------------------------------------

def _wait_for_rows(process: subprocess.Popen, progress: Path, rows: int) -> None:
    deadline = time.monotonic() + 120
    while not progress.exists() or len(_rows(progress)) < rows:
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.2)


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGHUP])
def test_a_stop_signal_ends_a_run_with_a_resume_file_and_the_same_command_continues(
        tmp_path: Path, stop: signal.Signals) -> None:
    """A real `sero train` process: SIGTERM, or SIGHUP (its terminal closed), ends it after the
    step it is in, exit 130, with a resume file at that step; the same command then continues
    from there."""
    out = tmp_path / "run"
    argv = ["train", "--task", "hopper", "--random-steps", "100", "--eval-every", "100", "--hidden", "32",
            "--mc-samples", "5", "--out", str(out), *TINY]
    # As from a terminal: SIGHUP not ignored, whatever this test runs under (nohup, a CI runner).
    process = subprocess.Popen([sys.executable, "-m", "sero_ros.cli", *argv, "--steps", "1000000"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL))
    try:
        _wait_for_rows(process, out / "progress.csv", 2)
        process.send_signal(stop)
        _, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130, stderr
    assert f"sero: {stop.name}: stopping after this step" in stderr
    step = read_header(out / RESUME_FILE).extra["run_step"]
    assert 200 <= step < 1_000_000
    assert f"interrupted at step {step}; {out / RESUME_FILE} written" in stderr
    assert not (out / FINAL_FILE).exists()

    assert cli.main([*argv, "--steps", str(step + 50)]) == 0
    assert read_header(out / FINAL_FILE).training_steps == step + 50
    steps = [int(r["step"]) for r in _rows(out / "progress.csv")]
    assert steps == sorted({*range(100, step + 51, 100), step + 50})   # every 100 steps and the last


def test_a_closed_terminal_stops_a_run_with_its_resume_file(tmp_path: Path) -> None:
    """`sero train` in a terminal (a pty, its controlling one) that closes: SIGHUP, and every
    write to the terminal fails from then on; the run still ends after its step with its
    resume file (its stop message would have raised EIO in the middle of the stop)."""
    import pty

    out = tmp_path / "run"
    argv = ["train", "--task", "hopper", "--random-steps", "100", "--eval-every", "100", "--hidden", "32",
            "--mc-samples", "5", "--out", str(out), *TINY, "--steps", "1000000"]
    pid, terminal = pty.fork()
    if pid == 0:   # the child: a session of its own with the pty as its controlling terminal
        signal.signal(signal.SIGHUP, signal.SIG_DFL)
        os.execv(sys.executable, [sys.executable, "-m", "sero_ros.cli", *argv])
    os.set_blocking(terminal, False)
    try:
        deadline = time.monotonic() + 120
        while not (out / "progress.csv").exists() or len(_rows(out / "progress.csv")) < 2:
            assert time.monotonic() < deadline and os.waitpid(pid, os.WNOHANG) == (0, 0), "the run ended early"
            with contextlib.suppress(OSError):
                os.read(terminal, 65536)   # what it prints, so that it never blocks on a full terminal
            time.sleep(0.2)
    finally:
        os.close(terminal)   # the terminal closes: the kernel hangs up its session
    deadline = time.monotonic() + 60
    while (status := os.waitpid(pid, os.WNOHANG)) == (0, 0):
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            raise AssertionError("the run did not stop within 60 s of its terminal closing")
        time.sleep(0.2)
    assert os.waitstatus_to_exitcode(status[1]) == 130
    assert read_header(out / RESUME_FILE).extra["run_step"] >= 200


def test_under_nohup_a_hangup_does_not_stop_a_run(tmp_path: Path) -> None:
    """SIGHUP ignored when the run starts (``nohup``): a closed terminal leaves it running."""
    out = tmp_path / "run"
    argv = ["train", "--task", "hopper", "--random-steps", "100", "--eval-every", "100", "--hidden", "32",
            "--mc-samples", "5", "--out", str(out), *TINY, "--steps", "1000000"]
    process = subprocess.Popen([sys.executable, "-m", "sero_ros.cli", *argv], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    try:
        _wait_for_rows(process, out / "progress.csv", 2)
        process.send_signal(signal.SIGHUP)
        _wait_for_rows(process, out / "progress.csv", 4)   # two evaluations later: still running
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130 and "SIGHUP" not in stderr, stderr


def test_a_resumed_run_drops_the_rows_logged_after_its_resume_file(trained: Path, tmp_path: Path) -> None:
    """Rows past the resume file's step come from the part of a run that was cut off (a
    killed process): they are logged again when the run redoes those steps."""
    out = _copy_run(trained, tmp_path)
    first, last = _rows(out / "progress.csv")
    with (out / "progress.csv").open("a", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=RunLog.FIELDS)
        writer.writerow({**last, "step": "450", "eval_return_mean": "-1"})  # cut off after its resume file
        writer.writerow(first)  # as a log from before this rule has it: a step redone, logged twice
    assert cli.main(["train", "--task", "hopper", "--out", str(out), *TRAIN_RUN[:1], "500", *TRAIN_RUN[2:]]) == 0
    rows = _rows(out / "progress.csv")
    assert [int(r["step"]) for r in rows] == [150, 300, 450, 500]
    assert float(rows[2]["eval_return_mean"]) != -1


def test_a_new_run_where_another_run_logged_exits_2_and_leaves_it(trained: Path, tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    out = _copy_run(trained, tmp_path)
    (out / RESUME_FILE).unlink()
    before = _snapshot(out)
    assert cli.main(["train", "--task", "hopper", "--out", str(out), *TRAIN_RUN]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"sero: error: {out / 'progress.csv'} logs a run that has no {RESUME_FILE}")
    assert "use a new --out" in error
    assert _snapshot(out) == before


@pytest.mark.parametrize("steps, said", [
    ("300", "finished at step 300"),                     # the same command again: its final stays as it is
    ("200", "is at step 300, beyond --steps 200"),       # it would have written a step-300 state as step 200
])
def test_a_run_asked_for_no_more_steps_than_it_has_exits_2_and_leaves_it(
        trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture, steps: str, said: str) -> None:
    out = _copy_run(trained, tmp_path)
    before = _snapshot(out)
    run = [*TRAIN_RUN]
    run[run.index("--steps") + 1] = steps
    assert cli.main(["train", "--task", "hopper", "--out", str(out), *run]) == 2
    assert said in capsys.readouterr().err
    assert _snapshot(out) == before


def test_a_final_checkpoint_is_never_overwritten_by_a_new_run(trained: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture) -> None:
    """Not by a new run into its directory, nor by retraining it into its own directory."""
    best = tmp_path / "best"
    best.mkdir()
    (best / FINAL_FILE).write_bytes((trained / FINAL_FILE).read_bytes())
    before = _snapshot(best)
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", str(best / FINAL_FILE), "--steps", "40",
                     "--out", str(best), *TINY]) == 2
    assert "is the final file of the run in" in capsys.readouterr().err
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--steps", "40",
                     "--out", str(best), *TINY]) == 2
    assert "without a run's resume.safetensors: a new run would overwrite it" in capsys.readouterr().err
    assert _snapshot(best) == before


def test_a_stop_during_the_last_saves_loses_nothing(trained: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGINT while the final file is written: the run still ends with both files (it was not
    interrupted mid-write, leaving the tail of the run unsaved)."""
    import os
    import signal

    real = Agent.save

    def signalled_save(self, path, *args, **kwargs):
        if Path(path).name == FINAL_FILE:
            os.kill(os.getpid(), signal.SIGINT)
        return real(self, path, *args, **kwargs)

    monkeypatch.setattr(Agent, "save", signalled_save)
    out = tmp_path / "run"
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--steps", "40",
                     "--random-steps", "20", "--eval-every", "40", "--out", str(out), *TINY]) == 0
    assert read_header(out / FINAL_FILE).extra["run_step"] == 40
    assert read_header(out / RESUME_FILE).extra["run_step"] == 40


def test_quieter_bad_input_gets_one_line_and_exit_2(trained: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "file").write_text("not a directory")
    assert cli.main(["train", "--task", "hopper", "--steps", "40", "--random-steps", "10",
                     "--out", str(tmp_path / "file" / "run"), *TINY]) == 2   # an error, not a traceback
    assert capsys.readouterr().err.startswith(f"sero: error: --out {tmp_path / 'file' / 'run'} lies in ")
    assert cli.main(["calibrate", "--task", "hopper", "--checkpoint", str(trained / RESUME_FILE),
                     "--hours", "0.001", "--pushes", "1", "--falls", "0", "--no-progress"]) == 2
    assert "has no sigma_max, so it is no finished training checkpoint" in capsys.readouterr().err
    assert cli.main(["render", "--task", "hopper", "--out", str(tmp_path / "episode.txt")]) == 2
    assert "name it *.gif" in capsys.readouterr().err
    # No update in the whole run: said, not silent.
    assert cli.main(["retrain", "--task", "hopper", "--checkpoint", str(trained / FINAL_FILE), "--steps", "30",
                     "--eval-every", "30", "--out", str(tmp_path / "short"), *TINY]) == 0
    assert "--steps 30 ends before the first update (random actions for --random-steps 10000" in \
        capsys.readouterr().err


def test_a_lock_held_for_a_moment_by_a_sweeps_probe_does_not_refuse_the_run(tmp_path: Path) -> None:
    """`sero sweep` asks who holds a run directory with a shared lock for a moment
    (sweep.Run.holder): a run starting just then waits for it instead of giving up."""
    import fcntl
    import threading

    from sero_ros.offline import _claim

    probe = (tmp_path / "run.lock").open("a+")
    fcntl.flock(probe, fcntl.LOCK_SH)
    threading.Timer(0.3, probe.close).start()
    _claim(tmp_path).close()


def test_a_run_directory_in_use_by_another_process_is_refused(trained: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    out = _copy_run(trained, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, sys, time; f = open(sys.argv[1], 'w'); fcntl.flock(f, fcntl.LOCK_EX); "
        "f.write('4242'); f.flush(); print('held', flush=True); time.sleep(60)"), str(out / "run.lock")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = _snapshot(out)
        result = subprocess.run([sys.executable, "-m", "sero_ros.cli", "train", "--task", "hopper", "--out", str(out),
                                 *TRAIN_RUN], capture_output=True, text=True, timeout=120)
        assert result.returncode == 2, result.stderr
        assert f"{out} is in use by another run (process 4242)" in result.stderr
        assert _snapshot(out) == before
    finally:
        holder.kill()
        holder.wait()


# -- what a run holds in memory -----------------------------------------------------------------------------

def test_sigma_max_is_computed_in_batches_whose_passes_fit_the_budget(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Once one batch of 1024 states: --mc-samples 1000000000 trained every step, then failed
    at sigma_max, and the run could never finish (another --mc-samples is another run)."""
    from sero_ros import offline

    assert offline.sigma_max_chunk(30, 256) == offline.SIGMA_MAX_CHUNK_STATES == 1024   # the shipped ones'
    assert offline.sigma_max_chunk(1000, 256) == offline.SIGMA_MAX_CHUNK_BYTES // (12 * 1000 * 256) == 87
    assert offline.sigma_max_chunk(10 ** 9, 256) == 1
    chunks = []

    def recorded(policy, states, n_samples, chunk_size=1024):
        chunks.append(chunk_size)
        return sigma_max_over(policy, states, n_samples, chunk_size)
    sigma_max_over = offline.sigma_max_over
    monkeypatch.setattr(offline, "sigma_max_over", recorded)
    monkeypatch.setattr(offline, "SIGMA_MAX_CHUNK_BYTES", 12 * 4 * 32 * 10)   # 10 states of 4 samples, hidden 32
    assert cli.main(["train", "--task", "hopper", "--steps", "30", "--random-steps", "30", "--eval-every", "30",
                     "--hidden", "32", "--mc-samples", "4", "--out", str(tmp_path), *TINY]) == 0
    assert chunks == [10]
    assert read_header(tmp_path / FINAL_FILE).mc_samples == 4


@pytest.mark.parametrize("option, value, said", [
    ("--replay", "100000000000", "--replay 100000000000: the buffer would take 11175.9 GiB (120 bytes a transition), "
                                 "more than this machine's memory"),
    ("--hidden", "1000000000", "out of memory ("),   # the networks: what the allocation failure says
    ("--mc-samples", "1000000000", "--mc-samples: must be >= 2 (a variance needs two samples) and <= 1000"),
])
def test_sizes_too_large_for_memory_are_refused_naming_the_option(option: str, value: str, said: str, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture) -> None:
    """Once a MemoryError or RuntimeError traceback, or (--mc-samples) a failure after the last step."""
    argv = ["train", "--task", "hopper", "--steps", "10", "--no-progress", "--threads", "1",
            "--out", str(tmp_path / "run"), option, value]
    try:
        code = cli.main(argv)
    except SystemExit as parser_error:
        code = parser_error.code
    assert code == 2
    error = capsys.readouterr().err
    assert said in error and option in error and value in error and "Traceback" not in error, error
    assert not (tmp_path / "run" / "progress.csv").exists()
