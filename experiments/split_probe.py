"""Probe for issue 2: does running the update's two halves on the two cores reach ratio 1.3?

The learner's loss is a sum of a critic half (Bellman target and TD loss) and a policy half
(policy, temperature and UPC terms) that touch disjoint parameters. This probe runs them as
two threads, one intra-op thread each, each with its own backward, then one optimiser step;
beside it the learner as shipped (torch's 2 threads) and SB3's SAC update (2 threads), in
alternating rounds. Not part of the package: the split draws random numbers from two threads
at once, so a seeded run would no longer repeat.

    .venv/bin/python experiments/split_probe.py [--rounds 7] [--updates 50]
"""
from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from sero_ros.tools.bench_learner import filled_replay, sb3_sac
from sero_ros.core.learner import Learner, training_reward
from sero_ros.core.methods import method_config
from sero_ros.core.networks import GaussianPolicy, TwinCritic
from sero_ros.core.replay import Batch
from sero_ros.tasks import get_task


class SplitLearner(Learner):
    """The shipped update's losses, the critic half on a second thread."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.worker = ThreadPoolExecutor(1, initializer=torch.set_num_threads, initargs=(1,))

    def critic_half(self, batch: Batch, reward: torch.Tensor, alpha: torch.Tensor) -> None:
        self.critic_loss(batch, reward, alpha).backward()

    def policy_half(self, batch: Batch, alpha: torch.Tensor) -> None:
        policy_loss, alpha_loss, _ = self.policy_and_alpha_losses(batch, alpha)
        (policy_loss + alpha_loss).backward()

    def update(self, batch: Batch) -> dict[str, float]:
        alpha = self.log_alpha.detach().exp()
        self.optimizer.zero_grad(set_to_none=True)
        critic_done = self.worker.submit(self.critic_half, batch, training_reward(batch, self.config), alpha)
        self.policy_half(batch, alpha)
        critic_done.result()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target_critic.parameters()), list(self.critic.parameters()),
                                 self.config.tau)
        self.updates += 1
        return {}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--updates", type=int, default=50)
    args = parser.parse_args()

    spec = get_task("half_cheetah").spec
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    policy = GaussianPolicy(spec.obs_size, spec.action_size)
    critic = TwinCritic(spec.obs_size, spec.action_size)
    config = method_config("sero", spec.aux_coef, spec.upc_coef)
    shipped = Learner(copy.deepcopy(policy), copy.deepcopy(critic), config, copy.deepcopy(policy))
    split = SplitLearner(copy.deepcopy(policy), copy.deepcopy(critic), config, copy.deepcopy(policy))
    replay = filled_replay(spec.obs_size, spec.action_size, 10_000, rng)
    baseline = sb3_sac(spec.obs_size, spec.action_size, 10_000, config.batch_size, rng)

    def ours(learner: Learner, threads: int) -> None:
        torch.set_num_threads(threads)
        for _ in range(args.updates):
            learner.update(replay.sample(config.batch_size, rng))

    def theirs() -> None:
        torch.set_num_threads(2)
        baseline.train(gradient_steps=args.updates, batch_size=config.batch_size)

    sides = {"shipped_2_threads": lambda: ours(shipped, 2), "split_2x1_threads": lambda: ours(split, 1),
             "sb3_2_threads": theirs}
    rates: dict[str, list[float]] = {name: [] for name in sides}
    for run in sides.values():  # warm-up
        run()
    for _ in range(args.rounds):
        for name, run in sides.items():
            start = time.perf_counter()
            run()
            rates[name].append(args.updates / (time.perf_counter() - start))
    medians = {name: round(statistics.median(values), 1) for name, values in rates.items()}
    baseline_rate = medians["sb3_2_threads"]
    print(json.dumps({"updates_per_s": medians,
                      "ratio_shipped": round(medians["shipped_2_threads"] / baseline_rate, 3),
                      "ratio_split": round(medians["split_2x1_threads"] / baseline_rate, 3)}))


if __name__ == "__main__":
    main()
