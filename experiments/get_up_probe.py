"""Can each robot get up from its OOD spawn at all, and how often does chance do it?

Two probes per robot on the OOD task (our stock gymnasium models; the study's differ: see
docs/RESULTS.md, "Departures from the study"), no policy involved:
- chance: episodes of uniformly random actions, as in retraining's first 10k steps. The
  share of episodes that reach an in-distribution state, and where. This is what SAC-zero
  has to find its first reward with.
- search: the cross-entropy method over open-loop action sequences (a knot every few
  steps), scored by how close the robot comes to the task's in-distribution predicate. A
  sequence that reaches it shows the model allows getting up.

    .venv/bin/python experiments/get_up_probe.py --json docs/results/get_up_probe.json
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from sero_ros.tasks import TASK_NAMES, EPISODE_STEPS
from sero_ros.tasks.half_cheetah import wrapped_pitch
from sero_ros.tools.demo import cpu_model
from sim_bridge.envs import make_env


def shortfall(task: str, qpos: np.ndarray) -> float:
    """How far the state is from the task's in-distribution predicate (0 inside it), in the
    predicate's own terms; the search minimises it."""
    if task == "half_cheetah":
        return max(0.0, abs(wrapped_pitch(qpos[2])) - math.pi / 2)
    if task == "hopper":
        return max(0.0, 0.7 - qpos[1]) + max(0.0, abs(qpos[2]) - 0.2)
    if task == "walker2d":
        return max(0.0, 0.9 - qpos[1]) + max(0.0, abs(qpos[2]) - 0.3)
    w, x, y, z = qpos[3:7]
    upright = (w * w - x * x - y * y + z * z) / (w * w + x * x + y * y + z * z)  # cos of the tilt
    return max(0.0, -upright) + max(0.0, 0.2 - qpos[2])


def chance(task: str, episodes: int, seed: int) -> dict:
    env = make_env(task, "ood")
    rng = np.random.default_rng(seed)
    first_steps, in_distribution_states = [], 0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        first = None
        for step in range(EPISODE_STEPS):
            action = rng.uniform(env.action_space.low, env.action_space.high)
            _, _, terminated, truncated, info = env.step(action)
            if info["in_distribution"]:
                in_distribution_states += 1
                first = step + 1 if first is None else first
            if terminated or truncated:
                break
        first_steps.append(first)
    reached = [s for s in first_steps if s is not None]
    return {"episodes": episodes, "episodes_reaching_in_distribution": len(reached),
            "first_in_distribution_step_median": float(np.median(reached)) if reached else None,
            "in_distribution_states": in_distribution_states}


def cross_entropy(evaluate, shape: tuple[int, int], low: np.ndarray, high: np.ndarray, population: int,
                  elites: int, iterations: int, rng: np.random.Generator) -> tuple[np.ndarray, tuple, list]:
    """The cross-entropy method over open-loop knot sequences of ``shape`` (knots, actions):
    minimises ``evaluate(knots)``, any sortable key. Returns the best sequence, its key and
    the best key of each round."""
    mean, std = np.zeros(shape), np.ones(shape) * (high - low) / 2
    best_knots, best_key, history = None, None, []
    for _ in range(iterations):
        samples = np.clip(mean + std * rng.standard_normal((population, *shape)), low, high)
        keys = [evaluate(knots) for knots in samples]
        order = sorted(range(population), key=lambda i: keys[i])
        if best_key is None or keys[order[0]] < best_key:
            best_knots, best_key = samples[order[0]], keys[order[0]]
        chosen = samples[order[:elites]]
        mean, std = chosen.mean(axis=0), chosen.std(axis=0) + 0.05
        history.append(keys[order[0]])
    return best_knots, best_key, history


def rollout(env, task: str, seed: int, knots: np.ndarray, every: int) -> tuple[float, float]:
    """Best (lowest) shortfall along the open-loop sequence, and the first step inside
    (infinite if none): the search's key."""
    env.reset(seed=seed)
    best = math.inf
    for step in range(knots.shape[0] * every):
        env.step(knots[step // every])
        gap = shortfall(task, env.sim.qpos)
        best = min(best, gap)
        if gap == 0.0 and env.task.is_in_distribution(env.sim.qpos, env.sim.qvel):
            return 0.0, step + 1
    return best, math.inf


def search(task: str, horizon: int, every: int, population: int, elites: int, iterations: int,
           seed: int) -> tuple[dict, np.ndarray]:
    """The search's summary, and its best sequence (the knots)."""
    env = make_env(task, "ood")
    low, high = env.action_space.low, env.action_space.high
    knots, (best_gap, first), history = cross_entropy(
        lambda knots: rollout(env, task, seed, knots, every), (horizon // every, low.size), low, high,
        population, elites, iterations, np.random.default_rng(seed))
    reached = math.isfinite(first)
    return ({"horizon_steps": horizon, "knot_every": every, "population": population, "iterations": iterations,
             "reached_in_distribution": reached, "first_in_distribution_step": first if reached else None,
             "best_shortfall": round(best_gap, 4),
             "best_shortfall_per_iteration": [round(key[0], 4) for key in history]}, knots)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    parser.add_argument("--episodes", type=int, default=20, help="random-action episodes per robot")
    parser.add_argument("--horizon", type=int, default=200, help="steps of an open-loop sequence")
    parser.add_argument("--every", type=int, default=5, help="steps per knot of the sequence")
    parser.add_argument("--population", type=int, default=64)
    parser.add_argument("--iterations", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    results = {"cpu": cpu_model(), "command": " ".join(sys.argv), "tasks": {}}
    for task in args.tasks:
        started = time.monotonic()
        by_chance = chance(task, args.episodes, args.seed)
        searched, _ = search(task, args.horizon, args.every, args.population, max(4, args.population // 8),
                             args.iterations, args.seed)
        results["tasks"][task] = {"chance": by_chance, "search": searched}
        print(f"{task}: chance {by_chance['episodes_reaching_in_distribution']} of {args.episodes} episodes in "
              f"distribution (median first step {by_chance['first_in_distribution_step_median']}); search: "
              f"{'reached at step ' + str(searched['first_in_distribution_step']) if searched['reached_in_distribution'] else 'not reached, best shortfall ' + str(searched['best_shortfall'])}"
              f" ({time.monotonic() - started:.0f} s)", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
