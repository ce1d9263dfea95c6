"""Files shipped with the package: trained checkpoints and per-robot parameter files.

Found in the source tree first (a clone, an editable install), then in the installed
share directory of a colcon workspace (``share/sero_ros/...`` via the ament index).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

_SOURCE_ROOT = Path(__file__).resolve().parent.parent

NODE_MODULES: dict[str, str] = {
    "sim_bridge": "sim_bridge.sim_bridge_node",
    "ood_monitor_node": "sero_ros.nodes.ood_monitor_node",
    "learner_node": "sero_ros.nodes.learner_node",
    "policy_node": "sero_ros.nodes.policy_node",
}
"""Every node process a tool starts, in start order: node name -> module run with ``python -m``.
learner_node (only with policy_node's ``learner: remote``) comes up before the policy it serves."""

LEARNER_PLACES = ("local", "remote")
"""Where policy_node's learner runs (its ``learner`` parameter): its own thread or learner_node."""

STACK_NODES: tuple[tuple[str, str], ...] = tuple(
    (name, module) for name, module in NODE_MODULES.items() if name != "learner_node")
"""The stack's three node processes in start order: (node name, module)."""

MAX_ROS_DOMAIN_ID = 232
"""The highest ROS_DOMAIN_ID whose ports the DDS default port mapping (7400 + 250 * id + ...) keeps
below 65536 (ROS 2's documented limit)."""


def parameter_arguments(parameters: dict[str, object]) -> list[str]:
    """``--ros-args`` overrides ``-p name:=value`` of ``parameters``, each value written as
    YAML reads it back: booleans lower case, an empty string as ``''`` (a bare ``name:=``
    does not parse)."""
    arguments = []
    for name, value in parameters.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        arguments += ["-p", f"{name}:={text or repr('')}"]
    return arguments


def _shipped(folder: str, filename: str) -> Path:
    here = _SOURCE_ROOT / folder / filename
    if here.exists():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("sero_ros")) / folder / filename
    except (ImportError, LookupError, OSError):  # OSError: AMENT_PREFIX_PATH unset (pip install)
        pass
    installed = Path(sys.prefix) / "share" / "sero_ros" / folder / filename   # a plain `pip install .`
    return installed if installed.exists() else here  # else the caller's error names the source path


def shipped_checkpoint(task: str, retrained: bool = False) -> Path:
    """The trained policy shipped for ``task``, or its version retrained on the OOD task."""
    return _shipped("checkpoints", f"{task}{'_retrained' if retrained else ''}.safetensors")


def checkpoint_or_shipped(given: str | os.PathLike | None, task: str) -> Path:
    """The checkpoint ``given`` (an option, a node's parameter), or the one shipped for ``task``
    when none is (None or empty: a node's parameter defaults to '')."""
    return Path(given) if given else shipped_checkpoint(task)


def params_file(task: str) -> Path:
    """The ROS parameter file of ``task`` (``params/<task>.yaml``)."""
    return _shipped("params", f"{task}.yaml")


def shown_path(path: Path) -> str:
    """``path`` relative to the working directory when it lies below it: what a result file
    records, so that it names no directory of the machine that made it."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
