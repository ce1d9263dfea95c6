"""Does each robot's shipped decision rule notice a fall, not only the OOD spawn pose?

The falls of `sero calibrate` (sero_ros.tools.calibrate.record: Normal running with the
shipped policy, deterministic as in task mode, then a knock of uniformly random actions
until the task's in-distribution predicate fails, the robot still down 2 s later), measured
with the rule of params/<robot>.yaml as ood_monitor_node and policy_node run it; beside them
some Normal running, to see how well d^u itself tells the fallen states from it.

    .venv/bin/python experiments/fall_probe.py --falls 30 --json docs/results/fall_probe.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sero_ros.core.agent import Agent
from sero_ros.nodes.parameters import DETECTION_FIELDS, detection_settings, policy_node_value
from sero_ros.resources import params_file, shipped_checkpoint
from sero_ros.tasks import TASK_NAMES, get_task
from sero_ros.tools.calibrate import PUSH_WINDOW_S, auroc, measure, record
from sero_ros.tools.demo import cpu_model

NORMAL_HOURS = 0.05
"""Normal running recorded beside the falls (3 min of sim time), for the AUROC."""


def probe(task_name: str, falls: int, seed: int) -> dict:
    task = get_task(task_name)
    checkpoint = shipped_checkpoint(task_name)
    agent, header = Agent.load(checkpoint, task_name, task.spec.obs_size, task.spec.action_size)
    params = params_file(task_name)
    settings = detection_settings({name: policy_node_value(params, name, task.spec) for name in DETECTION_FIELDS})
    recording = record(agent, task_name, NORMAL_HOURS, 0, seed, progress=False, falls=falls)
    result = measure(settings, recording)
    normal, fallen = np.concatenate(recording.normal), np.asarray(recording.fallen)
    return {"checkpoint": checkpoint.name, "training_steps": header.training_steps, "settings": settings.as_dict(),
            "falls": result["falls"], "falls_detected": result["falls_detected"],
            "false_switches": result["false_switches"], "normal_hours": recording.normal_hours,
            "fallen_distance_median": float(np.median(fallen)),
            "fallen_share_above_threshold": float(np.mean(fallen > settings.threshold)),
            "normal_distance_p99": float(np.percentile(normal, 99)),
            "auroc_normal_vs_fallen": auroc(normal, fallen)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    parser.add_argument("--falls", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = {"cpu": cpu_model(), "command": " ".join(sys.argv), "window_s": PUSH_WINDOW_S, "tasks": {}}
    for task in args.tasks:
        result = results["tasks"][task] = probe(task, args.falls, args.seed)
        print(f"{task}: {result['falls_detected']} of {result['falls']} falls noticed; fallen d^u median "
              f"{result['fallen_distance_median']:.3f} ({result['fallen_share_above_threshold']:.0%} above "
              f"{result['settings']['threshold']:g}); AUROC Normal vs fallen {result['auroc_normal_vs_fallen']:.3f}",
              flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
