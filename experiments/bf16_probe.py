"""Would bfloat16 matmuls reach issue 2's learner target (ratio >= 1.3 against SB3)?

Our SeRO update in fp32 and under ``torch.autocast("cpu", dtype=torch.bfloat16)``, beside
Stable-Baselines3's SAC update, in alternating rounds (the same scheme as
``sero bench learner``). A measurement only: the learner itself stays fp32.

    .venv/bin/python experiments/bf16_probe.py --threads 2
"""
from __future__ import annotations

import argparse
import copy
import json
import statistics
import time

import numpy as np
import torch

from sero_ros.bench import _filled_replay, _sb3_sac
from sero_ros.core.learner import Learner, method_config
from sero_ros.core.networks import GaussianPolicy, TwinCritic
from sero_ros.tasks import get_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--updates", type=int, default=30, help="updates per round")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    spec = get_task("half_cheetah").spec
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    policy = GaussianPolicy(spec.obs_size, spec.action_size)
    learner = Learner(policy, TwinCritic(spec.obs_size, spec.action_size),
                      method_config("sero", spec.aux_coef, spec.upc_coef), copy.deepcopy(policy))
    replay = _filled_replay(spec.obs_size, spec.action_size, 10_000, rng)
    baseline = _sb3_sac(spec.obs_size, spec.action_size, 10_000, 256, rng)

    def fp32() -> None:
        for _ in range(args.updates):
            learner.update(replay.sample(256, rng))

    def bf16() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fp32()

    def sb3() -> None:
        baseline.train(gradient_steps=args.updates, batch_size=256)

    sides = {"fp32": fp32, "autocast_bf16": bf16, "sb3": sb3}
    rates: dict[str, list[float]] = {name: [] for name in sides}
    for run in sides.values():  # warm-up
        run()
    for _ in range(args.rounds):
        for name, run in sides.items():
            start = time.perf_counter()
            run()
            rates[name].append(args.updates / (time.perf_counter() - start))
    medians = {name: statistics.median(values) for name, values in rates.items()}
    print(json.dumps({"torch_threads": args.threads, "updates_per_s": {k: round(v, 1) for k, v in medians.items()},
                      "ratio_fp32": round(medians["fp32"] / medians["sb3"], 3),
                      "ratio_autocast_bf16": round(medians["autocast_bf16"] / medians["sb3"], 3)}))


if __name__ == "__main__":
    main()
