"""Walker2d on the study's model: both thighs limited to -30..0 degrees (stock: -150..0).

Our Walker2d's SeRO runs lie in poses with a thigh far below -30 degrees, poses the study's
model cannot take (docs/RESULTS.md, "Departures from the study"). This trains and retrains
that model with our code: the task is Walker2d's in every other respect, registered as
``walker2d_study`` (the way docs/DESIGN.md "Adding a robot" adds one), and its model is
gymnasium's walker2d.xml with the two thigh ranges changed, written under the run
directory's parent (generated, not a copy kept in the repository). A run resumes from its
resume file as ``sero train`` / ``sero retrain`` do.

    nohup nice -n 19 .venv/bin/python experiments/study_walker2d.py train --steps 1000000 \\
        >> runs/walker2d_study-train.log 2>&1 &
    .venv/bin/python experiments/study_walker2d.py retrain --method sero --seed 0
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import mujoco
import torch

from sero_ros import tasks
from sero_ros.core.methods import RETRAIN_METHODS
from sero_ros.offline import RunOptions, retrain, train
from sero_ros.run_dir import FINAL_FILE, run_dir_name
from sero_ros.tasks import Walker2d
from sim_bridge.simulation import model_path

NAME = "walker2d_study"
THIGH_RANGE_DEG = (-30.0, 0.0)
THIGHS = ("thigh_joint", "thigh_left_joint")


def write_study_model(directory: Path) -> Path:
    """gymnasium's walker2d.xml with the study's thigh ranges, as an MJCF file in ``directory``."""
    spec = mujoco.MjSpec.from_file(str(model_path(Walker2d.spec.model_file)))
    if not spec.compiler.degree:
        raise SystemExit("walker2d.xml no longer states its angles in degrees: check the ranges by hand")
    for name in THIGHS:
        spec.joint(name).range = THIGH_RANGE_DEG
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{NAME}.xml"
    path.write_text(spec.to_xml())
    return path


def register(model_file: Path) -> None:
    class Walker2dStudy(Walker2d):
        spec = dataclasses.replace(Walker2d.spec, name=NAME, env_prefix="Walker2dStudy", model_file=str(model_file))

    tasks._TASKS[NAME] = Walker2dStudy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("phase", choices=("train", "retrain"))
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--steps", type=int, help="environment steps (default: 1000000 to train, 200000 to retrain)")
    parser.add_argument("--method", choices=RETRAIN_METHODS, default="sero", help="retraining method (default sero)")
    parser.add_argument("--runs-dir", type=Path, default=Path("runs"), help="where the runs go (default runs)")
    parser.add_argument("--save-every", type=int, default=10_000, help="steps between resume files (default 10000)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    register(write_study_model(args.runs_dir / "models"))
    trained = args.runs_dir / run_dir_name(NAME, "sac", 0) / FINAL_FILE
    if args.phase == "train":
        out = args.runs_dir / run_dir_name(NAME, "sac", args.seed)
        train(RunOptions(task=NAME, steps=args.steps or 1_000_000, out_dir=out, seed=args.seed,
                         save_every=args.save_every, progress=False))
    else:
        if not trained.is_file():
            raise SystemExit(f"{trained} does not exist: train first")
        out = args.runs_dir / run_dir_name(NAME, args.method, args.seed)
        retrain(RunOptions(task=NAME, steps=args.steps or 200_000, out_dir=out, seed=args.seed,
                           save_every=args.save_every, progress=False), trained, args.method)
    print(f"{args.phase}: {out / FINAL_FILE}")


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt as stopped:   # offline.RunInterrupted: where it stopped, resume file written
        raise SystemExit(f"study_walker2d: {stopped or 'interrupted'}") from None
