"""sero_ros.nodes.ros_conversions: messages <-> MuJoCo state, commands, stamps, diagnostics."""
from __future__ import annotations

import math

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from sero_ros.nodes.ros_conversions import (CLOCK_QOS, LATCHED_QOS, STATE_QOS, answered_stamp, command_msg, diagnostic_array,
                                            diagnostic_status, diagnostic_values, joint_state_msg, odometry_msg,
                                            rotate, stamp_nanoseconds,
                                            state_from_msgs, to_stamp)
from sero_ros.tasks import TASK_NAMES, get_task
from sim_bridge.sim_bridge_node import state_messages
from sim_bridge.simulation import Simulation

HALF_CHEETAH = get_task("half_cheetah").spec
ANT = get_task("ant").spec


def _wire(msg):
    """The message as a subscriber gets it: serialised and back."""
    return deserialize_message(serialize_message(msg), type(msg))


def _random_states(name: str, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """The task's Normal and OOD spawns and an arbitrary state (any orientation, any twist)."""
    task, sim = get_task(name), Simulation(get_task(name).spec)
    states = [task.normal_spawn(rng, sim.init_qpos, sim.init_qvel),
              task.ood_spawn(rng, sim.init_qpos, sim.init_qvel)]
    qpos = sim.init_qpos + rng.uniform(-0.5, 0.5, sim.model.nq)
    if task.spec.floating_base:
        quaternion = rng.standard_normal(4)
        qpos[3:7] = quaternion / np.linalg.norm(quaternion)
    states.append((qpos, rng.uniform(-3.0, 3.0, sim.model.nv)))
    return states


@pytest.mark.parametrize("name", TASK_NAMES)
def test_round_trip_through_the_published_messages(name: str) -> None:
    spec = get_task(name).spec
    sim = Simulation(spec)
    for qpos, qvel in _random_states(name, np.random.default_rng(7)):
        sim.reset(qpos, qvel)
        joint_state, odom = state_messages(sim, to_stamp(sim.time))
        assert list(joint_state.name) == list(spec.joint_names)
        assert (odom is not None) == spec.floating_base
        received = (_wire(joint_state), None if odom is None else _wire(odom))
        got_qpos, got_qvel = state_from_msgs(spec, *received)
        np.testing.assert_allclose(got_qpos, sim.qpos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got_qvel, sim.qvel, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(get_task(name).observation(got_qpos, got_qvel),
                                      get_task(name).observation(sim.qpos, sim.qvel))


def test_ant_odometry_carries_pose_and_body_frame_twist() -> None:
    sim = Simulation(ANT)
    qpos, qvel = sim.init_qpos, sim.init_qvel
    qpos[:3] = [1.0, 2.0, 0.6]
    qpos[3:7] = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]  # yaw +90 degrees
    qvel[:6] = [1.0, 0.0, 0.5, 0.1, 0.2, 0.3]  # world-frame linear, body-frame angular
    sim.reset(qpos, qvel)
    _, odom = state_messages(sim, to_stamp(sim.time))
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "torso")
    pose, twist = odom.pose.pose, odom.twist.twist
    assert [pose.position.x, pose.position.y, pose.position.z] == [1.0, 2.0, 0.6]
    assert [pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z] == qpos[3:7].tolist()
    # Moving along world +x while facing +y is moving to the body's right (-y).
    np.testing.assert_allclose([twist.linear.x, twist.linear.y, twist.linear.z], [0.0, -1.0, 0.5], atol=1e-12)
    assert [twist.angular.x, twist.angular.y, twist.angular.z] == [0.1, 0.2, 0.3]
    _, got_qvel = state_from_msgs(ANT, state_messages(sim, odom.header.stamp)[0], odom)
    np.testing.assert_allclose(got_qvel[:6], qvel[:6], atol=1e-12)


def test_rotate_is_body_to_world() -> None:
    yaw_90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(rotate(yaw_90, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(rotate(2.0 * yaw_90, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15)
    with pytest.raises(ValueError, match="no direction"):
        rotate(np.zeros(4), [1.0, 0.0, 0.0])


def _cheetah_joint_state() -> JointState:
    names = list(HALF_CHEETAH.joint_names)
    return joint_state_msg(names, np.arange(len(names)) * 0.1, -np.arange(len(names)) * 1.0, None, to_stamp(0.0))


def test_joints_are_matched_by_name_in_any_order_and_extras_ignored() -> None:
    msg = _cheetah_joint_state()
    order = [3, 0, 8, 1, 7, 2, 6, 4, 5]
    shuffled = joint_state_msg([msg.name[i] for i in order] + ["gripper"],
                               [msg.position[i] for i in order] + [99.0],
                               [msg.velocity[i] for i in order] + [99.0], None, msg.header.stamp)
    qpos, qvel = state_from_msgs(HALF_CHEETAH, shuffled)
    np.testing.assert_array_equal(qpos, np.arange(9) * 0.1)
    np.testing.assert_array_equal(qvel, -np.arange(9) * 1.0)


@pytest.mark.parametrize(("spoil", "message"), [
    (lambda m: setattr(m, "name", [n for n in m.name if n != "bshin"] + ["elbow"]), r"lacks joints \['bshin'\]"),
    (lambda m: setattr(m, "position", list(m.position)[:-1]), "9 names but 8 position values"),
    (lambda m: setattr(m, "velocity", []), "9 names but 0 velocity values"),
    (lambda m: setattr(m, "name", list(m.name[:-1]) + ["rootx"]), r"more than once: \['rootx'\]"),
    (lambda m: m.position.__setitem__(4, math.nan), "position has non-finite values: bshin=nan"),
    (lambda m: m.velocity.__setitem__(0, math.inf), "velocity has non-finite values: rootx=inf"),
])
def test_bad_joint_states_raise_naming_the_problem(spoil, message: str) -> None:
    msg = _cheetah_joint_state()
    spoil(msg)
    with pytest.raises(ValueError, match=message):
        state_from_msgs(HALF_CHEETAH, msg)


def test_floating_base_needs_a_finite_odometry() -> None:
    sim = Simulation(ANT)
    joint_state, odom = state_messages(sim, to_stamp(0.0))
    with pytest.raises(ValueError, match="'ant' has a floating base"):
        state_from_msgs(ANT, joint_state)
    odom.twist.twist.angular.y = math.nan
    with pytest.raises(ValueError, match="twist has non-finite values: angular.y=nan"):
        state_from_msgs(ANT, joint_state, odom)
    for bad, norm in (([0.0] * 4, "0"), ([2.0, 0.0, 0.0, 0.0], "2"), ([0.5, 0.5, 0.5, 0.0], "0.866025")):
        odom = odometry_msg([0.0, 0.0, 0.5], bad, [1.0, 0.0, 0.0], [0.0] * 3, to_stamp(0.0))
        with pytest.raises(ValueError, match=rf"not a unit quaternion: norm {norm}, allowed 1 \+- 0.01"):
            state_from_msgs(ANT, joint_state, odom)


def test_an_almost_unit_odometry_quaternion_is_normalised() -> None:
    # A 90-degree turn about z, its quaternion 0.5 % long (an estimator's rounding): the
    # state carries the unit quaternion, and the body-frame velocity (1, 0, 0) points along y.
    joint_state, _ = state_messages(Simulation(ANT), to_stamp(0.0))
    half = math.sqrt(0.5) * 1.005
    odom = odometry_msg([0.0, 0.0, 0.5], [half, 0.0, 0.0, half], [1.0, 0.0, 0.0], [0.0] * 3, to_stamp(0.0))
    qpos, qvel = state_from_msgs(ANT, joint_state, odom)
    np.testing.assert_allclose(qpos[3:7], [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], rtol=0, atol=1e-15)
    np.testing.assert_allclose(qvel[0:3], [0.0, 1.0, 0.0], rtol=0, atol=1e-15)


def test_joint_state_msg_fills_every_array() -> None:
    msg = _wire(joint_state_msg(["a", "b"], [1.0, 2.0], [3.0, 4.0], [5.0, 6.0], to_stamp(2.5)))
    assert (list(msg.name), list(msg.position), list(msg.velocity), list(msg.effort)) == (
        ["a", "b"], [1.0, 2.0], [3.0, 4.0], [5.0, 6.0])
    assert stamp_nanoseconds(msg.header.stamp) == 2_500_000_000
    assert list(joint_state_msg(["a"], [1.0], [2.0], None, to_stamp(0.0)).effort) == []


def test_commands_round_trip() -> None:
    # Checked where they are applied: sim_bridge's Simulation.checked (test_sim_bridge_node).
    action = np.array([0.5, -1.0, 0.25])
    msg = _wire(command_msg(action))
    assert isinstance(msg, Float64MultiArray)
    np.testing.assert_array_equal(msg.data, action)
    assert list(msg.layout.dim) == []   # untagged: a plain forward command


def test_a_command_names_the_state_it_answers() -> None:
    msg = _wire(command_msg([0.5, -1.0], answers_stamp_ns=1_250_000_000))
    assert answered_stamp(msg) == 1_250_000_000
    np.testing.assert_array_equal(msg.data, [0.5, -1.0])  # data is untouched
    assert [(d.size, d.stride) for d in msg.layout.dim] == [(2, 2)]
    assert answered_stamp(_wire(command_msg([0.5, -1.0]))) is None  # e.g. a plain forward command
    malformed = command_msg([0.0], answers_stamp_ns=0)
    malformed.layout.dim[0].label = "answers_stamp_ns=-3"
    with pytest.raises(ValueError, match="'answers_stamp_ns=-3': expected answers_stamp_ns=<non-negative"):
        answered_stamp(malformed)


def test_stamps() -> None:
    stamp = to_stamp(1.25)
    assert (stamp.sec, stamp.nanosec) == (1, 250_000_000)
    assert (stamp.sec, stamp.nanosec) == (1, 250_000_000) and stamp_nanoseconds(stamp) == 1_250_000_000
    # Sim times are multiples of dt: exact to the nanosecond.
    assert [stamp_nanoseconds(to_stamp(k * 0.05)) for k in (1, 3, 7)] == [50_000_000, 150_000_000, 350_000_000]
    assert stamp_nanoseconds(to_stamp(12345.999999999999)) == 12346 * 10**9
    with pytest.raises(ValueError, match="finite"):
        to_stamp(math.nan)


def test_diagnostics() -> None:
    status = diagnostic_status("sim: simulation", {"steps": 3, "rate": 2.5, "ok": True}, level=DiagnosticStatus.WARN,
                               message="slow", hardware_id="ant")
    status = _wire(status)
    assert (status.level, status.name, status.message, status.hardware_id) == (DiagnosticStatus.WARN,
                                                                               "sim: simulation", "slow", "ant")
    assert diagnostic_values(status) == {"steps": "3", "rate": "2.5", "ok": "True"}
    assert diagnostic_status("x", {}, level=2).level == DiagnosticStatus.ERROR
    with pytest.raises(ValueError, match="diagnostic level"):
        diagnostic_status("x", {}, level=4)
    array = _wire(diagnostic_array([status], to_stamp(3.0)))
    assert stamp_nanoseconds(array.header.stamp) == 3_000_000_000 and array.status[0].name == "sim: simulation"


def test_qos_profiles() -> None:
    assert (STATE_QOS.reliability, STATE_QOS.durability, STATE_QOS.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE, 10)
    assert (CLOCK_QOS.reliability, CLOCK_QOS.depth) == (ReliabilityPolicy.BEST_EFFORT, 1)
    assert LATCHED_QOS.durability == DurabilityPolicy.TRANSIENT_LOCAL

