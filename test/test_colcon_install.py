"""The package builds in a ROS 2 workspace with colcon and runs the way `ros2 run` finds it.

`ros2 run PKG EXE` looks up PKG's prefix in the ament index (AMENT_PREFIX_PATH) and runs
<prefix>/lib/PKG/EXE; this test does the same with ament_index_python.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
EXECUTABLES = ("policy_node", "ood_monitor_node", "learner_node", "sim_bridge_node", "sero")


def _copy_package(destination: Path) -> None:
    """The package's tracked-looking files only (no venv, runs, caches)."""
    ignore = shutil.ignore_patterns(".venv", ".git", "runs", "build", "install", "log", "__pycache__",
                                    "*.egg-info", ".pytest_cache", "test")
    shutil.copytree(REPO, destination, ignore=ignore)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ws")
    _copy_package(root / "src" / "sero_ros")
    colcon = [sys.executable, "-m", "colcon"]
    result = subprocess.run([*colcon, "build", "--base-paths", "src"], cwd=root,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"colcon build failed:\n{result.stdout}\n{result.stderr}"
    return root


def test_install_layout(workspace: Path) -> None:
    prefix = workspace / "install" / "sero_ros"
    for name in EXECUTABLES:
        executable = prefix / "lib" / "sero_ros" / name
        assert executable.is_file() and os.access(executable, os.X_OK), f"missing {executable}"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "sero_ros").is_file()
    assert (prefix / "share" / "sero_ros" / "package.xml").is_file()
    for robot in ("half_cheetah", "hopper", "walker2d", "ant"):
        assert (prefix / "share" / "sero_ros" / "params" / f"{robot}.yaml").is_file()
    assert (prefix / "share" / "sero_ros" / "launch" / "sero.launch.py").is_file()   # for `ros2 launch sero_ros`


def test_installed_executable_runs_like_ros2_run(workspace: Path, ros) -> None:
    from ament_index_python.packages import get_package_prefix
    from sensor_msgs.msg import JointState

    install = workspace / "install" / "sero_ros"
    env = dict(os.environ, AMENT_PREFIX_PATH=str(install), ROS_DOMAIN_ID=str(ros.domain_id))
    site_packages = next(install.glob("lib/python3*/site-packages"))
    env["PYTHONPATH"] = os.pathsep.join([str(site_packages), env.get("PYTHONPATH", "")])
    # Resolve the executable through the ament index, exactly as `ros2 run` does.
    os.environ["AMENT_PREFIX_PATH"], saved = str(install), os.environ.get("AMENT_PREFIX_PATH")
    try:
        executable = Path(get_package_prefix("sero_ros")) / "lib" / "sero_ros" / "sim_bridge_node"
    finally:
        if saved is None:
            del os.environ["AMENT_PREFIX_PATH"]
        else:
            os.environ["AMENT_PREFIX_PATH"] = saved
    assert executable.parent.parent.parent == install
    # The installed copy must be the one that runs, not the source tree.
    process = subprocess.Popen([str(executable), "--ros-args", "-p", "task:=hopper"], env=env,
                               cwd=workspace, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        states = ros.inbox(JointState, "/joint_states")
        state = states.wait(timeout=20.0)
        assert "rooty" in state.name
    finally:
        process.send_signal(signal.SIGINT)
        try:
            output, _ = process.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            output, _ = process.communicate()
    assert process.returncode == 0, output
    assert "Traceback" not in output, output
