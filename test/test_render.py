"""`sero render` writes a GIF of a real offscreen MuJoCo episode."""
from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # read when mujoco is first imported

from pathlib import Path  # noqa: E402

import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from sero_ros.cli import main  # noqa: E402
from sero_ros.offline import RunOptions, train  # noqa: E402


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train")
    return train(RunOptions(task="half_cheetah", steps=300, out_dir=out, random_steps=300, eval_every=300,
                            eval_episodes=1, batch_size=64, progress=False), hidden_size=32)


def test_render_writes_the_episode(tmp_path: Path, checkpoint: Path, capsys) -> None:
    gif = tmp_path / "flipped.gif"
    assert main(["render", "--task", "half_cheetah", "--checkpoint", str(checkpoint), "--variant", "ood",
                 "--out", str(gif), "--steps", "10", "--every", "2"]) == 0
    frames = imageio.mimread(gif)
    assert len(frames) == 1 + 10 // 2
    assert frames[0].shape == (240, 320, 3)
    # The robot moves: consecutive frames differ.
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0
    assert "in-distribution at the end: False" in capsys.readouterr().out


@pytest.mark.parametrize("gl, reason", [("bogus", "RuntimeError: invalid value for environment variable MUJOCO_GL"),
                                        ("glfw", "(65550) b'X11: ")])
def test_render_without_offscreen_rendering_names_mujoco_gl(tmp_path: Path, gl: str, reason: str) -> None:
    """A bogus MUJOCO_GL, or glfw with no display: a clear error, no traceback, nothing written."""
    env = {**os.environ, "MUJOCO_GL": gl}
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    child = subprocess.run([sys.executable, "-m", "sero_ros.cli", "render", "--task", "hopper", "--out",
                            str(tmp_path / "r.gif"), "--steps", "2"], env=env, capture_output=True, text=True,
                           timeout=120)
    assert child.returncode == 2, child.stderr
    assert child.stderr.startswith(f"sero: error: offscreen rendering does not work with MUJOCO_GL='{gl}' ({reason}")
    assert "set MUJOCO_GL=egl (a GPU's or Mesa's EGL) or MUJOCO_GL=osmesa" in child.stderr
    assert "Traceback" not in child.stderr and not (tmp_path / "r.gif").exists()
