"""Helpers of the policy_node / ood_monitor_node tests: a quickly trained checkpoint, shared by
every test module of a session, and parameter / diagnostics access over rclpy."""
from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import Any

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, SetParametersResult
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters
from rclpy.parameter import Parameter

from ros_helpers import Inbox, RosClient
from sero_ros.nodes.ros_conversions import diagnostic_values

TINY_STEPS = 1500
TINY_RANDOM_STEPS = 300
"""Training steps of the test checkpoint: 300 random (no update), 1200 learned (about 20 s on
1 CPU). Measured on HalfCheetah with batch 64, 300 steps of its deterministic policy: d^u of
Normal states mean 0.02 (max 0.19), of the flipped OOD states mean 0.92 (93 % above 0.4), of
a state spinning at 40 rad/s 1.0: enough contrast for the threshold tests, though the
policy itself has barely learned to run. (1000 random steps of 1500 gave OOD states 0.23.)"""


def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory, task: str = "half_cheetah") -> Path:
    """final.safetensors of a ``TINY_STEPS`` training run, trained once per test session
    (under pytest-xdist once for all workers: their base directories share a parent)."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / f"tiny-checkpoint-{task}"
    root.mkdir(parents=True, exist_ok=True)
    final = root / "final.safetensors"
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not final.exists():
            import torch

            from sero_ros.offline import RunOptions, train

            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                train(RunOptions(task=task, steps=TINY_STEPS, random_steps=TINY_RANDOM_STEPS, out_dir=root,
                                 eval_every=TINY_STEPS, eval_episodes=1, batch_size=64, progress=False))
            finally:
                torch.set_num_threads(threads)
    return final


def set_parameter(ros: RosClient, node: str, name: str, value: Any) -> SetParametersResult:
    """``ros2 param set`` over the node's parameter service."""
    request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    return ros.call(SetParameters, f"/{node}/set_parameters", request).results[0]


def get_parameter(ros: RosClient, node: str, name: str) -> Any:
    response = ros.call(GetParameters, f"/{node}/get_parameters", GetParameters.Request(names=[name]))
    return Parameter.from_parameter_msg(ParameterMsg(name=name, value=response.values[0])).value


def wait_diagnostics(inbox: Inbox[DiagnosticArray], node: str, predicate=lambda values, status: True,
                     timeout: float = 20.0, after: int = 0) -> dict[str, str]:
    """The values of the first /diagnostics status of ``node`` that satisfies ``predicate``;
    TimeoutError naming the last messages ``node`` did send."""
    found: list[dict[str, str]] = []
    messages: list[str] = []

    def match(msg: DiagnosticArray) -> bool:
        for status in msg.status:
            if status.name.startswith(f"{node}:"):
                values = diagnostic_values(status)
                values["_level"] = str(status.level[0] if isinstance(status.level, bytes) else status.level)
                values["_message"] = status.message
                messages.append(status.message)
                if predicate(values, status):
                    found.append(values)
                    return True
        return False

    try:
        inbox.wait(match, timeout=timeout, after=after)
    except TimeoutError as error:
        raise TimeoutError(f"{error}; {node}'s last messages: {messages[-5:]}") from None
    return found[-1]


def wait_settled(inbox: Inbox[DiagnosticArray], node: str, keys: tuple[str, ...] = ("online_updates",),
                 period_s: float = 0.2, quiet_s: float = 1.0, predicate=lambda values: True,
                 timeout: float = 30.0) -> dict[str, str]:
    """The values of ``node``'s first report from now on that ends a run of reports, ``quiet_s``
    of them (at the node's ``period_s``), that satisfy ``predicate`` and agree on ``keys``:
    e.g. learning has stopped once the update in flight (on a loaded machine, seconds) is
    done. Two reports 0.25 s apart were not enough (CI saw an update land after them)."""
    count = round(quiet_s / period_s) + 1
    run: list[tuple[str, ...]] = []

    def settled(values: dict[str, str], _) -> bool:
        if not predicate(values):
            run.clear()
            return False
        run.append(tuple(values[key] for key in keys))
        return len(run) >= count and len(set(run[-count:])) == 1

    return wait_diagnostics(inbox, node, settled, timeout=timeout, after=len(inbox))


def untrained_checkpoint(path: Path, task: str) -> Path:
    """A checkpoint of freshly initialised networks with a made-up sigma_max: for tests of
    the plumbing (message pairing, command sizes), not of d^u's meaning."""
    import torch

    from sero_ros.core.agent import Agent
    from sero_ros.offline import agent_spec_for
    from sero_ros.core.methods import method_config
    from sim_bridge.envs import make_env

    torch.manual_seed(0)
    spec = agent_spec_for(task, make_env(task, "normal"))
    agent = Agent(spec, method_config("sac", 0.0, 0.0), sigma_max=torch.full((spec.hidden_size,), 1e-2))
    return agent.save(path, "sac")


README = Path(__file__).resolve().parent.parent / "README.md"
ROS_OWN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
"""Parameters rclpy declares on every node by itself."""


def readme_parameters(node: str) -> set[str]:
    """The parameter names in the README's table under the line "Parameters of `<node>`"."""
    lines = README.read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"Parameters of `{node}`"))
    names: list[str] = []
    for line in lines[start + 1:]:
        if line.startswith("| `"):
            names.append(line.split("`")[1])
        elif names and not line.startswith("|"):
            break
    return set(names)


YAML_PARAMETER_TYPE = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
                       float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}
"""The ROS parameter type a YAML value of each Python type loads as."""


def declared_parameter_types(ros: RosClient, node: str) -> dict[str, int]:
    """Every parameter the running ``node`` declares, with its declared ParameterType."""
    names = ros.call(ListParameters, f"/{node}/list_parameters", ListParameters.Request()).result.names
    described = ros.call(DescribeParameters, f"/{node}/describe_parameters",
                         DescribeParameters.Request(names=names)).descriptors
    return {descriptor.name: descriptor.type for descriptor in described}
