"""ood_monitor_node as its own process beside sim_bridge_node, observed with rclpy only."""
from __future__ import annotations

import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float32, Float64MultiArray
from std_srvs.srv import Trigger

from sero_helpers import (ROS_OWN_PARAMETERS, YAML_PARAMETER_TYPE, declared_parameter_types, get_parameter,
                          readme_parameters, set_parameter, tiny_checkpoint, wait_diagnostics)
from sero_ros.core.detection import DetectionSettings, OodDetector
from sero_ros.nodes.node_support import EVERY_STATE_QOS
from sero_ros.nodes.parameters import node_parameters
from sero_ros.nodes.ros_conversions import STATE_QOS, command_msg, joint_state_msg, to_stamp
from sero_ros.tasks import TASK_NAMES, get_task

MONITOR = "ood_monitor_node"
SPEC = get_task("half_cheetah").spec
PARAMS_DIR = Path(__file__).resolve().parent.parent / "params"
START_TIMEOUT = 60.0  # process start: the ROS wheels re-exec, torch imports (slow on a busy machine)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory)


@pytest.fixture(scope="module")
def stack(ros, launch, checkpoint):
    """A lockstep sim that publishes only when stepped (no republication) and the monitor."""
    sim = launch("sim_bridge.sim_bridge_node", task="half_cheetah", lockstep=True, republish_period_s=0.0)
    monitor = launch("sero_ros.nodes.ood_monitor_node", task="half_cheetah", checkpoint=str(checkpoint),
                     diagnostics_period_s=0.2)
    inboxes = {
        "states": ros.inbox(JointState, "/joint_states", EVERY_STATE_QOS),
        "distance": ros.inbox(Float32, "/sero/uncertainty_distance", EVERY_STATE_QOS),
        "ood": ros.inbox(Bool, "/sero/is_ood", EVERY_STATE_QOS),
        "diagnostics": ros.inbox(DiagnosticArray, "/diagnostics", 10),
    }
    ros.spin_until(lambda: ros.node.count_subscribers("/effort_controller/commands") > 0,
                   START_TIMEOUT, f"the sim's command subscription:\n{sim.output()}")
    # Step the sim until the monitor answers a state: both processes are up and matched.
    for _ in range(int(START_TIMEOUT / 0.5)):
        step(ros, inboxes["states"])
        try:
            inboxes["distance"].wait(timeout=0.5, after=0)
            break
        except TimeoutError:
            assert sim.running() and monitor.running(), sim.output() + monitor.output()
    else:
        raise TimeoutError(f"the monitor published no d^u:\n{monitor.output()}")
    ros.spin_for(0.3)
    yield dict(sim=sim, monitor=monitor, **inboxes)


def step(ros, states, action=None) -> JointState:
    """One lockstep step: send a command, wait for the new state."""
    count = len(states)
    ros.publish(Float64MultiArray, "/effort_controller/commands",
                command_msg(np.zeros(SPEC.action_size) if action is None else action))
    return states.wait(after=count, timeout=START_TIMEOUT)


def test_topics_exist_with_their_types(ros, stack) -> None:
    types = ros.topic_types()
    assert types["/sero/uncertainty_distance"] == ["std_msgs/msg/Float32"]
    assert types["/sero/is_ood"] == ["std_msgs/msg/Bool"]
    assert types["/diagnostics"] == ["diagnostic_msgs/msg/DiagnosticArray"]


def test_one_distance_per_state_low_in_distribution(ros, stack) -> None:
    states, distances, flags = stack["states"], stack["distance"], stack["ood"]
    first_state, first_distance, first_flag = len(states), len(distances), len(flags)
    for _ in range(40):
        step(ros, states)
    ros.spin_until(lambda: len(distances) - first_distance >= 40 and len(flags) - first_flag >= 40, 10.0,
                   f"a d^u for every state ({len(distances) - first_distance} d^u, "
                   f"{len(flags) - first_flag} flags, {len(states) - first_state} states)")
    ros.spin_for(0.5)
    assert len(states) - first_state == 40
    assert len(distances) - first_distance == 40
    assert len(flags) - first_flag == 40
    values = np.array([msg.data for msg in distances.messages[first_distance:]])
    assert np.all((values >= 0.0) & (values <= 1.0))
    # Normal spawn, zero torques for 2 s: the training distribution. (Uniform random torques
    # are not: the tiny policy saw them only for 1000 steps and its d^u is then 0.25 on
    # average, 13 % of states above 0.4. Zero torques: mean 0.01, max 0.13, measured.)
    assert np.median(values) < 0.2, values
    flagged = sum(msg.data for msg in flags.messages[first_flag:])
    assert flagged <= 2, values


def test_flipped_robot_has_high_distance_and_is_ood(ros, stack) -> None:
    states, distances, flags = stack["states"], stack["distance"], stack["ood"]
    first_distance, first_flag = len(distances), len(flags)
    # ood_states counts since the start: an earlier test may have flagged a state or two.
    flagged_before = int(wait_diagnostics(stack["diagnostics"], MONITOR, after=len(stack["diagnostics"]))["ood_states"])
    reports = len(stack["diagnostics"])
    count = len(states)
    response = ros.call(Trigger, "/sim/push_ood")
    assert response.success, response.message
    states.wait(after=count, timeout=5.0)
    for _ in range(30):
        step(ros, states)
    ros.spin_until(lambda: len(distances) - first_distance >= 31, 10.0, "d^u of the flipped states")
    values = np.array([msg.data for msg in distances.messages[first_distance:]])
    # Measured with the tiny checkpoint: mean about 0.9, most states above 0.4.
    assert values.mean() > 0.4, values
    assert any(msg.data for msg in flags.messages[first_flag:])
    diagnostics = wait_diagnostics(stack["diagnostics"], MONITOR,
                                   lambda values, _: int(values["ood_states"]) > flagged_before, after=reports)
    assert float(diagnostics["max_uncertainty_distance"]) > 0.4
    count = len(distances)
    ros.call(Trigger, "/sim/reset")
    distances.wait(after=count, timeout=10.0)        # the reset state's d^u, before the next test


def test_bad_states_get_no_distance_and_an_error(ros, stack) -> None:
    distances = stack["distance"]
    names = ["rootx", "rootz", "rooty", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]
    good = np.zeros(len(names))
    bad_messages = [
        joint_state_msg(names, [*good[:-1], float("nan")], good, None, to_stamp(1000.0)),   # NaN
        joint_state_msg(names[:-1], good[:-1], good[:-1], None, to_stamp(1001.0)),           # joint missing
        joint_state_msg(names, good, good[:-2], None, to_stamp(1002.0)),                     # wrong length
    ]
    publisher = ros.node.create_publisher(JointState, "/joint_states", STATE_QOS)
    ros.spin_until(lambda: publisher.get_subscription_count() >= 2, 10.0, "the monitor's subscription")
    before = len(distances)
    diagnostics_before = len(stack["diagnostics"])
    for msg in bad_messages:
        publisher.publish(msg)
    values = wait_diagnostics(stack["diagnostics"], MONITOR,
                              lambda values, _: int(values["bad_states"]) >= 3, after=diagnostics_before)
    assert values["_level"] == "2", values                  # ERROR
    assert "JointState has 9 names but 7 velocity values" in values["last_error"], values   # the last one
    ros.spin_for(0.3)
    assert len(distances) == before, "a bad state must not get a d^u"
    # the log names a refusal and its reason (throttled: not necessarily each of the three)
    assert "bad state, no d^u published: JointState" in stack["monitor"].output()
    # A good state afterwards still gets its d^u.
    publisher.publish(joint_state_msg(names, good, good, None, to_stamp(1003.0)))
    distances.wait(after=before, timeout=5.0)


def test_threshold_and_hysteresis_at_run_time(ros, stack) -> None:
    assert set_parameter(ros, MONITOR, "uncertainty_threshold", 0.6).successful
    assert get_parameter(ros, MONITOR, "uncertainty_threshold") == pytest.approx(0.6)
    rejected = set_parameter(ros, MONITOR, "uncertainty_threshold", 1.5)
    assert not rejected.successful and rejected.reason
    rejected = set_parameter(ros, MONITOR, "hysteresis", "wide")
    assert not rejected.successful and rejected.reason
    assert set_parameter(ros, MONITOR, "mc_samples", 10).successful
    values = wait_diagnostics(stack["diagnostics"], MONITOR,
                              lambda values, _: values["threshold"] == "0.6" and values["mc_samples"] == "10")
    assert values["hysteresis"] == "0.05"
    assert set_parameter(ros, MONITOR, "uncertainty_threshold", 0.4).successful
    assert set_parameter(ros, MONITOR, "mc_samples", 30).successful


def test_params_files_name_declared_parameters_with_their_types(ros, stack) -> None:
    declared = declared_parameter_types(ros, MONITOR)
    for task in TASK_NAMES:
        monitor = node_parameters(PARAMS_DIR / f"{task}.yaml", f"/{MONITOR}")
        assert monitor["task"] == task
        for name, value in monitor.items():
            assert name in declared and YAML_PARAMETER_TYPE[type(value)] == declared[name], (task, name, value)


def test_readme_documents_every_declared_parameter(ros, stack) -> None:
    assert readme_parameters(MONITOR) == set(declared_parameter_types(ros, MONITOR)) - ROS_OWN_PARAMETERS


def test_hysteresis_flag() -> None:
    flag = OodDetector(DetectionSettings(threshold=0.4, confirm_states=1, hysteresis=0.05))
    sequence = [0.3, 0.41, 0.39, 0.36, 0.349, 0.399, 0.401]
    assert [flag.update(d) for d in sequence] == [False, True, True, True, False, False, True]


def test_sigint_exits_cleanly(stack) -> None:
    monitor = stack["monitor"]
    assert monitor.stop(signal.SIGINT) == 0
    assert "Traceback" not in monitor.output()


def test_bad_checkpoints_exit_nonzero_with_the_reason(launch, checkpoint, tmp_path) -> None:
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(checkpoint.read_bytes()[:5000])
    other_task = tmp_path / "cheetah.safetensors"
    shutil.copy(checkpoint, other_task)
    cases = {
        "missing": (dict(checkpoint=str(tmp_path / "nowhere.safetensors")), "nowhere.safetensors"),
        "truncated": (dict(checkpoint=str(truncated)), "truncated.safetensors"),
        "other robot": (dict(checkpoint=str(other_task), task="hopper"), "half_cheetah"),
    }
    processes = {name: launch("sero_ros.nodes.ood_monitor_node", **params) for name, (params, _) in cases.items()}
    for name, process in processes.items():
        code = process.wait(START_TIMEOUT)
        output = process.output()
        assert code != 0, f"{name}: exit code {code}\n{output}"
        assert cases[name][1] in output, f"{name}: the reason is not named:\n{output}"
        assert "Traceback" not in output, output


def test_a_managed_monitor_publishes_only_while_active(ros_domain, launch, checkpoint) -> None:
    """autostart false: the node waits unconfigured; the standard lifecycle services (as
    `ros2 lifecycle set` calls them) configure, activate, deactivate and clean it up, and it
    answers states only while active."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    client = ros_domain()
    monitor = launch("sero_ros.nodes.ood_monitor_node", ros=client, task="half_cheetah",
                     checkpoint=str(checkpoint), autostart=False)
    distances = client.inbox(Float32, "/sero/uncertainty_distance", EVERY_STATE_QOS)
    state = lambda: client.call(GetState, f"/{MONITOR}/get_state", timeout=START_TIMEOUT).current_state.label  # noqa: E731

    def change(transition: int) -> None:
        assert client.call(ChangeState, f"/{MONITOR}/change_state",
                           ChangeState.Request(transition=Transition(id=transition))).success, monitor.output()

    names = list(SPEC.joint_names)
    stamp = iter(range(1, 10_000))

    def published_after_a_state(timeout: float = 2.0) -> bool:
        """One new state: a d^u for it within ``timeout``? (The check that none comes.)"""
        before = len(distances)
        client.publish(JointState, "/joint_states", joint_state_msg(names, np.zeros(9), np.zeros(9), None,
                                                                    to_stamp(float(next(stamp)))))
        try:
            distances.wait(after=before, timeout=timeout)
            return True
        except TimeoutError:
            return False

    def publishes_again(within: float = 30.0) -> bool:
        """A new state every 0.5 s until one gets its d^u: just after a transition the test's
        publisher may still count a subscription that is gone, and a single state go there."""
        deadline = time.monotonic() + within
        while time.monotonic() < deadline:
            if published_after_a_state(timeout=0.5):
                return True
        return False

    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 50)

    def threshold_in_use() -> str:
        return wait_diagnostics(diagnostics, MONITOR, after=len(diagnostics), timeout=10.0)["threshold"]

    assert state() == "unconfigured"
    # A value set while unconfigured is the one configure builds with (it kept the start's).
    assert set_parameter(client, MONITOR, "uncertainty_threshold", 0.9).successful
    change(Transition.TRANSITION_CONFIGURE)
    assert state() == "inactive" and not published_after_a_state()
    change(Transition.TRANSITION_ACTIVATE)
    assert state() == "active" and publishes_again()
    assert threshold_in_use() == "0.9"
    assert set_parameter(client, MONITOR, "uncertainty_threshold", 0.7).successful
    change(Transition.TRANSITION_DEACTIVATE)
    assert state() == "inactive" and not published_after_a_state()
    change(Transition.TRANSITION_CLEANUP)
    assert state() == "unconfigured"
    change(Transition.TRANSITION_CONFIGURE)   # and again, from scratch, with the value set since
    change(Transition.TRANSITION_ACTIVATE)
    assert publishes_again()
    assert threshold_in_use() == "0.7"


def test_a_monitor_that_never_gets_a_state_goes_stale_and_an_inactive_one_does_not(
        ros_domain, launch, checkpoint) -> None:
    """Active with no simulator: WARN "no valid state" once stale_timeout_s has passed, as
    policy_node does; deactivated (states not taken) it reports OK "inactive" instead."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    client = ros_domain()
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 50)
    monitor = launch("sero_ros.nodes.ood_monitor_node", ros=client, task="half_cheetah",
                     checkpoint=str(checkpoint), stale_timeout_s=0.5, diagnostics_period_s=0.2)
    values = wait_diagnostics(diagnostics, MONITOR, lambda v, _: v["stale"] == "True", timeout=START_TIMEOUT)
    assert values["_level"] == "1" and values["_message"].startswith("no valid state for"), values
    assert "no valid state for" in monitor.output()
    assert client.call(ChangeState, f"/{MONITOR}/change_state", ChangeState.Request(
        transition=Transition(id=Transition.TRANSITION_DEACTIVATE))).success, monitor.output()
    values = wait_diagnostics(diagnostics, MONITOR, lambda v, _: v["_message"] == "inactive",
                              after=len(diagnostics), timeout=10.0)
    assert values["_level"] == "0" and values["state_age_s"] == "inactive", values
