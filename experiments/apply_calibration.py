"""Write the decision rule chosen by `sero calibrate` (docs/results/calibrate_<robot>.json)
into params/<robot>.yaml, for both nodes, keeping the file's comments.

    .venv/bin/python experiments/apply_calibration.py hopper walker2d
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from sero_ros.nodes.parameters import DETECTION_FIELDS

ROOT = Path(__file__).resolve().parent.parent


def apply(task: str) -> None:
    settings = json.loads((ROOT / "docs" / "results" / f"calibrate_{task}.json").read_text())["settings"]
    path = ROOT / "params" / f"{task}.yaml"
    text = path.read_text()
    for key, field in DETECTION_FIELDS.items():
        value = settings[field]
        shown = f"{value:g}" if isinstance(value, float) else str(value)
        text, count = re.subn(rf"(\n    {key}: )[0-9.]+", lambda m: m.group(1) + shown, text)
        assert count == 2, f"{path}: {key} should appear for both nodes, found {count}"
    text = text.replace("# decision rule: smoothed d^u above it ... (run-time; sero calibrate)",
                        f"# decision rule (sero calibrate, docs/results/calibrate_{task}.json): smoothed d^u above it ...")
    path.write_text(text)
    print(f"{path}: {settings}")


if __name__ == "__main__":
    for name in sys.argv[1:]:
        apply(name)
