"""Would Walker2d's low-d^u lying poses exist on the study's model? Its thigh range.

The study's Walker2d model limits both thighs to -30..0 degrees, where the stock gymnasium
model we use allows -150..0 (docs/RESULTS.md, "Departures from the study"). Per window of
a retraining run, from its replay buffer (every state it visited): the share of states with
a thigh below -30 degrees (a pose the study's model cannot take) and the median of each
thigh's angle, for the OOD states and for the in-distribution ones. For comparison, the
trained policy walking the Normal task (deterministic episodes, standard spawn noise).

    .venv/bin/python experiments/walker2d_thigh_range.py runs/walker2d-sero-seed1 ... \
        > docs/results/walker2d_thigh_range.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from sero_ros.core.agent import Agent
from sero_ros.core.checkpoint import load_checkpoint
from sero_ros.run_dir import RESUME_FILE
from sero_ros.tasks import get_task
from sim_bridge.envs import make_env

STUDY_THIGH_LOW_DEG = -30.0
WINDOWS = ((0, 50_000), (50_000, 100_000), (100_000, 200_000))
SPEC = get_task("walker2d").spec
# The observation is qpos without x, then qvel: joint i of qpos is observation i - 1.
THIGHS = {name: SPEC.joint_names.index(name) - 1 for name in ("thigh_joint", "thigh_left_joint")}


def thigh_summary(obs: np.ndarray) -> dict:
    degrees = {name: np.degrees(obs[:, index]) for name, index in THIGHS.items()}
    outside = np.logical_or.reduce([angle < STUDY_THIGH_LOW_DEG for angle in degrees.values()])
    return {"states": len(obs),
            "share_with_a_thigh_below_-30_deg": round(float(outside.mean()), 4) if len(obs) else None,
            **{f"{name}_median_deg": round(float(np.median(angle)), 1) if len(obs) else None
               for name, angle in degrees.items()}}


def run_windows(run: Path) -> dict:
    header, tensors = load_checkpoint(run / RESUME_FILE)
    obs = tensors["replay.obs"].numpy()
    inside = tensors["replay.in_distribution"].numpy() > 0.5
    if len(obs) < header.extra.get("run_step", 0):
        raise SystemExit(f"{run}: the replay buffer no longer holds every step of the run")
    windows = []
    for start, end in (window for window in WINDOWS if window[0] < len(obs)):
        window = slice(start, min(end, len(obs)))
        windows.append({"steps": f"{start}-{min(end, len(obs))}",
                        "ood": thigh_summary(obs[window][~inside[window]]),
                        "in_distribution": thigh_summary(obs[window][inside[window]])})
    return {"run": str(run), "method": header.method, "windows": windows}


def normal_walking(checkpoint: Path, episodes: int) -> dict:
    agent, _ = Agent.load(checkpoint, "walker2d", SPEC.obs_size, SPEC.action_size, learning=False)
    env = make_env("walker2d", "normal")
    torch.manual_seed(0)
    visited = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        done = False
        while not done:
            visited.append(obs)
            obs, _, terminated, truncated, _ = env.step(agent.act(obs, deterministic=True))
            done = terminated or truncated
    return {"checkpoint": str(checkpoint), "episodes": episodes, **thigh_summary(np.array(visited))}


def model_thigh_ranges() -> dict[str, list[float]]:
    """Each thigh's range in the model we simulate (the stock one)."""
    model = make_env("walker2d", "normal").sim.model
    return {name: np.degrees(model.joint(name).range).round(1).tolist() for name in THIGHS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="Walker2d retraining run directories")
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/walker2d.safetensors"),
                        help="the trained policy, walked on the Normal task (default: the shipped one)")
    parser.add_argument("--episodes", type=int, default=5, help="Normal episodes (default 5)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(json.dumps({"study_thigh_range_deg": [STUDY_THIGH_LOW_DEG, 0.0],
                      "model_thigh_ranges_deg": model_thigh_ranges(),
                      "normal_walking": normal_walking(args.checkpoint, args.episodes),
                      "runs": [run_windows(run) for run in args.runs]}, indent=2))


if __name__ == "__main__":
    main()
