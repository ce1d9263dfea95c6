"""launch/sero.launch.py without the launch packages (not on PyPI): read as source, it names
only executables this package installs and params files that exist for every robot, and
declares the documented arguments. (colcon installs it: test_colcon_install.)"""
from __future__ import annotations

import ast
import re
from pathlib import Path

from sero_ros.tasks import TASK_NAMES

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "launch" / "sero.launch.py"


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [node for node in ast.walk(tree) if isinstance(node, ast.Call)
            and getattr(node.func, "id", getattr(node.func, "attr", None)) == name]


def _keyword(call: ast.Call, name: str):
    return next((ast.literal_eval(k.value) for k in call.keywords if k.arg == name), None)


def test_the_launch_file_starts_the_installed_executables() -> None:
    tree = ast.parse(LAUNCH.read_text())
    scripts = set(re.findall(r'"(\w+) = [\w.]+:main"', (ROOT / "setup.py").read_text()))
    nodes = _calls(tree, "Node")
    assert {_keyword(node, "executable") for node in nodes} == {"sim_bridge_node", "ood_monitor_node", "policy_node",
                                                                 "learner_node"}
    assert {_keyword(node, "package") for node in nodes} == {"sero_ros"}
    assert {_keyword(node, "executable") for node in nodes} <= scripts


def test_the_launch_file_declares_the_documented_arguments() -> None:
    tree = ast.parse(LAUNCH.read_text())
    arguments = {ast.literal_eval(call.args[0]): _keyword(call, "default_value")
                 for call in _calls(tree, "DeclareLaunchArgument")}
    assert arguments == {"robot": "half_cheetah", "checkpoint": "", "namespace": "", "lockstep": "true",
                         "retraining_enabled": "true", "learner": "local", "start_learner": "true"}
    assert arguments["robot"] in TASK_NAMES


def test_the_params_file_it_joins_exists_for_every_robot() -> None:
    source = LAUNCH.read_text()
    assert 'params = [FindPackageShare("sero_ros"), "/params/", robot, ".yaml"]' in source
    for task in TASK_NAMES:
        assert (ROOT / "params" / f"{task}.yaml").is_file()
    assert 'glob("launch/*.launch.py")' in (ROOT / "setup.py").read_text()   # installed to share/sero_ros/launch


def test_every_node_takes_the_clock_of_its_namespace() -> None:
    """The remapping the launch file gives each node, applied by rcl to a node in a namespace:
    sim time's /clock is that namespace's simulator clock; at the root it stays /clock."""
    import rclpy
    from rclpy.context import Context

    tree = ast.parse(LAUNCH.read_text())
    assignment = next(node for node in ast.walk(tree) if isinstance(node, ast.Assign)
                      and getattr(node.targets[0], "id", None) == "clock")
    rules = ast.literal_eval(assignment.value)
    nodes = _calls(tree, "Node")
    assert all(getattr(_keyword_node(node, "remappings"), "id", None) == "clock" for node in nodes)
    arguments = ["--ros-args", *(part for old, new in rules for part in ("-r", f"{old}:={new}"))]
    for namespace, expected in (("/robot1", "/robot1/clock"), ("/", "/clock")):
        context = Context()
        rclpy.init(args=arguments, context=context)
        try:
            node = rclpy.create_node("probe", namespace=namespace, context=context)
            assert node.resolve_topic_name("/clock") == expected
            assert node.resolve_topic_name("clock") == expected   # what the simulator publishes
            node.destroy_node()
        finally:
            rclpy.shutdown(context=context)


def _keyword_node(call: ast.Call, name: str) -> ast.AST | None:
    return next((k.value for k in call.keywords if k.arg == name), None)
