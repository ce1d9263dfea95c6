"""How d^u is spread over the states a retraining run visited, read from its replay buffer.

Each stored transition carries d^u(s) and whether s was in-distribution (the task's
predicate), so the resume file of a finished run holds the whole retraining phase. Per
window of retraining steps: the share of in-distribution states and the mean task reward
r^e they paid, and among the OOD states the share with d^u below 1 and below 0.5 (where the
auxiliary reward -lambda d^u(s') can tell states apart at all: at 1 it is a constant) and
their median d^u, and the mean r^e the OOD states paid (the reward SAC-env learns from there;
the other methods replace it). Where r^e in distribution is no better than what the method
pays out of it, getting up pays nothing until the robot also does its task.

    .venv/bin/python experiments/replay_uncertainty.py runs/half_cheetah-sero-seed0 ... \
        > docs/results/replay_uncertainty.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sero_ros.core.checkpoint import load_checkpoint
from sero_ros.run_dir import RESUME_FILE

WINDOWS = ((0, 20_000), (20_000, 50_000), (50_000, 100_000), (100_000, 200_000), (200_000, 300_000),
           (300_000, 400_000), (400_000, 600_000), (600_000, 1_000_000))   # those a run reached


def spread(run: Path) -> dict:
    header, tensors = load_checkpoint(run / RESUME_FILE)
    distances = tensors["replay.uncertainty"].numpy()
    inside = tensors["replay.in_distribution"].numpy() > 0.5
    task_reward = tensors["replay.task_reward"].numpy()
    if len(distances) < header.extra.get("run_step", 0):
        raise SystemExit(f"{run}: the replay buffer no longer holds every step of the run")
    windows = []
    for start, end in (window for window in WINDOWS if window[0] < len(distances)):
        window = slice(start, min(end, len(distances)))
        ood = distances[window][~inside[window]]
        windows.append({
            "steps": f"{start}-{end}", "in_distribution": float(inside[window].mean()), "ood_states": len(ood),
            "ood_below_1": float(np.mean(ood < 1.0)) if len(ood) else None,
            "ood_below_0.5": float(np.mean(ood < 0.5)) if len(ood) else None,
            "ood_median": float(np.median(ood)) if len(ood) else None,
            "ood_task_reward": float(task_reward[window][~inside[window]].mean()) if len(ood) else None,
            "in_distribution_states": int(inside[window].sum()),
            "in_distribution_median": float(np.median(distances[window][inside[window]]))
            if inside[window].any() else None,
            "in_distribution_task_reward": float(task_reward[window][inside[window]].mean())
            if inside[window].any() else None})
    return {"run": str(run), "task": header.task, "method": header.method, "transitions": len(distances),
            "windows": windows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished retraining run directories")
    print(json.dumps([spread(run) for run in parser.parse_args().runs], indent=2))


if __name__ == "__main__":
    main()
