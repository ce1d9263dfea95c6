"""Seen from each robot's OOD spawn, does the SeRO reward pay more for getting up than for lying?

The reward of retraining (docs/METHOD.md, "Reward in retraining"): r_t = r^e_t where s_t is
in distribution (the task's predicate), -lambda d^u(s_{t+1}) where it is not, with d^u under
the shipped trained policy (pi_org of every grid run) and its sigma_max; an OOD-task episode
ends when the robot leaves the distribution it came back to (0 from then on). Per robot, the
discounted return of that reward (gamma 0.99, the critic's) over one episode's first
``--horizon`` steps from the OOD spawn, and along the way d^u out of distribution, of:
- still: zero actions, lying where it spawned;
- get_up: the open-loop sequence that experiments/get_up_probe.py's search finds (scored by
  how close the robot comes to the predicate, blind to d^u): a way up that the model allows;
- get_up_then_trained: that climb, with the shipped trained policy acting from the first
  in-distribution state on: what getting up is worth to a policy that stays up;
- sero_search: the same search scored by this return itself, i.e. what the reward,
  optimised over whole open-loop plans, leads to; sero_search_then_trained: the same with
  the trained policy taking over once up (the best climb for a policy that can stay up);
- policy: with ``--policy TASK=CHECKPOINT``, that policy's deterministic rollout (a retraining
  run's final policy, e.g. one that learned to lie); policy_continued: its next ``--horizon``
  steps; sero_search_from_policy: the best open-loop plan the search finds for those steps
  instead, from where the policy has brought the robot (both counted from there).

Lying forever at a distance d is worth -lambda d / (1 - gamma); a climb of k steps at d^u 1
that ends in a fall is worth about -lambda (1 - gamma^k) / (1 - gamma): the climb pays only if
d > 1 - gamma^k, or if the robot stays up and earns r^e once it is there.

    .venv/bin/python experiments/sero_reward_probe.py --json docs/results/sero_reward_probe.json \
        --policy walker2d=runs/walker2d-sero-seed1/final.safetensors
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from get_up_probe import cross_entropy, search
from sero_ros.core.agent import Agent
from sero_ros.core.learner import training_reward
from sero_ros.core.methods import LearnerConfig, method_config
from sero_ros.core.replay import Batch
from sero_ros.tasks import TASK_NAMES, get_task
from sero_ros.tools.demo import cpu_model
from sim_bridge.envs import make_env

GAMMA = LearnerConfig().gamma   # the learner's discount: what its values, Q at the OOD spawn, are in


def rollout(env, seed: int, horizon: int, act) -> dict[str, np.ndarray]:
    """One OOD-task episode's first ``horizon`` steps from the spawn of ``seed``, acting with
    ``act(step, obs)``: per transition t, whether s_t and s_{t+1} are in distribution, r^e_t
    and s_{t+1}; and whether the episode ended (left the distribution it came back to)."""
    torch.manual_seed(seed)   # a policy's dropout when acting: the same draws for every rollout
    obs, info = env.reset(seed=seed)
    columns = {"inside": [], "next_inside": [], "task_reward": [], "next_obs": []}
    for step in range(horizon):
        columns["inside"].append(info["in_distribution"])
        obs, _, terminated, truncated, info = env.step(act(step, obs))
        columns["next_inside"].append(info["in_distribution"])
        columns["task_reward"].append(info["task_reward"])
        columns["next_obs"].append(obs)
        if terminated or truncated:
            break
    return {**{name: np.array(values) for name, values in columns.items()}, "terminated": terminated}


class SeroReturn:
    """The discounted SeRO return of a rollout; d^u's dropout masks are drawn from one seed
    for every rollout, so two plans differ by their states only."""

    def __init__(self, task: str, checkpoint: Path, seed: int):
        spec = get_task(task).spec
        agent, _ = Agent.load(checkpoint, task, spec.obs_size, spec.action_size, learning=False)
        self.generator = torch.Generator()
        self.estimator = agent.uncertainty_estimator(self.generator)
        self.config = method_config("sero", spec.aux_coef, spec.upc_coef)
        self.seed = seed

    def distances(self, record: dict[str, np.ndarray]) -> np.ndarray:
        self.generator.manual_seed(self.seed)
        return self.estimator(torch.as_tensor(record["next_obs"], dtype=torch.float32)).numpy()

    def rewards(self, record: dict[str, np.ndarray]) -> np.ndarray:
        """r_t as the learner computes it (``training_reward``), per transition."""
        steps = len(record["inside"])
        nothing = torch.zeros(steps, 0)   # what the reward does not read
        batch = Batch(obs=nothing, action=nothing, next_obs=torch.as_tensor(record["next_obs"], dtype=torch.float32),
                      task_reward=torch.as_tensor(record["task_reward"], dtype=torch.float32),
                      terminated=torch.zeros(steps), in_distribution=torch.as_tensor(record["inside"], dtype=torch.float32),
                      uncertainty=torch.zeros(steps), next_uncertainty=torch.as_tensor(self.distances(record)))
        return training_reward(batch, self.config).double().numpy()

    def discounted_rewards(self, record: dict[str, np.ndarray], start: int = 0) -> np.ndarray:
        """gamma^k r_{start+k} for the transitions from ``start`` on, discounted from there."""
        reward = self.rewards(record)[start:]
        return reward * GAMMA ** np.arange(len(reward))

    def __call__(self, record: dict[str, np.ndarray], start: int = 0) -> float:
        """The discounted return from ``start`` on."""
        return float(np.sum(self.discounted_rewards(record, start)))

    def summary(self, record: dict[str, np.ndarray], start: int = 0) -> dict:
        """The return from ``start``, its two parts (out of distribution: -lambda d^u; in it:
        r^e), and where the rollout went: in distribution when, d^u out of it."""
        inside = record["inside"][start:]
        next_inside = record["next_inside"][start:]
        distance = self.distances(record)[start:]   # d^u(s_{t+1})
        discounted = self.discounted_rewards(record, start)
        out_distance = distance[~next_inside]
        first = int(np.argmax(next_inside)) + 1 if next_inside.any() else None
        before = distance[: first - 1] if first is not None else distance   # the OOD states on the way
        return {"sero_return": round(float(np.sum(discounted)), 3),
                "ood_part": round(float(np.sum(discounted[~inside])), 3),
                "in_distribution_part": round(float(np.sum(discounted[inside])), 3),
                "steps": len(inside), "terminated": record["terminated"],
                "first_in_distribution_step": first, "in_distribution_states": int(next_inside.sum()),
                "ood_distance_median": round(float(np.median(out_distance)), 4) if len(out_distance) else None,
                "ood_distance_at_1": round(float(np.mean(out_distance >= 1.0)), 4) if len(out_distance) else None,
                "distance_max_before_in_distribution": round(float(before.max()), 4) if len(before) else None,
                "lying_forever_at_median": (round(-self.config.aux_coef * float(np.median(out_distance)) / (1 - GAMMA), 3)
                                            if len(out_distance) else None)}


def open_loop(knots: np.ndarray, every: int):
    return lambda step, obs: knots[min(step // every, len(knots) - 1)]


def deterministic(agent: Agent):
    return lambda step, obs: agent.act(obs, deterministic=True)


def switch(first, steps: int, then):
    """Act with ``first`` for ``steps`` steps, then with ``then`` (its steps counted from 0)."""
    return lambda step, obs: first(step, obs) if step < steps else then(step - steps, obs)


def hand_over(env, first, then):
    """Act with ``first`` until the robot is in distribution, then with ``then`` for good
    (a new one for every rollout: it remembers the hand-over)."""
    handed = False

    def act(step: int, obs: np.ndarray) -> np.ndarray:
        nonlocal handed
        handed = handed or env.task.is_in_distribution(env.sim.qpos, env.sim.qvel)
        return then(step, obs) if handed else first(step, obs)
    return act


def probe(task: str, checkpoint: Path, policy: Path | None, args) -> dict:
    env = make_env(task, "ood")
    spec = get_task(task).spec
    score = SeroReturn(task, checkpoint, args.seed)
    elites = max(4, args.population // 8)
    shape = (args.horizon // args.every, env.action_space.shape[0])
    low, high = env.action_space.low, env.action_space.high
    zero = np.zeros(env.action_space.shape)
    results = {"aux_coef": score.config.aux_coef, "checkpoint": str(checkpoint),
               "still": score.summary(rollout(env, args.seed, args.horizon, lambda step, obs: zero))}
    _, get_up_knots = search(task, args.horizon, args.every, args.population, elites, args.iterations, args.seed)
    get_up = open_loop(get_up_knots, args.every)
    results["get_up"] = score.summary(rollout(env, args.seed, args.horizon, get_up))
    # The same climb, and the best climb the search finds, with the trained policy taking over
    # once up: what getting up is worth to a policy that can stay up, a value a learner can
    # only know once it has been there.
    trained = deterministic(Agent.load(checkpoint, task, spec.obs_size, spec.action_size, learning=False)[0])
    results["get_up_then_trained"] = score.summary(
        rollout(env, args.seed, args.horizon, hand_over(env, get_up, trained)))
    for name, plan in (("sero_search", lambda knots: open_loop(knots, args.every)),
                       ("sero_search_then_trained", lambda knots: hand_over(env, open_loop(knots, args.every), trained))):
        knots, _, history = cross_entropy(
            lambda knots: -score(rollout(env, args.seed, args.horizon, plan(knots))),
            shape, low, high, args.population, elites, args.iterations, np.random.default_rng(args.seed))
        results[name] = {**score.summary(rollout(env, args.seed, args.horizon, plan(knots))),
                         "best_return_per_iteration": [round(-key, 3) for key in history]}
    if policy is None:
        return results
    # From where the policy has brought the robot after one horizon: go on with it, or the
    # open-loop plan the same search finds best from there (both counted from that step).
    agent, _ = Agent.load(policy, task, spec.obs_size, spec.action_size, learning=False)
    after = args.horizon
    results["policy"] = {"checkpoint": str(policy),
                         **score.summary(rollout(env, args.seed, after, deterministic(agent)))}
    continued = rollout(env, args.seed, 2 * after, deterministic(agent))
    if len(continued["inside"]) <= after:
        return results   # its episode ended within the first horizon: nothing to go on from
    results["policy_continued"] = score.summary(continued, start=after)
    knots, _, history = cross_entropy(
        lambda knots: -score(rollout(env, args.seed, 2 * after, switch(deterministic(agent), after,
                                                                       open_loop(knots, args.every))), start=after),
        shape, low, high, args.population, elites, args.iterations, np.random.default_rng(args.seed))
    results["sero_search_from_policy"] = {
        **score.summary(rollout(env, args.seed, 2 * after, switch(deterministic(agent), after,
                                                                  open_loop(knots, args.every))), start=after),
        "best_return_per_iteration": [round(-key, 3) for key in history]}
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    parser.add_argument("--horizon", type=int, default=200, help="steps of each rollout from the spawn")
    parser.add_argument("--every", type=int, default=5, help="steps per knot of an open-loop sequence")
    parser.add_argument("--population", type=int, default=64)
    parser.add_argument("--iterations", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", action="append", default=[], metavar="TASK=CHECKPOINT",
                        help="also roll out this policy on TASK's OOD task (repeatable)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    policies = {}
    for item in args.policy:
        task, sep, path = item.partition("=")
        if not sep or task not in TASK_NAMES or not Path(path).is_file():
            parser.error(f"--policy {item!r}: expected TASK=CHECKPOINT with TASK one of {', '.join(TASK_NAMES)} "
                         "and an existing checkpoint file")
        policies[task] = Path(path)
    torch.set_num_threads(1)
    results = {"cpu": cpu_model(), "command": " ".join(sys.argv), "gamma": GAMMA, "tasks": {}}
    for task in args.tasks:
        started = time.monotonic()
        checkpoint = Path("checkpoints") / f"{task}.safetensors"
        results["tasks"][task] = found = probe(task, checkpoint, policies.get(task), args)
        print(f"{task}: " + "; ".join(
            f"{name} {found[name]['sero_return']} (in distribution at {found[name]['first_in_distribution_step']}, "
            f"OOD d^u median {found[name]['ood_distance_median']})"
            for name in ("still", "get_up", "get_up_then_trained", "sero_search", "sero_search_then_trained",
                         "policy", "policy_continued", "sero_search_from_policy")
            if name in found)
            + f" ({time.monotonic() - started:.0f} s)", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
