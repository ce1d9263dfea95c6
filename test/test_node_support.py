"""node_support: pairing /joint_states with /odom for a floating base, republication check, startup errors."""
from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from std_msgs.msg import Float32

from sero_ros.nodes import node_support
from sero_ros.nodes.node_support import LatencyStats, SideNode, StateAssembler, TopicWatch
from sero_ros.nodes.ros_conversions import STATE_QOS
from sero_ros.runtime.recovery import RobotState
from sero_ros.nodes.ros_conversions import joint_state_msg, odometry_msg, to_stamp
from sero_ros.tasks import get_task
from sim_bridge.simulation import Simulation

ANT = get_task("ant").spec
CHEETAH = get_task("half_cheetah").spec


def messages(sim: Simulation, seconds: float):
    stamp = to_stamp(seconds)
    joint_state = joint_state_msg(sim.joint_names, sim.joint_positions(), sim.joint_velocities(), None, stamp)
    base = sim.floating_base()
    odom = odometry_msg(base.position, base.orientation, base.linear_velocity, base.angular_velocity, stamp)
    return joint_state, odom


@pytest.fixture(scope="module")
def ant_sim() -> Simulation:
    sim = Simulation(ANT)
    rng = np.random.default_rng(0)
    sim.reset(sim.init_qpos + rng.uniform(-0.1, 0.1, sim.model.nq), rng.standard_normal(sim.model.nv))
    sim.step(rng.uniform(-1, 1, sim.model.nu))
    return sim


@pytest.mark.parametrize("odom_first", [True, False])
def test_floating_base_state_is_paired_by_stamp(ant_sim: Simulation, odom_first: bool) -> None:
    assembler = StateAssembler(ANT)
    joint_state, odom = messages(ant_sim, 1.25)
    if odom_first:
        assert assembler.on_odom(odom) is None
        state = assembler.on_joint_state(joint_state, received_ns=7)
    else:
        assert assembler.on_joint_state(joint_state, received_ns=7) is None
        state = assembler.on_odom(odom)
    assert state is not None and state.stamp_ns == 1_250_000_000 and state.received_ns == 7
    np.testing.assert_allclose(state.qpos, ant_sim.qpos, atol=1e-12)
    np.testing.assert_allclose(state.qvel, ant_sim.qvel, atol=1e-9)


def test_odometry_of_another_stamp_is_not_used(ant_sim: Simulation) -> None:
    assembler = StateAssembler(ANT)
    _, old_odom = messages(ant_sim, 1.0)
    joint_state, odom = messages(ant_sim, 1.05)
    assert assembler.on_odom(old_odom) is None
    assert assembler.on_joint_state(joint_state) is None      # waits for its own odometry
    assert assembler.on_odom(odom) is not None
    assert assembler.unpaired == 0


def test_a_joint_state_whose_odometry_never_came_is_counted_when_passed_over(ant_sim: Simulation) -> None:
    assembler = StateAssembler(ANT)
    lost, _ = messages(ant_sim, 1.0)
    joint_state, odom = messages(ant_sim, 1.05)
    assert assembler.on_joint_state(lost) is None
    assert assembler.on_joint_state(joint_state) is None and assembler.unpaired == 1
    assert assembler.on_odom(odom).stamp_ns == 1_050_000_000 and assembler.unpaired == 1


def test_planar_robot_needs_no_odometry() -> None:
    sim = Simulation(CHEETAH)
    joint_state = joint_state_msg(sim.joint_names, sim.joint_positions(), sim.joint_velocities(), None,
                                  to_stamp(0.5))
    state = StateAssembler(CHEETAH).on_joint_state(joint_state)
    np.testing.assert_array_equal(state.qpos, sim.qpos)


def test_bad_joint_state_raises_with_the_reason() -> None:
    sim = Simulation(CHEETAH)
    positions = sim.joint_positions()
    positions[3] = np.nan
    joint_state = joint_state_msg(sim.joint_names, positions, sim.joint_velocities(), None, to_stamp(0.5))
    with pytest.raises(ValueError, match="non-finite"):
        StateAssembler(CHEETAH).on_joint_state(joint_state)


def test_republication_is_recognised() -> None:
    a = RobotState(np.zeros(3), np.ones(3), 5, 1)
    assert a.same_as(RobotState(np.zeros(3), np.ones(3), 5, 2))
    assert not a.same_as(RobotState(np.zeros(3), np.ones(3), 6, 1))        # a newer state
    assert not a.same_as(RobotState(np.full(3, 0.1), np.ones(3), 5, 1))    # moved (reset, push)
    assert not a.same_as(None)


def test_an_unstamped_state_is_stamped_with_its_receive_time(ant_sim: Simulation) -> None:
    sim = Simulation(CHEETAH)
    unstamped = joint_state_msg(sim.joint_names, sim.joint_positions(), sim.joint_velocities(), None,
                                to_stamp(0.0))
    assembler = StateAssembler(CHEETAH)
    first = assembler.on_joint_state(unstamped, received_ns=1_000)
    again = assembler.on_joint_state(unstamped, received_ns=2_000)   # the same numbers: a robot standing still
    assert (first.stamped, first.stamp_ns) == (False, 1_000)
    assert not again.same_as(first)                                  # a new state, not a republication
    before = time.time_ns()
    unknown = assembler.on_joint_state(unstamped)                     # the middleware gave no receive time
    assert not unknown.stamped and before <= unknown.stamp_ns <= time.time_ns()
    stamped = joint_state_msg(sim.joint_names, sim.joint_positions(), sim.joint_velocities(), None, to_stamp(0.5))
    assert assembler.on_joint_state(stamped, received_ns=3_000).stamped
    # A floating base: unstamped /odom and /joint_states pair, and the state takes the receive time.
    ant = StateAssembler(ANT)
    joint_state, odom = messages(ant_sim, 0.0)
    assert ant.on_odom(odom) is None
    state = ant.on_joint_state(joint_state, received_ns=5_000)
    assert (state.stamped, state.stamp_ns) == (False, 5_000)


def test_latency_percentiles() -> None:
    stats = LatencyStats(window=100)
    assert stats.percentiles() == {}
    for value in range(1, 201):
        stats.add(float(value))
    summary = stats.percentiles()
    assert len(stats) == 100 and summary["max_ms"] == 200.0
    assert summary["p50_ms"] == pytest.approx(150.5) and summary["p99_ms"] == pytest.approx(199.01)


def test_a_malformed_ros_argument_ends_the_node_with_the_reason() -> None:
    result = subprocess.run([sys.executable, "-m", "sero_ros.nodes.ood_monitor_node", "--ros-args", "-p", "task:="],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    assert "ood_monitor_node: failed to initialize rcl" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr, result.stderr


def test_topic_watch_keeps_the_latest_value_from_a_side_node(ros) -> None:
    owner = Node("owner", namespace="/robot", context=ros.context)
    watch = TopicWatch(owner, "watched")       # relative: resolved in the owner's namespace
    try:
        assert watch.wall is None and np.isnan(watch.value)
        ros.spin_until(lambda: ("owner_watch", "/robot") in ros.node.get_node_names_and_namespaces(),
                       10.0, "the watch node")
        before = time.monotonic()
        for value in (0.25, 0.75):
            ros.publish(Float32, "/robot/watched", Float32(data=value))
            ros.spin_until(lambda: watch.value == value, 5.0, f"value {value}")
        assert watch.wall >= before
    finally:
        started = time.monotonic()
        watch.close()
        owner.destroy_node()
    assert time.monotonic() - started < 1.0


def test_a_side_node_is_not_destroyed_while_its_thread_still_spins_it(ros, monkeypatch, capfd) -> None:
    """rclpy does not support destroying a node another thread spins: a side node whose
    callback is still running at close is left alone (and said so), and goes at a later close."""
    monkeypatch.setattr(node_support, "SIDE_NODE_JOIN_S", 0.3)
    owner = Node("stuck_owner", context=ros.context)
    side = SideNode(owner, "side", "stuck spin")
    inside, release = threading.Event(), threading.Event()

    def block(_msg: Float32) -> None:
        inside.set()
        release.wait(10.0)

    side.node.create_subscription(Float32, "/stuck", block, STATE_QOS)
    side.start()
    try:
        ros.publish(Float32, "/stuck", Float32(data=1.0))
        assert inside.wait(5.0), "the side node's callback never ran"
        side.close()
        assert "stuck_owner_side: its spin thread did not end within 0.3 s" in capfd.readouterr().err
        assert side.node.get_topic_names_and_types()     # still a live node
    finally:
        release.set()
    side.close()
    with pytest.raises(InvalidHandle):    # destroyed this time
        side.node.get_topic_names_and_types()
    assert not capfd.readouterr().err
    owner.destroy_node()


def test_the_stop_signals_leave_a_hangup_ignored_as_nohup_does() -> None:
    import signal

    from sero_ros.stop_signals import stop_signals
    previous = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        assert stop_signals() == (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
        assert stop_signals() == (signal.SIGINT, signal.SIGTERM)
    finally:
        signal.signal(signal.SIGHUP, previous)


def test_a_misspelled_parameter_set_at_run_time_is_refused_naming_the_closest(ros) -> None:
    """Through the node's parameter service, as `ros2 param set` calls it."""
    from rclpy.executors import SingleThreadedExecutor

    from sero_helpers import set_parameter
    from sero_ros.nodes.parameters import SIM_BRIDGE

    owner = Node("misspelled_probe", context=ros.context)
    node_support.declare_parameters(owner, SIM_BRIDGE)
    executor = SingleThreadedExecutor(context=ros.context)
    executor.add_node(owner)
    spinning = threading.Thread(target=executor.spin, daemon=True)
    spinning.start()
    try:
        refused = set_parameter(ros, "misspelled_probe", "spwan", "ood")
        assert not refused.successful
        assert "unknown parameter 'spwan' (did you mean 'spawn'?)" in refused.reason, refused.reason
        assert set_parameter(ros, "misspelled_probe", "spawn", "ood").successful   # a declared name still goes
        assert owner.get_parameter("spawn").value == "ood"
    finally:
        executor.shutdown()
        spinning.join(5.0)
        owner.destroy_node()


def test_the_default_save_path_keeps_each_namespace_apart(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("ROS_HOME", str(tmp_path))
    assert node_support.default_save_path("hopper") == tmp_path / "sero" / "hopper_retrained.safetensors"
    assert node_support.default_save_path("hopper", "learner", "/robot1") == \
        tmp_path / "sero" / "robot1" / "hopper_learner.safetensors"
    assert node_support.default_save_path("hopper", namespace="/fleet/robot2/") == \
        tmp_path / "sero" / "fleet" / "robot2" / "hopper_retrained.safetensors"


def test_a_namespaced_node_warns_of_a_save_left_at_the_root_default(ros, monkeypatch, tmp_path, capfd) -> None:
    monkeypatch.setenv("ROS_HOME", str(tmp_path))
    root = node_support.default_save_path("hopper")
    root.parent.mkdir(parents=True)
    root.write_bytes(b"a save from before namespaces had their own")
    node = Node("saver", namespace="/robot1", context=ros.context)
    try:
        path = node_support.node_save_path(node, "", "hopper", "retrained")
        assert path == tmp_path / "sero" / "robot1" / "hopper_retrained.safetensors"
        logged = capfd.readouterr().err
        assert f"{root} exists, but this node's saves go to {path}" in logged, logged
        mine = tmp_path / "mine.safetensors"
        assert node_support.node_save_path(node, str(mine), "hopper", "retrained") == mine
        assert "exists, but" not in capfd.readouterr().err   # a path of its own: nothing to say
    finally:
        node.destroy_node()
