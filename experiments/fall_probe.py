"""Does the shipped decision rule notice a fall, not only the OOD spawn it was calibrated on?

`sero calibrate` measures pushes into each robot's OOD spawn pose. A robot can also fall into
other poses: the online Hopper run (docs/RESULTS.md, "Online recovery over ROS") fell again
in task mode after a switch back and lay on the floor unnoticed. Here, per robot: Normal
running with the shipped policy (deterministic, as in task mode), then a knock (uniformly
random actions) until the task's in-distribution predicate fails, then the policy again;
d^u of the trained policy at every state, and the rule of params/<robot>.yaml on them, as
ood_monitor_node and policy_node run it (sero_ros.tools.calibrate.flag_intervals).
A fall is a knock after which the robot is still out of distribution PUSH_WINDOW_S later (a
stumble it recovers from by itself is not counted); it counts as noticed when the rule's
flag rises within that window.

    .venv/bin/python experiments/fall_probe.py --falls 50 --json docs/results/fall_probe.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from sero_ros.core.agent import Agent
from sero_ros.nodes.parameters import DETECTION_FIELDS, detection_settings, policy_node_value
from sero_ros.resources import params_file, shipped_checkpoint
from sero_ros.tasks import TASK_NAMES, get_task
from sero_ros.tools.calibrate import PUSH_AFTER_S, PUSH_WINDOW_S, auroc, flag_intervals
from sero_ros.tools.demo import cpu_model
from sim_bridge.envs import make_env

KNOCK_MAX_S = 3.0
"""Random actions for at most this long; a robot still up after it is not counted."""


def probe(task_name: str, falls: int, seed: int) -> dict:
    task = get_task(task_name)
    dt = task.spec.dt
    checkpoint = shipped_checkpoint(task_name)
    agent, header = Agent.load(checkpoint, task_name, task.spec.obs_size, task.spec.action_size)
    estimator = agent.uncertainty_estimator(torch.Generator().manual_seed(seed))
    params = params_file(task_name)
    settings = detection_settings({name: policy_node_value(params, name, task.spec) for name in DETECTION_FIELDS})
    env = make_env(task_name, "normal")
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    window = int(round(PUSH_WINDOW_S / dt))
    delays, fallen_distances, normal_distances, missed, up_already, knocks, stumbles = [], [], [], 0, 0, 0, 0
    while len(delays) + missed + up_already < falls:
        knocks += 1
        obs, _ = env.reset(seed=seed + knocks)
        distances = [estimator.state_distance(torch.as_tensor(obs))]
        for _ in range(int(rng.integers(int(PUSH_AFTER_S[0] / dt), int(PUSH_AFTER_S[1] / dt)))):
            obs, _, terminated, truncated, _ = env.step(agent.act(obs, deterministic=True))
            if terminated or truncated:
                break
            distances.append(estimator.state_distance(torch.as_tensor(obs)))
        running = list(distances)   # Normal running before the knock
        fell_at = None
        for _ in range(int(KNOCK_MAX_S / dt)):
            obs, _, terminated, _, info = env.step(rng.uniform(env.action_space.low, env.action_space.high))
            distances.append(estimator.state_distance(torch.as_tensor(obs)))
            if not info["in_distribution"]:
                fell_at = len(distances) - 1
                break
        if fell_at is None:
            continue   # still up: not a fall
        down = []
        for _ in range(window):
            obs, _, _, _, info = env.step(agent.act(obs, deterministic=True))
            distances.append(estimator.state_distance(torch.as_tensor(obs)))
            if not info["in_distribution"]:
                down.append(distances[-1])
        if info["in_distribution"]:
            stumbles += 1   # back up by itself
            continue
        fallen_distances += down
        normal_distances += running
        intervals = flag_intervals(settings, np.asarray(distances))
        if any(rise < fell_at < fall for rise, fall in intervals):
            up_already += 1   # the knock itself was noticed before the fall
            continue
        after = [rise for rise, _ in intervals if fell_at <= rise <= fell_at + window]
        if after:
            delays.append((after[0] - fell_at) * dt)
        else:
            missed += 1
    fallen = np.asarray(fallen_distances)
    return {"checkpoint": checkpoint.name, "training_steps": header.training_steps, "settings": settings.as_dict(),
            "falls": falls, "knocks": knocks, "stumbles": stumbles, "noticed_during_the_knock": up_already,
            "falls_noticed": len(delays), "falls_missed": missed,
            "delay_median_s": float(np.median(delays)) if delays else None,
            "delay_max_s": float(np.max(delays)) if delays else None,
            "fallen_distance_median": float(np.median(fallen)) if fallen.size else None,
            "fallen_share_above_threshold": float(np.mean(fallen > settings.threshold)) if fallen.size else None,
            # how well d^u itself tells the fallen states from the running before each knock
            "auroc_running_vs_fallen": auroc(np.asarray(normal_distances), fallen) if fallen.size else None,
            "running_distance_p99": float(np.percentile(normal_distances, 99)) if normal_distances else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    parser.add_argument("--falls", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = {"cpu": cpu_model(), "command": " ".join(sys.argv), "window_s": PUSH_WINDOW_S, "tasks": {}}
    for task in args.tasks:
        result = results["tasks"][task] = probe(task, args.falls, args.seed)
        print(f"{task}: {result['falls_noticed']} of {args.falls} falls noticed within {PUSH_WINDOW_S:g} s "
              f"(median {result['delay_median_s']} s), {result['falls_missed']} missed, "
              f"{result['noticed_during_the_knock']} noticed during the knock; fallen d^u median "
              f"{result['fallen_distance_median']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
