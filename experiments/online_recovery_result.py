"""The committed record of one `sero demo --until-recovered` run: its summary, measured again
from the run's episodes.csv with the current `sero_ros.tools.demo.measure_recovery` (so runs of
older code report the same milestones), beside the offline run of the same settings.

    .venv/bin/python experiments/online_recovery_result.py RUN_DIR OUT_JSON [--offline PROGRESS_CSV]
    .venv/bin/python experiments/online_recovery_result.py --offline PROGRESS_CSV --only-offline OUT_JSON

Writes OUT_JSON (docs/results/online_recovery_<robot>[_<variant>].json), copies the episode
log next to it (docs/results/online/<name>_episodes.csv) and, with --offline, the offline
run's progress CSV (docs/results/online/<offline run>.csv, named after the offline run's
directory and shared by every online run compared with it), which `sero report` reads; draws
docs/media/<name>_episodes.png (returns per episode, the flip, the first switch back to task).
An older summary lacks the flip's stamp and wall time: the stamp comes from the demo's log
line ("... at sim time X s"), the wall time from the detection it timed. --only-offline adds
(or brings up to date) the offline run of a committed OUT_JSON whose run directory is gone.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
from dataclasses import asdict
from pathlib import Path

from sero_ros.tools.demo import Push, Resume, measure_recovery, plot_episodes, stitched, summary_dict
from sero_ros.runtime.episode_log import read_episode_log
from sero_ros.tasks import get_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, nargs="?")
    parser.add_argument("out", type=Path, nargs="?")
    parser.add_argument("--offline", type=Path, default=None)
    parser.add_argument("--only-offline", type=Path, default=None, metavar="OUT_JSON")
    args = parser.parse_args()
    if args.only_offline is not None:
        if args.offline is None or args.run is not None:
            parser.error("--only-offline OUT_JSON takes --offline PROGRESS_CSV and no RUN_DIR")
        summary = json.loads(args.only_offline.read_text())
        attach_offline(summary, args.offline, args.only_offline.parent)
        args.only_offline.write_text(json.dumps(summary, indent=2) + "\n")
        print(json.dumps(summary))
        return
    if args.run is None or args.out is None:
        parser.error("RUN_DIR and OUT_JSON are required")
    old = json.loads((args.run / "summary.json").read_text())
    dt = get_task(old["task"]).spec.dt
    resumes = [Resume(**r) for r in old.get("resumes", [])]   # a run continued with --resume
    records = stitched(read_episode_log(args.run / "episodes.csv"), resumes, dt)
    stamp = old.get("push_stamp_s")
    if stamp is None:
        log = Path(f"{args.run}.log").read_text()
        stamp = float(re.search(r"at sim time ([0-9.]+) s", log).group(1))
    wall = old.get("push_wall_time")
    if wall is None:   # the detection the old summary timed: its row's wall time minus its seconds
        seconds = measure_recovery(records, Push(stamp, 0.0), dt, old["normal_return"])
        detected = next(r for r in records if r.end == "switched" and r.stamp_s >= stamp
                        and r.total_steps - seconds.push_total_steps == old["steps_to_detect"])
        wall = detected.wall_time - old["wall_s_to_detect"]
    recovery = measure_recovery(records, Push(stamp, wall), dt, old["normal_return"])
    summary = summary_dict(recovery, old["task"], old["wall_s"], old["settings"])
    outcome = old["outcome"]
    if outcome == "recovered" and not recovery.recovered:
        # measured again with a stricter criterion than the code that ran it
        outcome = "stopped at a recovery the current criterion does not accept"
    elif recovery.recovered and outcome != "recovered":
        summary["outcome_of_the_run"] = outcome   # its log shows a recovery it ran past
        outcome = "recovered"
    summary.update(outcome=outcome, push_stamp_s=stamp, push_wall_time=round(wall, 3),
                   checkpoint=old["checkpoint"], flips_again=old.get("flips_again", 0))
    if resumes:
        summary["resumes"] = [asdict(resume) for resume in resumes]
    results = args.out.parent
    (results / "online").mkdir(parents=True, exist_ok=True)
    name = args.out.stem
    shutil.copyfile(args.run / "episodes.csv", results / "online" / f"{name}_episodes.csv")
    if args.offline is not None:
        attach_offline(summary, args.offline, results)
    args.out.write_text(json.dumps(summary, indent=2) + "\n")
    plot_episodes(records, recovery, results.parent / "media" / f"{name}_episodes.png")
    print(json.dumps(summary))


def attach_offline(summary: dict, progress_csv: Path, results: Path) -> None:
    """Copy the offline run's progress CSV to ``results``/online/<its run directory>.csv and name it
    in ``summary``."""
    if not progress_csv.is_file():
        raise SystemExit(f"online_recovery_result: offline run {progress_csv} does not exist")
    offline = f"online/{progress_csv.resolve().parent.name}.csv"
    (results / "online").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(progress_csv, results / offline)
    summary["offline_run"] = offline


if __name__ == "__main__":
    main()
