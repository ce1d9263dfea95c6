"""A run directory of ``sero train`` / ``sero retrain``: its name, its files and what they say
of the run. torch-free (a checkpoint's header is read without it), so that what only looks
at runs (``sero sweep --dry-run``, ``sero report --collect``) does not load it.

A run directory holds ``progress.csv`` (one row per evaluation), TensorBoard event files,
``resume.safetensors`` (everything, replay buffer included, written periodically),
``final.safetensors`` (the policy, critic, learner state and sigma_max: small, shippable)
and ``run.lock``, which a running process holds so that no second one runs there.
"""
from __future__ import annotations

import csv
import re
from pathlib import Path

from sero_ros.core.checkpoint import CheckpointError, CheckpointHeader, read_header

RESUME_FILE = "resume.safetensors"
FINAL_FILE = "final.safetensors"
LOCK_FILE = "run.lock"
PROGRESS_FILE = "progress.csv"

RUN_DIR_NAME = re.compile(r"(?P<task>[a-z0-9_]+)-(?P<method>[a-z0-9-]+)-seed(?P<seed>\d+)")
"""The default name of a run directory (``run_dir_name``): task, method (``sac`` for training), seed."""


def run_dir_name(task: str, method: str, seed: int) -> str:
    """The default name of the directory of a run of ``method`` (``sac``: training) on ``task``."""
    return f"{task}-{method}-seed{seed}"


def parse_run_dir_name(name: str) -> tuple[str, str, int] | None:
    """The task, method and seed a directory's name says (``run_dir_name``), None for another name."""
    match = RUN_DIR_NAME.fullmatch(name)
    return (match["task"], match["method"], int(match["seed"])) if match else None


def progress_rows(path: Path) -> list[dict]:
    """The rows of a progress.csv ([] when there is none); a cut-off last line is left out."""
    if not path.exists():
        return []
    with path.open(newline="") as file:
        return [row for row in csv.DictReader(file) if row.get("step") and row.get("wall_s")]


def last_progress(out_dir: Path) -> dict | None:
    """The last row of a run directory's progress.csv (None before its first evaluation)."""
    rows = progress_rows(Path(out_dir) / PROGRESS_FILE)
    return rows[-1] if rows else None


def run_finished(out_dir: Path) -> bool:
    """Whether the run in ``out_dir`` ended: its final checkpoint is there and the run was not
    continued past it (asked for more steps, a run goes on from its resume file and logs
    beyond the final's step, and its next resume file holds more updates than the final)."""
    out_dir = Path(out_dir)
    final, resume = out_dir / FINAL_FILE, out_dir / RESUME_FILE
    if not final.is_file():
        return False
    try:
        header = read_header(final)
        if resume.is_file() and read_header(resume).updates > header.updates:
            return False
    except CheckpointError:
        return False
    row = last_progress(out_dir)
    final_step = header.extra.get("run_step")   # older finals do not record it
    return final_step is None or row is None or int(row["step"]) <= int(final_step)


def learner_start(keep_learner_state: bool) -> str:
    """How a retraining run's learner started, as its resume and final files record it."""
    return "kept" if keep_learner_state else "fresh"


def resume_settings(header: CheckpointHeader) -> dict[str, object]:
    """What a resume file's header says of its run; None where an older file does not record it."""
    return {"task": header.task, "method": header.method, "seed": header.extra.get("seed"),
            "replay capacity": header.extra.get("replay_capacity"),
            "random steps": header.extra.get("random_steps"),
            "learner start": header.extra.get("learner_start"),
            "batch size": header.learner_config.get("batch_size"),
            "UPC divergence": header.learner_config.get("divergence"),
            "bf16 matmuls": header.learner_config.get("bf16_matmuls", False),  # older files: all float32
            "hidden size": header.hidden_size, "dropout p": header.dropout_p, "MC samples": header.mc_samples}


def check_resume(resume: Path, header: CheckpointHeader, *, task: str, seed: int, replay_capacity: int,
                 random_steps: int, batch_size: int, bf16_matmuls: bool, method: str,
                 hidden_size: int | None = None, dropout_p: float | None = None, mc_samples: int | None = None,
                 divergence: str | None = None, keep_learner_state: bool = False) -> None:
    """Raise ``CheckpointError`` unless the run in ``resume`` (its ``header``) is the one these
    settings ask for: those of ``sero train`` (``method`` 'sac', with the network's sizes
    ``hidden_size``, ``dropout_p``, ``mc_samples``) or of ``sero retrain --method`` (with
    ``divergence`` and ``keep_learner_state``). The message names each setting that differs
    by the option that asks for it. The step count and how a run is watched (--save-every,
    --threads, ...) may change; what an older file does not record is not checked."""
    requested: dict[str, tuple[str, object]] = {
        "task": ("--task", task), "seed": ("--seed", seed), "replay capacity": ("--replay", replay_capacity),
        "random steps": ("--random-steps", random_steps), "batch size": ("--batch-size", batch_size),
        "bf16 matmuls": ("--bf16", bf16_matmuls)}
    if method == "sac":
        requested |= {"method": ("sero train", "sac"), "hidden size": ("--hidden", hidden_size),
                      "dropout p": ("--dropout", dropout_p), "MC samples": ("--mc-samples", mc_samples)}
    else:
        requested |= {"method": ("--method", method), "UPC divergence": ("--divergence", divergence),
                      "learner start": ("--keep-learner-state", learner_start(keep_learner_state))}
    stored = resume_settings(header)
    mismatches = [f"{what} {stored[what]!r} where {option} asks for {wanted!r}"
                  for what, (option, wanted) in requested.items()
                  if stored[what] is not None and stored[what] != wanted]
    if mismatches:
        raise CheckpointError(f"{resume} holds another run ({'; '.join(mismatches)}); "
                              "use a new --out, or the options the run was started with")
