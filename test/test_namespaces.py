"""Two stacks side by side on one ROS domain, each in its own namespace (relative names) on its
robot's shipped params file: each policy answers only its own simulator, and nothing reaches
the root namespace."""
from __future__ import annotations

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float64MultiArray, String

from sero_helpers import tiny_checkpoint, untrained_checkpoint, wait_diagnostics
from sero_ros.nodes.node_support import EVERY_STATE_QOS
from sero_ros.nodes.ros_conversions import LATCHED_QOS, answered_stamp, stamp_nanoseconds
from sero_ros.resources import parameter_arguments, params_file
from sero_ros.tasks import get_task

START_TIMEOUT = 60.0
ROBOTS = {"robot1": "half_cheetah", "robot2": "hopper"}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory)


def test_two_namespaced_stacks_on_one_domain_do_not_cross(ros_domain, launch, checkpoint, tmp_path) -> None:
    client = ros_domain()
    checkpoints = {"half_cheetah": checkpoint, "hopper": untrained_checkpoint(tmp_path / "hopper.safetensors", "hopper")}
    inboxes, processes = {}, []
    for robot, task in ROBOTS.items():
        inboxes[robot] = dict(
            states=client.inbox(JointState, f"/{robot}/joint_states", EVERY_STATE_QOS),
            commands=client.inbox(Float64MultiArray, f"/{robot}/effort_controller/commands", EVERY_STATE_QOS),
            distances=client.inbox(Float32, f"/{robot}/sero/uncertainty_distance", EVERY_STATE_QOS),
            mode=client.inbox(String, f"/{robot}/sero/mode", LATCHED_QOS))
        # Each stack on its robot's shipped params file, as a user runs one (the file names no
        # namespace): the task, and with it the robot, comes from the file alone.

        def ros_arguments(**params) -> tuple[str, ...]:
            return ("-r", f"__ns:=/{robot}", "--params-file", str(params_file(task)), *parameter_arguments(params))
        processes += [
            launch("sim_bridge.sim_bridge_node", ros=client, ros_arguments=ros_arguments()),
            launch("sero_ros.nodes.ood_monitor_node", ros=client, ros_arguments=ros_arguments(
                checkpoint=str(checkpoints[task]))),
            launch("sero_ros.nodes.policy_node", ros=client, ros_arguments=ros_arguments(
                checkpoint=str(checkpoints[task]), save_on_shutdown=False, diagnostics_period_s=0.25,
                retraining_enabled=False))]
    root_states = client.inbox(JointState, "/joint_states", EVERY_STATE_QOS)
    root_commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 200)
    try:
        for robot in ROBOTS:
            inboxes[robot]["commands"].wait(after=100, timeout=START_TIMEOUT)
            inboxes[robot]["distances"].wait(timeout=START_TIMEOUT)
    except TimeoutError:
        raise TimeoutError("\n".join(f"--- {p.module}\n{p.output()}" for p in processes)) from None
    for robot, task in ROBOTS.items():
        size = get_task(task).spec.action_size
        commands = inboxes[robot]["commands"].messages
        assert {len(msg.data) for msg in commands} == {size}, robot
        own_stamps = {stamp_nanoseconds(msg.header.stamp) for msg in inboxes[robot]["states"].messages}
        answered = {answered_stamp(msg) for msg in commands} - {None}
        assert answered and answered <= own_stamps, robot      # each answers its own simulator's states
        assert inboxes[robot]["mode"].messages[-1].data == "task"
        # /diagnostics is absolute: both policies report there, each status named with its namespace
        values = wait_diagnostics(diagnostics, f"{robot}/policy_node", lambda v, _: True, after=0)
        assert values["task"] == task, values
        assert values["bad_states"] == "0", values               # no state of the other robot arrived
    assert not root_states.messages and not root_commands.messages
