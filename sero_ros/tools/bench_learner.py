"""Benchmarks measured side by side in one process, so machine noise hits both sides alike."""
from __future__ import annotations

import copy
import statistics
import time

import numpy as np
import torch
from torch.nn import functional as F

from sero_ros.core.learner import Learner
from sero_ros.core.methods import BATCH_SIZE, MC_SAMPLES, method_config
from sero_ros.core.networks import GaussianPolicy, TwinCritic
from sero_ros.core.replay import ReplayBuffer
from sero_ros.core.uncertainty import UncertaintyEstimator, uncertainty_distance
from sero_ros.tasks import get_task


def filled_replay(obs_size: int, action_size: int, rows: int, rng: np.random.Generator) -> ReplayBuffer:
    """A replay buffer of ``rows`` random transitions (what the update reads; the values do not matter)."""
    replay = ReplayBuffer(obs_size, action_size, rows)
    for _ in range(rows):
        replay.add(rng.normal(size=obs_size), rng.uniform(-1, 1, action_size), rng.normal(size=obs_size),
                   rng.normal(), rng.random() < 0.01, rng.random() < 0.5, rng.random(), rng.random())
    return replay


def sb3_sac(obs_size: int, action_size: int, rows: int, batch_size: int, rng: np.random.Generator):
    """Stable-Baselines3's SAC with the study's sizes, its buffer filled with random rows."""
    try:
        import gymnasium as gym
        from stable_baselines3 import SAC
        from stable_baselines3.common.logger import configure
    except ImportError as error:  # bench-only dependency
        raise SystemExit(f"sero bench learner needs stable-baselines3 for its baseline ({error}); "
                         "`make setup` installs it") from error

    class _Spaces(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_size,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (action_size,), np.float32)

    model = SAC("MlpPolicy", _Spaces(), batch_size=batch_size, buffer_size=rows, learning_starts=0,
                learning_rate=3e-4, gamma=0.99, tau=0.005, ent_coef="auto", device="cpu",
                policy_kwargs={"net_arch": [256, 256]})
    model.set_logger(configure(None, []))
    for _ in range(rows):
        model.replay_buffer.add(rng.normal(size=(1, obs_size)), rng.normal(size=(1, obs_size)),
                                rng.uniform(-1, 1, (1, action_size)), np.array([rng.normal()]),
                                np.array([False]), [{}])
    return model


@torch.no_grad()
def _reference_distance(policy: GaussianPolicy, obs: torch.Tensor, sigma_max: torch.Tensor) -> float:
    """d^u the straightforward way (as in the study's code): a Python loop of N encoder
    passes with nn.Dropout semantics, then torch's unbiased variance."""
    encoder = policy.encoder
    samples = []
    for _ in range(MC_SAMPLES):
        hidden = F.dropout(F.relu(encoder.fc1(obs)), encoder.dropout_p, training=True)
        samples.append(F.dropout(F.relu(encoder.fc2(hidden)), encoder.dropout_p, training=True))
    return float(uncertainty_distance(torch.stack(samples).var(dim=0), sigma_max))


UNCERTAINTY_STATES = 2000
"""States the d^u side times, split over the rounds."""


def bench_learner(task_name: str = "half_cheetah", rounds: int = 7, updates_per_round: int = 50,
                  batch_size: int = BATCH_SIZE, states: int = UNCERTAINTY_STATES) -> dict:
    """SeRO retraining updates/s (sampling, all losses, UPC with pi_org), in float32 and with
    bf16 hidden products, against SB3's SAC update on the same sizes, alternating in rounds;
    and d^u time per single state against the straightforward per-sample loop, also in
    alternating rounds."""
    if rounds > states:
        raise ValueError(f"--rounds {rounds}: at most {states}, the states the d^u side times in its rounds")
    spec = get_task(task_name).spec
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    policy = GaussianPolicy(spec.obs_size, spec.action_size)
    critic = TwinCritic(spec.obs_size, spec.action_size)
    learners = {bf16: Learner(copy.deepcopy(policy), copy.deepcopy(critic),
                              method_config("sero", spec.aux_coef, spec.upc_coef, batch_size=batch_size,
                                            bf16_matmuls=bf16), copy.deepcopy(policy))
                for bf16 in (False, True)}
    replay = filled_replay(spec.obs_size, spec.action_size, 10_000, rng)
    baseline = sb3_sac(spec.obs_size, spec.action_size, 10_000, batch_size, rng)

    def ours(learner: Learner) -> None:
        for _ in range(updates_per_round):
            learner.update(replay.sample(batch_size, rng))

    def theirs() -> None:
        baseline.train(gradient_steps=updates_per_round, batch_size=batch_size)

    sides = {"float32": lambda: ours(learners[False]), "bf16": lambda: ours(learners[True]), "sb3": theirs}
    rates: dict[str, list[float]] = {name: [] for name in sides}
    for run in sides.values():  # warm-up
        run()
    for _ in range(rounds):
        for name, run in sides.items():
            start = time.perf_counter()
            run()
            rates[name].append(updates_per_round / (time.perf_counter() - start))
    updates_per_s, bf16_updates_per_s, baseline_updates_per_s = (
        statistics.median(rates[name]) for name in ("float32", "bf16", "sb3"))

    # d^u of one state at a time, as the nodes compute it, against the study's way: N
    # separate dropout passes and torch's variance. Alternating rounds; medians.
    sigma_max = torch.rand(policy.hidden_size) + 0.1
    estimator = UncertaintyEstimator(policy, sigma_max, n_samples=MC_SAMPLES)
    observations = torch.randn(states, spec.obs_size)
    per_round = max(1, states // rounds)
    our_us, reference_us = [], []

    def timed(distance, chunk) -> float:
        start = time.perf_counter()
        for obs in chunk:
            distance(obs)
        return (time.perf_counter() - start) / len(chunk) * 1e6

    def reference(obs: torch.Tensor) -> float:
        return _reference_distance(policy, obs, sigma_max)

    for distance in (estimator, reference):
        timed(distance, observations[:100])  # warm-up
    for index in range(rounds):
        chunk = observations[index * per_round:(index + 1) * per_round]
        our_us.append(timed(estimator, chunk))
        reference_us.append(timed(reference, chunk))
    uncertainty_us = statistics.median(our_us)
    reference_uncertainty_us = statistics.median(reference_us)

    return {
        "task": task_name, "batch_size": batch_size, "rounds": rounds,
        "updates_per_round": updates_per_round, "torch_threads": torch.get_num_threads(),
        "updates_per_s": round(updates_per_s, 2),
        "baseline_updates_per_s": round(baseline_updates_per_s, 2),
        "ratio": round(updates_per_s / baseline_updates_per_s, 3),
        "bf16_updates_per_s": round(bf16_updates_per_s, 2),
        "bf16_ratio": round(bf16_updates_per_s / baseline_updates_per_s, 3),
        "uncertainty_us_per_state": round(uncertainty_us, 1),
        "reference_uncertainty_us_per_state": round(reference_uncertainty_us, 1),
        "uncertainty_speedup": round(reference_uncertainty_us / uncertainty_us, 2),
        "mc_samples": MC_SAMPLES,
    }
