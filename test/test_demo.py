"""`sero demo` (what `make demo` runs): the three nodes come up with the shipped checkpoint,
the flipped robot switches the policy to retraining by itself, and everything stops cleanly."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from sero_ros.resources import shipped_checkpoint


def test_demo_flips_the_robot_and_the_policy_starts_retraining(tmp_path: Path, ros) -> None:
    assert shipped_checkpoint("half_cheetah").is_file()
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros.domain_id))
    result = subprocess.run([sys.executable, "-m", "sero_ros.cli", "demo", "--duration", "15",
                             "--push-after", "3", "--out", str(tmp_path)],
                            env=env, capture_output=True, text=True, timeout=180)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "flipping the robot: pushed" in output, output
    # The switch comes from the policy's own d^u after the push, not from a spike before it.
    switches = [line for line in output.splitlines() if line.strip().startswith("mode ->")]
    assert switches[-1].strip().startswith("mode -> retraining"), output
    assert "nodes stopped (all cleanly)" in output, output
    assert "still retraining after" in output and "--recovered" in output, output   # what to try next
    assert "Traceback" not in output
    assert (tmp_path / "policy.safetensors").is_file()
    for node in ("sim_bridge", "ood_monitor_node", "policy_node"):
        assert (tmp_path / f"{node}.log").is_file()


def test_recovered_demo_turns_the_flipped_robot_over_without_learning(tmp_path: Path, ros) -> None:
    """--recovered: the shipped retrained policy, retraining off. Flipped at once, it gets up
    and runs: its first (1000-step, task-mode) episode scores like running, not like lying
    upside down (the trained policy scores about 0 there)."""
    assert shipped_checkpoint("half_cheetah", retrained=True).is_file()
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros.domain_id))
    result = subprocess.run([sys.executable, "-m", "sero_ros.cli", "demo", "--recovered", "--duration", "20",
                             "--push-after", "0", "--out", str(tmp_path)],
                            env=env, capture_output=True, text=True, timeout=180)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "half_cheetah_retrained.safetensors" in output and "flipping the robot: pushed" in output, output
    assert not any(line.strip().startswith("mode -> retraining") for line in output.splitlines()), output
    log = (tmp_path / "policy_node.log").read_text()
    returns = [float(line.rsplit("return ", 1)[1]) for line in log.splitlines() if "episode 1 (task)" in line]
    assert returns and returns[0] > 3000.0, log[-2000:]
