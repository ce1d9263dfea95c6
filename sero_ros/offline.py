"""The study's two phases run offline on the gymnasium envs (no ROS): train, retrain, evaluate.

Each run writes a run directory (its files: ``sero_ros.run_dir``).
"""
from __future__ import annotations

import csv
import fcntl
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import IO
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sero_ros.core.agent import ACTING_ONLY, Agent, AgentSpec, load_for_task
from sero_ros.core.checkpoint import CheckpointError, load_checkpoint, read_header
from sero_ros.core.methods import BATCH_SIZE, DROPOUT_P, HIDDEN_SIZE, MC_SAMPLES, method_config
from sero_ros.core.replay import ReplayBuffer
from sero_ros.core.uncertainty import UncertaintyEstimator, sigma_max_over
from sero_ros.resources import shown_path
from sero_ros.run_dir import (FINAL_FILE, LOCK_FILE, PROGRESS_FILE, RESUME_FILE, check_resume, learner_start,
                              progress_rows)
from sero_ros.stop_signals import after_hangup, stop_signals
from sero_ros.tasks import get_task
from sim_bridge.envs import SeROEnv, make_env

SIGMA_MAX_CHUNK_STATES = 1024
"""States per batch of sigma_max's MC-dropout passes (sigma_max_over's default, which the shipped
checkpoints were made with), unless ``sigma_max_chunk`` takes fewer."""
SIGMA_MAX_CHUNK_BYTES = 256 * 2 ** 20
"""The most memory one batch of sigma_max's passes takes (``sigma_max_chunk``)."""


@dataclass
class RunOptions:
    """Options shared by ``train`` and ``retrain``."""

    task: str
    steps: int
    out_dir: Path
    seed: int = 0
    eval_every: int = 5000
    eval_episodes: int = 5
    save_every: int = 50_000
    replay_capacity: int = 1_000_000
    random_steps: int = 10_000
    """Uniform random actions before the policy acts (the study's start steps)."""
    batch_size: int = BATCH_SIZE
    progress: bool = True
    bf16_matmuls: bool = False
    """The learner's hidden products in bfloat16 (``LearnerConfig.bf16_matmuls``)."""


def agent_spec_for(task_name: str, env: SeROEnv, **sizes) -> AgentSpec:
    spec = get_task(task_name).spec
    return AgentSpec(task_name, spec.obs_size, spec.action_size,
                     action_low=tuple(float(x) for x in env.action_space.low),
                     action_high=tuple(float(x) for x in env.action_space.high), **sizes)


@dataclass
class Evaluation:
    """What deterministic episodes scored, per episode, and d^u along them when asked for."""

    returns: list[float]
    """Under the env's reward (OOD states score 0 in the OOD task)."""
    task_returns: list[float]
    """Under the raw task reward r^e (what the study's Table 1 reports)."""
    uncertainty_distances: list[float]
    """d^u of every state the episodes visited, in order; empty unless asked for."""


def q_at(agent: Agent, obs: np.ndarray) -> float:
    """min over the twin critic of Q(s, a) with a the policy's deterministic action at ``obs``."""
    with torch.no_grad():
        state = torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)
        action = agent.policy.act(state, deterministic=True)
        return float(agent.critic(state, action).min())


def evaluate(agent: Agent, env: SeROEnv, episodes: int, seed: int,
             uncertainty: Callable[[np.ndarray], float] | None = None) -> Evaluation:
    """Deterministic episodes from resets seeded ``seed``, ``seed + 1``, ...; ``uncertainty``
    (d^u of an observation), when given, is recorded at every state before the agent acts."""
    evaluation = Evaluation([], [], [])
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, task_total, done = 0.0, 0.0, False
        while not done:
            if uncertainty is not None:
                evaluation.uncertainty_distances.append(uncertainty(obs))
            obs, reward, terminated, truncated, info = env.step(agent.act(obs, deterministic=True))
            total += reward
            task_total += info["task_reward"]
            done = terminated or truncated
        evaluation.returns.append(total)
        evaluation.task_returns.append(task_total)
    return evaluation


class RunLog:
    """progress.csv plus TensorBoard scalars of one run.

    A run resumed at ``start_step`` keeps the rows up to that step and drops later ones:
    they were logged after the resume file was written, by the part of the run that was
    cut off and is about to be run again. TensorBoard hides them likewise (``purge_step``).
    """

    FIELDS = ("step", "eval_return_mean", "eval_return_std", "episodes", "updates", "alpha",
              "critic_loss", "policy_loss", "steps_per_s", "wall_s", "q_at_spawn",
              "ood_states", "ood_share_below_1", "ood_median_unclamped")
    """The last four: min Q of the deterministic action at the evaluation's first spawn state;
    the OOD states visited since the last row, the share of them with d^u < 1 and the median
    of their unclamped d^u (retraining only; empty in training)."""

    def __init__(self, out_dir: Path, start_step: int = 0):
        from torch.utils.tensorboard import SummaryWriter

        self.path = out_dir / PROGRESS_FILE
        # Per step the last row logged is the one of the run that went on (a log written
        # before this rule may hold a lost part's rows twice).
        kept = {int(row["step"]): row for row in progress_rows(self.path) if int(row["step"]) <= start_step}
        scratch = self.path.with_suffix(".csv.tmp")
        with scratch.open("w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=self.FIELDS)
            writer.writeheader()
            writer.writerows(row for _, row in sorted(kept.items()))
        os.replace(scratch, self.path)
        self.file = self.path.open("a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=self.FIELDS)
        self.tensorboard = SummaryWriter(str(out_dir / "tb"), purge_step=start_step + 1 if start_step else None)

    def write(self, row: dict) -> None:
        self.writer.writerow({k: row.get(k, "") for k in self.FIELDS})
        self.file.flush()
        for key, value in row.items():
            if key != "step" and isinstance(value, (int, float)) and math.isfinite(value):
                self.tensorboard.add_scalar(key, value, row["step"])
        self.tensorboard.flush()

    def close(self) -> None:
        self.file.close()
        self.tensorboard.close()


class RunInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped a run after its resume file was written (a KeyboardInterrupt,
    so code that handles Ctrl-C handles this too)."""

    def __init__(self, resume_file: Path, step: int):
        super().__init__(f"interrupted at step {step}; {resume_file} written: "
                         "run the same command to continue")
        self.resume_file = resume_file
        self.step = step


@contextmanager
def _stop_requests() -> Iterator[threading.Event]:
    """While open, the stop signals (SIGINT, SIGTERM, SIGHUP unless ignored: ``stop_signals``)
    set the event instead of killing the process, so the
    loop can finish its step and save; a second signal stops at once (KeyboardInterrupt).
    Off the main thread, where Python cannot take signals, the event is never set."""
    requested = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield requested
        return

    def on_signal(signum, frame) -> None:
        after_hangup(signum)
        if requested.is_set():
            raise KeyboardInterrupt
        requested.set()
        print(f"sero: {signal.Signals(signum).name}: stopping after this step (again to stop at once)",
              file=sys.stderr, flush=True)

    previous = {signum: signal.signal(signum, on_signal) for signum in stop_signals()}
    try:
        yield requested
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _seed_everything(seed: int) -> np.random.Generator:
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def _run(agent: Agent, method: str, options: RunOptions, variant: str, replay: ReplayBuffer,
         start_step: int, stop_requested: threading.Event, estimator: UncertaintyEstimator | None = None,
         extra: dict | None = None) -> Agent:
    """The interaction loop of both phases: act, store, update once per step, evaluate, save.

    ``estimator`` gives d^u (retraining): the replay stores it as the nodes act on it
    (``UncertaintyEstimator.acting_distance``: clamped to 1, a non-finite one as 1), the
    progress rows how the unclamped values of the OOD states spread. ``stop_requested``
    (``_stop_requests``, open around the whole run, its last saves included): set by SIGINT or
    SIGTERM, it ends the loop after the current step with a resume file (``RunInterrupted``)."""
    rng = _seed_everything(options.seed + start_step)
    env = make_env(options.task, variant)
    eval_env = make_env(options.task, variant)
    env.action_space.seed(options.seed + start_step)
    options.out_dir.mkdir(parents=True, exist_ok=True)
    log = RunLog(options.out_dir, start_step)
    distance = estimator.state_distance if estimator is not None else (lambda obs: 0.0)
    ood_distances: list[float] = []   # unclamped d^u of the OOD states since the last evaluation
    nonfinite_warned = 0
    obs, info = env.reset(seed=options.seed + start_step)
    in_distribution = info["in_distribution"]
    d_u = distance(obs)
    losses: dict[str, float] = {}
    started = time.perf_counter()
    bar = tqdm(total=options.steps, initial=start_step, disable=not options.progress,
               desc=f"{method} {options.task}", unit="step", smoothing=0.05,
               mininterval=1.0 if sys.stderr.isatty() else 60.0)
    resume_file = options.out_dir / RESUME_FILE
    if options.steps <= max(options.random_steps, options.batch_size - 1):
        print(f"sero: warning: --steps {options.steps} ends before the first update (random actions for "
              f"--random-steps {options.random_steps}, a batch needs {options.batch_size} transitions): no update "
              "happens", file=sys.stderr)
    try:
        for step in range(start_step, options.steps):
            if step < options.random_steps:
                action = env.action_space.sample()
            else:
                action = agent.act(obs, deterministic=False)
            next_obs, _, terminated, truncated, info = env.step(action)
            if estimator is not None:
                unclamped = float(estimator(torch.as_tensor(next_obs), clamp=False))
                next_d_u = estimator.acting_distance(unclamped)
                if not info["in_distribution"]:
                    # Non-finite: beyond any trained range (inf keeps the median meaningful).
                    ood_distances.append(unclamped if math.isfinite(unclamped) else math.inf)
            else:
                next_d_u = 0.0
            replay.add(obs, action, next_obs, info["task_reward"], terminated, in_distribution, d_u, next_d_u)
            obs, in_distribution, d_u = next_obs, info["in_distribution"], next_d_u
            if terminated or truncated:
                obs, info = env.reset()
                in_distribution = info["in_distribution"]
                d_u = distance(obs)
            # The study's start: no update during the random phase (the first comes at step
            # random_steps + 1).
            if step >= options.random_steps and len(replay) >= options.batch_size:
                losses = agent.learner.update(replay.sample(options.batch_size, rng))
            done = step + 1
            bar.update(1)
            if done % options.eval_every == 0 or done == options.steps:
                returns = evaluate(agent, eval_env, options.eval_episodes, seed=10_000 + done).returns
                elapsed = time.perf_counter() - started
                row = {"step": done, "eval_return_mean": float(np.mean(returns)),
                       "eval_return_std": float(np.std(returns)), "episodes": len(returns),
                       "updates": agent.learner.updates, "alpha": agent.learner.alpha,
                       "critic_loss": losses.get("critic_loss", float("nan")),
                       "policy_loss": losses.get("policy_loss", float("nan")),
                       "steps_per_s": (done - start_step) / elapsed, "wall_s": elapsed,
                       "q_at_spawn": q_at(agent, eval_env.reset(seed=10_000 + done)[0])}
                if estimator is not None:
                    if estimator.nonfinite_distances > nonfinite_warned:
                        tqdm.write(f"warning: step {done}: {estimator.nonfinite_distances - nonfinite_warned} "
                                   "states since the last evaluation had a non-finite d^u, stored as 1",
                                   file=sys.stderr)
                        nonfinite_warned = estimator.nonfinite_distances
                    row.update(ood_states=len(ood_distances),
                               ood_share_below_1=float(np.mean(np.less(ood_distances, 1.0)))
                               if ood_distances else float("nan"),
                               ood_median_unclamped=float(np.median(ood_distances))
                               if ood_distances else float("nan"))
                    ood_distances.clear()
                log.write(row)
                bar.set_postfix(eval_return=f"{np.mean(returns):.1f}", alpha=f"{agent.learner.alpha:.3f}")
            if done < options.steps and (done % options.save_every == 0 or stop_requested.is_set()):
                agent.save(resume_file, method, replay, extra={**_resume_extra(options, done), **(extra or {})})
                if stop_requested.is_set():
                    raise RunInterrupted(resume_file, done)
    finally:
        bar.close()
        log.close()
    agent.save(resume_file, method, replay, extra={**_resume_extra(options, options.steps), **(extra or {})})
    return agent


def _resume_extra(options: RunOptions, step: int) -> dict:
    """What a resume file records of its run beyond the agent's own header fields."""
    return {"run_step": step, "seed": options.seed, "replay_capacity": options.replay_capacity,
            "random_steps": options.random_steps}


def _check_started_from(resume: Path, agent: Agent, checkpoint: Path, task: str) -> None:
    """A retraining run's pi_org and sigma_max are the trained policy's it started from:
    ``checkpoint`` must hold the same."""
    _, tensors = load_checkpoint(checkpoint, task)
    trained = {name[len("policy."):]: t for name, t in tensors.items() if name.startswith("policy.")}
    started = agent.policy_org.state_dict() if agent.policy_org is not None else {}
    same = (trained.keys() == started.keys() and all(torch.equal(trained[n], started[n]) for n in trained)
            and "sigma_max" in tensors and agent.sigma_max is not None
            and torch.equal(tensors["sigma_max"], agent.sigma_max))
    if not same:
        raise CheckpointError(f"{resume} holds a run retrained from another trained policy than --checkpoint "
                              f"{checkpoint} (its pi_org and sigma_max differ); use a new --out, or the "
                              "checkpoint the run was started from")


CLAIM_TRIES = 10
"""Tries, 0.1 s apart, to take a run directory's lock before it counts as another run's."""


def _claim(out_dir: Path) -> IO[str]:
    """Hold the run directory until the returned file is closed: two processes on one run
    would interleave their logs and overwrite each other's resume files."""
    out_dir.mkdir(parents=True, exist_ok=True)
    lock = (out_dir / LOCK_FILE).open("a+")
    # A few tries: a sweep asking who holds the directory (sweep.Run.holder) takes a shared lock
    # for a moment; a run holds its exclusive one for as long as it runs.
    for attempt in range(CLAIM_TRIES):
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if attempt + 1 < CLAIM_TRIES:
                time.sleep(0.1)
                continue
            lock.seek(0)
            holder = lock.read().strip() or "?"
            lock.close()
            raise FileExistsError(f"{out_dir} is in use by another run (process {holder}); wait for it to end, "
                                  "or stop it (Ctrl-C or SIGTERM saves its resume file)") from None
    lock.truncate(0)
    lock.write(str(os.getpid()))
    lock.flush()
    return lock


def _resume_or_new(options: RunOptions, build, phase: dict[str, object],
                   started_from: Path | None = None) -> tuple[Agent, ReplayBuffer, int, IO[str]]:
    """Continue from the run directory's resume file when there is one, else ``build()``.

    The resume file must hold the requested run: the task, seed, replay capacity, batch
    size and bf16 setting of ``options``, the phase's own settings ``phase`` (the method and what
    ``run_dir.check_resume`` takes beyond ``options``) and,
    for retraining, the trained policy ``started_from``. A new run needs a directory without
    another run's log. Nothing of the run is changed before these checks (``run.lock``, which
    holds the directory for this process, aside).
    """
    resume, final = options.out_dir / RESUME_FILE, options.out_dir / FINAL_FILE
    if started_from is not None and Path(started_from).resolve() == final.resolve():
        raise FileExistsError(f"--checkpoint {started_from} is the final file of the run in {options.out_dir}, "
                              "which the run would overwrite: give the run another --out")
    task = get_task(options.task).spec
    replay = ReplayBuffer(task.obs_size, task.action_size, options.replay_capacity)
    if resume.exists():
        claim = _claim(options.out_dir)
        try:
            return (*_resume(options, phase, started_from, replay), claim)
        except BaseException:
            claim.close()
            raise
    progress = options.out_dir / PROGRESS_FILE
    if progress_rows(progress):
        raise FileExistsError(f"{progress} logs a run that has no {RESUME_FILE} to continue from; use a new "
                              "--out, or remove that file to start over there")
    if final.exists():
        raise FileExistsError(f"{final} is there without a run's {RESUME_FILE}: a new run would overwrite it; "
                              "use a new --out")
    agent = build()
    return agent, replay, 0, _claim(options.out_dir)


def _resume(options: RunOptions, phase: dict[str, object], started_from: Path | None,
            replay: ReplayBuffer) -> tuple[Agent, ReplayBuffer, int]:
    """The agent, replay buffer and step of the resume file, once it is the run requested."""
    resume = options.out_dir / RESUME_FILE
    header = read_header(resume)
    step = int(header.extra.get("run_step", 0))
    if step > options.steps:
        raise CheckpointError(f"{resume} is at step {step}, beyond --steps {options.steps}: give --steps {step} "
                              "or more to continue the run")
    if step == options.steps and (options.out_dir / FINAL_FILE).exists():
        raise FileExistsError(f"the run in {options.out_dir} finished at step {step} "
                              f"({options.out_dir / FINAL_FILE}); give more --steps to continue it")
    check_resume(resume, header, task=options.task, seed=options.seed, replay_capacity=options.replay_capacity,
                 random_steps=options.random_steps, batch_size=options.batch_size,
                 bf16_matmuls=options.bf16_matmuls, **phase)
    agent, header = load_for_task(resume, options.task, learning=True, replay=replay, sigma_max_required=False)
    if started_from is not None:
        _check_started_from(resume, agent, started_from, options.task)
    print(f"resuming {resume} at step {step} ({len(replay)} transitions, {agent.learner.updates} updates)")
    return agent, replay, step




def sigma_max_chunk(mc_samples: int, hidden_size: int) -> int:
    """States per batch of sigma_max's passes: each state's take two keep-masks and the
    features, ``mc_samples`` x ``hidden_size`` float32 each, so a batch stays within
    SIGMA_MAX_CHUNK_BYTES (a run's last step never fails for the memory of its sigma_max)."""
    per_state = 3 * 4 * mc_samples * hidden_size
    return max(1, min(SIGMA_MAX_CHUNK_STATES, SIGMA_MAX_CHUNK_BYTES // per_state))


def replay_memory_problem(options: RunOptions) -> str | None:
    """Why the run's replay buffer cannot fit in this machine's memory (``--replay``), else None:
    found before the run starts, not when the buffer has filled up."""
    spec = get_task(options.task).spec
    row_bytes = sum(array.nbytes for array in ReplayBuffer(spec.obs_size, spec.action_size, 1).arrays.values())
    needed, memory = options.replay_capacity * row_bytes, os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if needed <= memory:
        return None
    return (f"--replay {options.replay_capacity}: the buffer would take {needed / 2 ** 30:.1f} GiB "
            f"({row_bytes} bytes a transition), more than this machine's memory ({memory / 2 ** 30:.1f} GiB)")


def train(options: RunOptions, hidden_size: int = HIDDEN_SIZE, dropout_p: float = DROPOUT_P,
          mc_samples: int = MC_SAMPLES) -> Path:
    """Training phase: SAC on the Normal task; sigma_max from every visited state at the end."""
    def build() -> Agent:
        _seed_everything(options.seed)
        spec = agent_spec_for(options.task, make_env(options.task, "normal"),
                              hidden_size=hidden_size, dropout_p=dropout_p, mc_samples=mc_samples)
        return Agent(spec, method_config("sac", 0.0, 0.0, batch_size=options.batch_size,
                                         bf16_matmuls=options.bf16_matmuls))

    agent, replay, start, claim = _resume_or_new(options, build, {
        "method": "sac", "hidden_size": hidden_size, "dropout_p": dropout_p, "mc_samples": mc_samples})
    # The signals wait from the loop to the final file: a stop during the last saves loses nothing.
    with claim, _stop_requests() as stop_requested:
        agent = _run(agent, "sac", options, "normal", replay, start, stop_requested)
        agent.training_steps = options.steps
        # The replay buffer holds every visited state while steps <= capacity (1e6 by default).
        states = torch.from_numpy(replay.state_dict()["obs"])
        agent.sigma_max = sigma_max_over(agent.policy, states, agent.spec.mc_samples,
                                         sigma_max_chunk(agent.spec.mc_samples, agent.spec.hidden_size))
        return agent.save(options.out_dir / FINAL_FILE, "sac",
                          extra={"sigma_max_states": len(states), "seed": options.seed, "run_step": options.steps})


def retrain(options: RunOptions, checkpoint: Path, method: str, divergence: str = "sampled",
            keep_learner_state: bool = False) -> Path:
    """Retraining phase: the trained agent in the OOD task with one of the study's methods.

    As the study starts it: only the trained actor carries over (``Agent.begin_retraining``)
    and the first ``options.random_steps`` steps act at random without updates;
    ``keep_learner_state`` keeps the trained critic, alpha and optimiser state instead."""
    task = get_task(options.task)

    def build() -> Agent:
        _seed_everything(options.seed)
        config = method_config(method, task.spec.aux_coef, task.spec.upc_coef,
                               uncertainty_threshold=task.spec.own_criterion_epsilon,
                               batch_size=options.batch_size, divergence=divergence,
                               bf16_matmuls=options.bf16_matmuls)
        agent, header = load_for_task(checkpoint, options.task, learning=True)
        if keep_learner_state and header.extra.get(ACTING_ONLY):
            raise CheckpointError(f"{checkpoint}: holds the acting policy only (saved by a policy_node beside a "
                                  "remote learner): there is no learner state for --keep-learner-state to keep")
        agent.begin_retraining(config, keep_learner_state)
        return agent

    agent, replay, start, claim = _resume_or_new(options, build, {
        "method": method, "divergence": divergence, "keep_learner_state": keep_learner_state},
        started_from=checkpoint)
    with claim, _stop_requests() as stop_requested:
        agent = _run(agent, method, options, "ood", replay, start, stop_requested,
                     agent.uncertainty_estimator(),
                     extra={"learner_start": learner_start(keep_learner_state)})
        return agent.save(options.out_dir / FINAL_FILE, method,
                          extra={"seed": options.seed, "checkpoint": str(checkpoint), "run_step": options.steps,
                                 "learner_start": learner_start(keep_learner_state)})


def evaluate_checkpoint(checkpoint: Path, task_name: str, episodes: int, seed: int = 0) -> dict:
    """Mean and std of the return on the Normal and the OOD task (the study's Table 1 layout),
    with OOD states zeroed (the env's reward) and under the raw task reward; and how d^u is
    spread over the visited states (what an uncertainty threshold would see)."""
    task = get_task(task_name)
    agent, header = load_for_task(checkpoint, task_name, sigma_max_required=False)
    _seed_everything(seed)
    # d^u's dropout masks come from a generator of their own, so the episodes (whose policy
    # draws dropout from torch's global one) are the same with or without it.
    estimator = (agent.uncertainty_estimator(torch.Generator().manual_seed(seed))
                 if agent.sigma_max is not None else None)
    threshold = task.spec.own_criterion_epsilon   # the share a SeRO+OC run would call OOD
    result = {"checkpoint": shown_path(checkpoint), "task": task_name, "episodes": episodes,
              "training_steps": header.training_steps, "method": header.method}
    for variant in ("normal", "ood"):
        evaluation = evaluate(agent, make_env(task_name, variant), episodes, seed,
                              estimator.state_distance if estimator is not None else None)
        result[variant] = {"mean": float(np.mean(evaluation.returns)), "std": float(np.std(evaluation.returns)),
                           "task_reward_mean": float(np.mean(evaluation.task_returns)),
                           "task_reward_std": float(np.std(evaluation.task_returns))}
        if estimator is not None:
            distances = np.asarray(evaluation.uncertainty_distances)
            result[variant]["uncertainty_distance"] = {
                "states": len(distances), "median": float(np.median(distances)),
                "p99": float(np.percentile(distances, 99)), "max": float(distances.max()),
                "threshold": threshold, "fraction_above_threshold": float(np.mean(distances > threshold))}
    return result
