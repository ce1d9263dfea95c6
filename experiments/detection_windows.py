"""Do longer averaging windows let a lower threshold notice falls without false switches?

`sero calibrate`'s grid averages d^u over at most 16 states. A fallen Hopper's d^u sits near
0.2, inside the tail of Normal running's per-state d^u, and the rule chosen for falls first
(0.25 over 8 states) switched falsely 3 times in the held-out hour. A fall lasts seconds,
while Normal running's high d^u comes in short bursts, so a longer average could part them;
a push (d^u 1 at once) still crosses a threshold T averaged over W states after T * W states.
This records the calibration's two recordings once (the one the rule is chosen on and the
held-out one, seeds as `sero calibrate`), caches them under runs/detection/, and measures the
grid with longer windows on both.

    .venv/bin/python experiments/detection_windows.py --task hopper --json docs/results/detection/hopper_windows.json
"""
from __future__ import annotations

import argparse
import itertools
import json
import pickle
import sys
from pathlib import Path

import numpy as np
import torch
from numpy.lib.stride_tricks import sliding_window_view

from sero_ros.core.agent import Agent
from sero_ros.core.detection import DetectionSettings
from sero_ros.resources import shipped_checkpoint
from sero_ros.tasks import TASK_NAMES, get_task
from sero_ros.tools.calibrate import (GRID, HYSTERESIS, Recording, meets_targets, measure, record,
                                      smoothed_distances)
from sero_ros.tools.demo import cpu_model

SMOOTHING = GRID["smoothing_states"] + (32, 64, 128)
CACHE = Path("runs/detection")


def recording(agent: Agent, task_name: str, seed: int, hours: float, pushes: int, falls: int) -> Recording:
    """The recording `sero calibrate` makes with this seed, from the cache when there."""
    path = CACHE / f"{task_name}-seed{seed}-{hours:g}h-{pushes}p-{falls}f.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    made = record(agent, task_name, hours, pushes, seed, progress=True, falls=falls)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(made))
    return made


def peak_over_threshold(settings: DetectionSettings, recording: Recording) -> float:
    """The highest level Normal running's smoothed d^u held for ``confirm_states`` states in a
    row, over the threshold: how near the rule came to a false switch (1 or more: it switched)."""
    peak = 0.0
    for distances in recording.normal:
        smoothed = smoothed_distances(distances, settings.smoothing_states)
        if len(smoothed) >= settings.confirm_states:
            peak = max(peak, float(sliding_window_view(smoothed, settings.confirm_states).min(axis=1).max()))
    return peak / settings.threshold


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True, choices=TASK_NAMES)
    parser.add_argument("--hours", type=float, default=1.0)
    parser.add_argument("--pushes", type=int, default=50)
    parser.add_argument("--falls", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)   # one core, as `sero calibrate`
    task = get_task(args.task)
    checkpoint = shipped_checkpoint(args.task)
    agent, header = Agent.load(checkpoint, args.task, task.spec.obs_size, task.spec.action_size)
    selection = recording(agent, args.task, args.seed, args.hours, args.pushes, args.falls)
    held_out = recording(agent, args.task, args.seed + 100_000, args.hours, args.pushes, args.falls)
    rules = []
    for threshold, confirm, smoothing in itertools.product(GRID["threshold"], GRID["confirm_states"], SMOOTHING):
        settings = DetectionSettings(threshold, confirm, smoothing, min(HYSTERESIS, threshold))
        chosen_on = measure(settings, selection)
        if not meets_targets(chosen_on):
            continue
        measured = measure(settings, held_out)
        rules.append({"settings": settings.as_dict(), "selection": chosen_on, "held_out": measured,
                      "held_out_targets_met": meets_targets(measured),
                      "normal_peak_over_threshold": {"selection": peak_over_threshold(settings, selection),
                                                     "held_out": peak_over_threshold(settings, held_out)}})
    rules.sort(key=lambda rule: (-rule["selection"]["falls_detected"], -rule["settings"]["threshold"]))
    for rule in rules[:25]:
        s, chosen_on, measured = rule["settings"], rule["selection"], rule["held_out"]
        print(f"{s['threshold']:.2f}/{s['confirm_states']}/{s['smoothing_states']}: selection falls "
              f"{chosen_on['falls_detected']}/{chosen_on['falls']}; held-out: {measured['false_switches']} false, "
              f"{measured['pushes_detected']}/{measured['pushes']} pushes, median "
              f"{measured['detection_delay_median_s']:.3f} s, falls {measured['falls_detected']}/{measured['falls']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        epsilon = task.spec.own_criterion_epsilon
        fallen = np.concatenate([selection.fallen, held_out.fallen])
        head = json.dumps({
            "cpu": cpu_model(), "command": " ".join(sys.argv), "task": args.task, "checkpoint": checkpoint.name,
            "training_steps": header.training_steps, "smoothing_states": list(SMOOTHING),
            "normal_hours": {"selection": selection.normal_hours, "held_out": held_out.normal_hours},
            "own_criterion_epsilon": epsilon, "fallen_distance_median": float(np.median(fallen)),
            "fallen_share_below_epsilon": float(np.mean(fallen < epsilon))}, indent=1)
        # one rule a line: hundreds of them
        lines = ",\n  ".join(json.dumps(rule, separators=(",", ":")) for rule in rules)
        args.json.write_text(f'{head[:-2]},\n "rules_meeting_targets_on_selection": [\n  {lines}\n ]\n}}\n')


if __name__ == "__main__":
    main()
