"""The first check of the retraining start: HopperOOD from the shipped 300k policy with the
study's start (fresh learner, 10k random steps: runs/check/, experiments/protocol.yaml)
beside the committed runs that kept the trained learner (docs/results/hopper_300k/retrain_hopper_*,
with that policy's eval JSON).

Copies each check run's progress.csv to docs/results/protocol_check/, draws
docs/media/protocol_check_hopper.png (return, alpha, critic loss, Q at the spawn) and prints
the Markdown table of docs/RESULTS.md ("The retraining start").

    .venv/bin/python experiments/protocol_check.py
"""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"
METHODS = ("sero", "sac-zero")
STARTS = {"fresh (the study's)": RESULTS / "protocol_check" / "hopper_{method}_fresh_seed0.csv",
          "kept (before the fix)": RESULTS / "hopper_300k" / "retrain_hopper_{method}_seed0.csv"}


def rows(path: Path) -> list[dict]:
    """The rows of a progress CSV, one per step: the last logged (a resumed run may have
    logged a step twice, once in the part that was cut off)."""
    with path.open(newline="") as file:
        by_step = {int(row["step"]): row for row in csv.DictReader(file) if row.get("wall_s")}
    return [by_step[step] for step in sorted(by_step)]


def number(row: dict, key: str) -> float:
    try:
        return float(row.get(key) or "nan")
    except ValueError:
        return float("nan")


def main() -> None:
    (RESULTS / "protocol_check").mkdir(exist_ok=True)
    for method in METHODS:
        run = ROOT / "runs" / "check" / f"hopper-{method}-seed0" / "progress.csv"
        if run.exists():
            shutil.copyfile(run, str(STARTS["fresh (the study's)"]).format(method=method))
    normal = json.loads((RESULTS / "hopper_300k" / "eval_hopper.json").read_text())["normal"]["mean"]
    figure, axes = plt.subplots(2, 2, figsize=(11, 7))
    table = ["| method | start | steps so far | first eval > 10 % of Normal | first eval >= 90 % of Normal | "
             "best return | last return | alpha at 50k / last | critic loss median, 20-60k | Q at the spawn, last |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for method, style in zip(METHODS, ("-", "--")):
        for (start, pattern), color in zip(STARTS.items(), ("tab:blue", "tab:red")):
            path = Path(str(pattern).format(method=method))
            if not path.exists():
                continue
            data = rows(path)
            steps = [int(r["step"]) for r in data]
            returns = [number(r, "eval_return_mean") for r in data]
            label = f"{method}, {start}"
            for ax, key in zip(axes.flat, ("eval_return_mean", "alpha", "critic_loss", "q_at_spawn")):
                values = [number(r, key) for r in data]
                if any(v == v for v in values):
                    ax.plot(steps, values, style, color=color, label=label)
            first = next((s for s, r in zip(steps, returns) if r > 0.1 * normal), None)
            reach = next((s for s, r in zip(steps, returns) if r >= 0.9 * normal), None)
            alpha_50k = next((number(r, "alpha") for r in data if int(r["step"]) == 50_000), float("nan"))
            losses = sorted(number(r, "critic_loss") for r in data if 20_000 <= int(r["step"]) <= 60_000)
            median_loss = losses[len(losses) // 2] if losses else float("nan")
            table.append(f"| {method} | {start} | {steps[-1] // 1000}k | {f'{first // 1000}k' if first else 'none'} | "
                         f"{f'{reach // 1000}k' if reach else 'none'} | "
                         f"{max(returns):.0f} | {returns[-1]:.0f} | {alpha_50k:.3f} / {number(data[-1], 'alpha'):.3f} | "
                         f"{median_loss:.3g} | {number(data[-1], 'q_at_spawn'):.1f} |")
    for ax, title in zip(axes.flat, ("evaluation return (OOD states score 0)", "alpha", "critic loss", "Q at the OOD spawn")):
        ax.set_title(title)
        ax.set_xlabel("retraining steps")
    axes.flat[2].set_yscale("log")
    axes.flat[0].axhline(0.9 * normal, color="grey", lw=0.8, ls=":")
    axes.flat[0].legend(fontsize=7)
    figure.suptitle("HopperOOD from the shipped 300k policy, seed 0: the study's start vs the kept learner")
    figure.tight_layout()
    figure.savefig(ROOT / "docs" / "media" / "protocol_check_hopper.png", dpi=80)
    print("\n".join(table))


if __name__ == "__main__":
    main()
