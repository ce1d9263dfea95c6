"""sim_bridge_node as a real process, driven over ROS with rclpy from the test.

Each bridge runs on a ROS domain of its own (the ``ros``/``ros_domain`` fixtures), so two
bridges of this module never hear each other.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from ros_helpers import RosClient
from sero_helpers import ROS_OWN_PARAMETERS, declared_parameter_types, readme_parameters
from sero_ros.nodes.ros_conversions import (CLOCK_QOS, CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC,
                                            JOINT_STATES_TOPIC, ODOM_TOPIC, PUSH_OOD_SERVICE, RESET_SERVICE,
                                            command_msg, diagnostic_values, stamp_nanoseconds, state_from_msgs)
from sero_ros.tasks import get_task
from sero_ros.tools.processes import NodeProcess
from sim_bridge.envs import SeROEnv
from sim_bridge.simulation import Simulation

NODE = "sim_bridge.sim_bridge_node"
FAST = {"diagnostics_period_s": 0.2, "republish_period_s": 0.2}
"""Shorter periods than the defaults, so the tests wait less."""
START_TIMEOUT = 60.0  # process start: the ROS wheels re-exec, MuJoCo loads (slow on a busy machine)


class Bridge:
    """A running sim_bridge_node and the test's subscriptions to it."""

    def __init__(self, ros: RosClient, process: NodeProcess, task: str) -> None:
        self.ros, self.process = ros, process
        self.task = get_task(task)
        self.spec = self.task.spec
        self.dt_ns = round(self.spec.dt * 1e9)
        self.states = ros.inbox(JointState, JOINT_STATES_TOPIC)
        self.odoms = ros.inbox(Odometry, ODOM_TOPIC)
        self.clocks = ros.inbox(Clock, CLOCK_TOPIC, CLOCK_QOS)
        self.diagnostics = ros.inbox(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        try:  # in lockstep the bridge republishes its state until a command comes
            self.last: JointState = self.states.wait(timeout=START_TIMEOUT)
        except TimeoutError as error:
            raise TimeoutError(f"{error}; the node's output:\n{process.output()}") from None

    @property
    def stamp(self) -> int:
        """Stamp of the last state seen, in nanoseconds."""
        return stamp_nanoseconds(self.last.header.stamp)

    def command(self, action: Sequence[float]) -> None:
        self.ros.publish(Float64MultiArray, COMMAND_TOPIC, command_msg(action))

    def next_state(self, after: int = 0, timeout: float = 5.0) -> JointState:
        """The first state (from index ``after``) stamped later than the last one seen."""
        last = self.stamp
        self.last = self.states.wait(lambda msg: stamp_nanoseconds(msg.header.stamp) > last, after=after,
                                     timeout=timeout)
        return self.last

    def step(self, action: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        after = len(self.states)
        self.command(action)
        self.next_state(after)
        return self.state()

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) of the last state seen, with the /odom of the same stamp."""
        odom = None
        if self.spec.floating_base:
            stamp = self.stamp
            odom = self.odoms.wait(lambda msg: stamp_nanoseconds(msg.header.stamp) == stamp)
        return state_from_msgs(self.spec, self.last, odom)

    def trigger(self, service: str) -> Trigger.Response:
        """Call a Trigger service of the bridge and take the state it publishes."""
        after = len(self.states)
        response = self.ros.call(Trigger, service)
        assert response.success, response.message
        self.next_state(after)
        return response

    def set_spawn(self, value: str) -> tuple[bool, str]:
        parameter = Parameter(name="spawn", value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                                 string_value=value))
        result = self.ros.call(SetParameters, "/sim_bridge/set_parameters",
                               SetParameters.Request(parameters=[parameter])).results[0]
        return result.successful, result.reason

    def diagnostic(self, until: Callable[[dict[str, str]], bool] = lambda values: True,
                   timeout: float = 5.0) -> DiagnosticStatus:
        """The first newly received status of the bridge whose values satisfy ``until``."""
        msg = self.diagnostics.wait(lambda msg: until(diagnostic_values(msg.status[0])),
                                    after=len(self.diagnostics), timeout=timeout)
        return msg.status[0]

    def counters(self, since_stamp_ns: int | None = None, **expected_at_least: int) -> dict[str, int]:
        """The integer counters of the next status with every named counter >= its value and,
        with ``since_stamp_ns``, a sim time at least that state's (a status sent before a step
        may arrive after its state)."""
        def wanted(v) -> bool:
            if since_stamp_ns is not None and float(v["sim_time"]) * 1e9 < since_stamp_ns - self.dt_ns / 2:
                return False
            return all(int(v[key]) >= n for key, n in expected_at_least.items())
        status = self.diagnostic(wanted)
        return {key: int(value) for key, value in diagnostic_values(status).items() if value.isdigit()}


@pytest.fixture(scope="module")
def cheetah(ros: RosClient, launch: Callable[..., NodeProcess]) -> Bridge:
    return Bridge(ros, launch(NODE, task="half_cheetah", **FAST), "half_cheetah")


@pytest.fixture(scope="module")
def ant(ros_domain: Callable[[], RosClient], launch: Callable[..., NodeProcess]) -> Bridge:
    client = ros_domain()
    return Bridge(client, launch(NODE, ros=client, task="ant", **FAST), "ant")


def test_topics_services_and_qos(cheetah: Bridge, ant: Bridge) -> None:
    # The graph lists absolute names; the node's own are relative, so at the root namespace:
    root = lambda name: name if name.startswith("/") else f"/{name}"  # noqa: E731
    expected = {root(JOINT_STATES_TOPIC): "sensor_msgs/msg/JointState", root(CLOCK_TOPIC): "rosgraph_msgs/msg/Clock",
                DIAGNOSTICS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
                root(COMMAND_TOPIC): "std_msgs/msg/Float64MultiArray"}
    for bridge, odom in ((cheetah, False), (ant, True)):
        want = {**expected, root(ODOM_TOPIC): "nav_msgs/msg/Odometry"} if odom else expected

        node = bridge.ros.node

        def graph_complete() -> bool:
            # Discovery of a node's topics, services and their endpoints' QoS comes in pieces.
            topics = bridge.ros.topic_types()
            services = dict(node.get_service_names_and_types())
            return (all(topics.get(name) == [type_] for name, type_ in want.items())
                    and root(RESET_SERVICE) in services and root(PUSH_OOD_SERVICE) in services
                    and any(i.node_name == "sim_bridge" for i in node.get_subscriptions_info_by_topic(COMMAND_TOPIC)))

        bridge.ros.spin_until(graph_complete, 20.0, f"topics {want}, the services and the command subscription")
        assert node.count_publishers(ODOM_TOPIC) == int(odom)
        services = dict(node.get_service_names_and_types())
        assert services[root(RESET_SERVICE)] == services[root(PUSH_OOD_SERVICE)] == ["std_srvs/srv/Trigger"]
        assert [i.qos_profile.reliability for i in node.get_publishers_info_by_topic(JOINT_STATES_TOPIC)] == [
            ReliabilityPolicy.RELIABLE]
        assert [i.qos_profile.reliability for i in node.get_subscriptions_info_by_topic(COMMAND_TOPIC)
                if i.node_name == "sim_bridge"] == [ReliabilityPolicy.RELIABLE]
        assert [i.qos_profile.reliability for i in node.get_publishers_info_by_topic(CLOCK_TOPIC)] == [
            ReliabilityPolicy.BEST_EFFORT]


def test_joint_states_carry_every_joint_stamped_with_sim_time(cheetah: Bridge, ant: Bridge) -> None:
    for bridge in (cheetah, ant):
        sim = Simulation(bridge.spec)
        msg = bridge.last
        # Sim time starts at one dt: a zero stamp would read as "not stamped" (policy_node).
        assert stamp_nanoseconds(bridge.states.messages[0].header.stamp) == bridge.dt_ns
        assert list(msg.name) == list(sim.joint_names)
        assert len(msg.position) == len(msg.velocity) == len(msg.effort) == len(sim.joint_names)
        stamp = bridge.stamp
        bridge.ros.spin_until(lambda: any(stamp_nanoseconds(c.clock) >= stamp for c in bridge.clocks.messages),
                              3.0, "/clock at the state's time")
    odom = ant.odoms.wait(lambda msg: stamp_nanoseconds(msg.header.stamp) == ant.stamp)
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "torso")


def test_lockstep_steps_once_per_command_and_waits_otherwise(cheetah: Bridge) -> None:
    sim = Simulation(cheetah.spec)
    after, stamp = len(cheetah.states), cheetah.stamp
    # Every republish_period_s (0.2 s) while no command comes: wait for two.
    cheetah.ros.spin_until(lambda: len(cheetah.states) >= after + 2, 10.0,
                           "republications of the state while the bridge waits for a command")
    idle = cheetah.states.messages[after:]
    assert {stamp_nanoseconds(msg.header.stamp) for msg in idle} == {stamp}
    action = np.linspace(-0.8, 0.8, len(sim.actuator_names))
    for _ in range(5):
        before = cheetah.stamp
        cheetah.step(action)
        assert cheetah.stamp - before == cheetah.dt_ns
    cheetah.clocks.wait(lambda clock: stamp_nanoseconds(clock.clock) == cheetah.stamp, timeout=2.0)
    # The effort at each actuated joint is the applied command times the gear.
    effort = dict(zip(cheetah.last.name, cheetah.last.effort))
    for name, value, gear in zip(sim.actuator_names, action, sim.model.actuator_gear[:, 0]):
        assert effort[name] == pytest.approx(gear * value)


def test_commands_before_the_next_state_are_counted_not_applied(cheetah: Bridge) -> None:
    cheetah.step([0.0] * 6)  # the publisher is matched and the loop is idle
    stamp = cheetah.stamp
    start = cheetah.counters(since_stamp_ns=stamp)   # the step counted
    publisher = cheetah.ros.publisher(Float64MultiArray, COMMAND_TOPIC)
    # A burst, all answering the same state. The bridge is paused while it is sent: on a busy
    # machine the test could otherwise be descheduled between two commands, each then
    # arriving after the previous one's state, rightly applied (CI once saw 10 steps, 0 ignored).
    os.kill(cheetah.process.pid, signal.SIGSTOP)
    try:
        for _ in range(10):  # the commands' QoS keeps 10
            publisher.publish(command_msg([0.1] * 6))
        cheetah.ros.spin_for(0.2)
    finally:
        os.kill(cheetah.process.pid, signal.SIGCONT)
    end = cheetah.counters(commands_received=start["commands_received"] + 10)
    steps, ignored = end["steps"] - start["steps"], end["commands_ignored"] - start["commands_ignored"]
    assert steps + ignored == 10 and steps >= 1 and ignored >= 1, (steps, ignored)

    def latest() -> int:
        return max(stamp_nanoseconds(msg.header.stamp) for msg in cheetah.states.messages)

    # The state of the last step: once it is in, no later one (a step not counted) follows.
    cheetah.ros.spin_until(lambda: latest() >= stamp + steps * cheetah.dt_ns, 10.0, f"the state of step {steps}")
    cheetah.ros.spin_for(0.3)
    assert latest() - stamp == steps * cheetah.dt_ns


def test_a_tagged_command_is_applied_to_its_own_state_only(cheetah: Bridge) -> None:
    cheetah.step([0.0] * 6)
    before_push = cheetah.stamp
    cheetah.trigger(PUSH_OOD_SERVICE)  # a command computed for the state before is still in flight
    start = cheetah.counters(since_stamp_ns=cheetah.stamp)   # the step and the push counted
    publisher = cheetah.ros.publisher(Float64MultiArray, COMMAND_TOPIC)
    publisher.publish(command_msg([0.1] * 6, answers_stamp_ns=before_push))
    end = cheetah.counters(commands_ignored=start["commands_ignored"] + 1)
    assert end["steps"] == start["steps"]
    after = len(cheetah.states)
    publisher.publish(command_msg([0.1] * 6, answers_stamp_ns=cheetah.stamp))
    cheetah.next_state(after)
    # A status sent before the step may arrive after its state: wait for one that counts it.
    assert cheetah.counters(steps=start["steps"] + 1)["steps"] == start["steps"] + 1


def test_bad_commands_are_rejected_counted_and_never_applied(cheetah: Bridge) -> None:
    cheetah.step([0.0] * 6)
    start = cheetah.counters(since_stamp_ns=cheetah.stamp)   # the step counted
    stamp, after = cheetah.stamp, len(cheetah.states)
    for bad in ([0.0] * 5, [], [math.nan] * 6):
        cheetah.command(bad)
    bad_tag = command_msg([0.0] * 6, answers_stamp_ns=stamp)
    bad_tag.layout.dim[0].label = "answers_stamp_ns=soon"
    cheetah.ros.publish(Float64MultiArray, COMMAND_TOPIC, bad_tag)
    cheetah.command([0.0, 0.0, math.inf, 0.0, 0.0, 0.0])
    status = cheetah.diagnostic(lambda v: int(v["commands_rejected"]) >= start["commands_rejected"] + 5)
    values = diagnostic_values(status)
    assert int(values["commands_rejected"]) == start["commands_rejected"] + 5
    assert int(values["steps"]) == start["steps"]
    assert status.level == DiagnosticStatus.WARN and "rejecting commands" in status.message
    assert values["last_rejection"] == "command has non-finite values at indices [2]: [inf]"
    assert {stamp_nanoseconds(msg.header.stamp) for msg in cheetah.states.messages[after:]} <= {stamp}
    cheetah.ros.spin_until(lambda: "rejected command: command for 'half_cheetah' must have shape (6,), got shape (5,)"
                           in cheetah.process.output(),
                           3.0, "a warning naming the problem")
    cheetah.step([0.0] * 6)  # good commands still drive it
    assert cheetah.stamp == stamp + cheetah.dt_ns
    assert int(cheetah.counters()["commands_saturated"]) == start["commands_saturated"]
    cheetah.step([1e30] + [0.0] * 5)   # finite beyond the range: applied clipped, as a motor saturates
    assert cheetah.counters(commands_saturated=start["commands_saturated"] + 1)["steps"] == start["steps"] + 2


def test_reset_uses_the_spawn_parameter(cheetah: Bridge) -> None:
    sim = Simulation(cheetah.spec)
    assert cheetah.set_spawn("ood") == (True, "")
    stamp = cheetah.stamp
    response = cheetah.trigger(RESET_SERVICE)
    assert response.message == "reset half_cheetah to its ood spawn (out of distribution)"
    assert cheetah.stamp == stamp + cheetah.dt_ns  # a new state has its own instant
    qpos, qvel = cheetah.state()
    np.testing.assert_array_equal(qpos, [0.0, -0.5, -2.879790833, 1.047196667, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert not cheetah.task.is_in_distribution(qpos, qvel)

    successful, reason = cheetah.set_spawn("sideways")
    assert not successful and "spawn must be one of normal, ood, got 'sideways'" in reason

    assert cheetah.set_spawn("normal") == (True, "")
    response = cheetah.trigger(RESET_SERVICE)
    assert response.message == "reset half_cheetah to its normal spawn (in distribution)"
    qpos, qvel = cheetah.state()
    assert cheetah.task.is_in_distribution(qpos, qvel)
    assert np.all(np.abs(qpos - sim.init_qpos) <= 0.1)
    cheetah.counters(resets=2)   # a status that counts both (one sent before may arrive after)


@pytest.mark.parametrize("name", ["cheetah", "ant"])
def test_push_ood_puts_the_robot_out_of_distribution(name: str, request: pytest.FixtureRequest) -> None:
    bridge: Bridge = request.getfixturevalue(name)
    bridge.trigger(RESET_SERVICE)
    for _ in range(3):
        qpos, qvel = bridge.step([0.0] * bridge.spec.action_size)
    assert bridge.task.is_in_distribution(qpos, qvel)
    pushes = bridge.counters(since_stamp_ns=bridge.stamp)["ood_pushes"]   # cheetah: pushed in an earlier test
    response = bridge.trigger(PUSH_OOD_SERVICE)
    assert response.message.startswith(f"pushed {bridge.spec.name} into its OOD spawn state (out of distribution) "
                                       "at sim time ")
    qpos, qvel = bridge.state()
    assert not bridge.task.is_in_distribution(qpos, qvel)
    if name == "ant":
        odom = bridge.odoms.wait(lambda msg: stamp_nanoseconds(msg.header.stamp) == bridge.stamp)
        assert odom.pose.pose.position.z == 0.25
        assert abs(odom.pose.pose.orientation.x) == pytest.approx(1.0)  # rotated pi about x: upside down
    assert bridge.counters(ood_pushes=pushes + 1)["ood_pushes"] == pushes + 1


def test_free_running_steps_on_a_timer_and_holds_the_last_command(
        ros_domain: Callable[[], RosClient], launch: Callable[..., NodeProcess]) -> None:
    client = ros_domain()
    bridge = Bridge(client, launch(NODE, ros=client, task="half_cheetah", lockstep=False, rate_hz=50.0, **FAST),
                    "half_cheetah")
    sim = Simulation(bridge.spec)

    def report(after: int, since_ns: int = 0) -> tuple[int, int]:
        """(wall stamp ns, steps) of a status of the bridge stamped since ``since_ns``."""
        msg = bridge.diagnostics.wait(lambda msg: stamp_nanoseconds(msg.header.stamp) >= since_ns,
                                      after=after, timeout=10.0)
        return stamp_nanoseconds(msg.header.stamp), int(diagnostic_values(msg.status[0])["steps"])

    # Steps without any command, on a wall-clock timer, over the node's own reports a second or
    # more apart: never faster than 50 Hz (a late timer skips calls), and not at a crawl. How
    # far below 50 Hz a loaded machine brings it is not this test's question.
    t0, steps0 = report(len(bridge.diagnostics))
    t1, steps1 = report(len(bridge.diagnostics), since_ns=t0 + 10**9)
    seconds = (t1 - t0) * 1e-9
    assert 10 * seconds <= steps1 - steps0 <= 50 * seconds + 2, (steps1 - steps0, seconds)
    assert not any(any(msg.effort) for msg in bridge.states.messages)  # zero held before the first command

    action = [0.5, -0.5, 0.25, -0.25, 0.1, -0.1]
    expected = [gear * value for value, gear in zip(action, sim.model.actuator_gear[:, 0])]

    def applies_action(msg: JointState) -> bool:
        effort = dict(zip(msg.name, msg.effort))
        return np.allclose([effort[name] for name in sim.actuator_names], expected)

    bridge.command(action)
    first = bridge.states.messages.index(bridge.states.wait(applies_action))
    bridge.command([0.0] * 5)  # rejected: the good command stays held
    bridge.counters(commands_rejected=1)
    client.spin_for(0.2)
    assert all(applies_action(msg) for msg in bridge.states.messages[first:])


@pytest.mark.serial
def test_sigint_sigterm_and_sighup_end_the_node_cleanly(ros_domain: Callable[[], RosClient],
                                                        launch: Callable[..., NodeProcess]) -> None:
    clients = {sig: ros_domain() for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    # Free running fast, so the signal most likely comes while a step is being published. The
    # nodes start as from a terminal, SIGHUP not ignored, whatever the suite runs under (nohup).
    hangup = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        processes = {sig: launch(NODE, ros=client, task="ant", lockstep=False, rate_hz=500.0)
                     for sig, client in clients.items()}
    finally:
        signal.signal(signal.SIGHUP, hangup)
    for sig, client in clients.items():
        Bridge(client, processes[sig], "ant")  # up and spinning (or its output in the error)
    for sig, process in processes.items():
        started = time.monotonic()
        assert process.stop(sig, timeout=2.0) == 0, process.output()
        assert time.monotonic() - started < 2.0
        assert "Traceback" not in process.output()


def test_bad_parameters_end_the_node_with_a_message(ros_domain: Callable[[], RosClient],
                                                    launch: Callable[..., NodeProcess]) -> None:
    process = launch(NODE, ros=ros_domain(), task="unicycle")
    assert process.wait(START_TIMEOUT) == 1
    output = process.output()
    assert "task must be one of half_cheetah, hopper, walker2d, ant, got 'unicycle'" in output
    assert "Traceback" not in output


@pytest.mark.parametrize(("arguments", "reason"), [
    (["-p", "task:="], "sim_bridge_node: failed to initialize rcl: Couldn't parse parameter override rule"),
    (["-p", "task:=hopper", "stray"], "sim_bridge_node: unknown ROS arguments ['stray']"),
])
def test_malformed_ros_arguments_end_the_node_with_a_one_line_reason(arguments: list[str], reason: str) -> None:
    result = subprocess.run([sys.executable, "-m", NODE, "--ros-args", *arguments],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stderr
    assert reason in result.stderr and "Traceback" not in result.stderr, result.stderr


def test_readme_documents_every_declared_parameter(cheetah: Bridge) -> None:
    declared = set(declared_parameter_types(cheetah.ros, "sim_bridge")) - ROS_OWN_PARAMETERS
    assert readme_parameters("sim_bridge_node") == declared


@pytest.mark.parametrize(("name", "variant"), [("half_cheetah", "normal"), ("ant", "normal"),
                                               ("half_cheetah", "ood")])
def test_same_seed_and_actions_give_the_gym_envs_numbers(name: str, variant: str,
                                                         ros_domain: Callable[[], RosClient],
                                                         launch: Callable[..., NodeProcess]) -> None:
    """Observation, reward and in-distribution recomputed from the messages equal the env's."""
    seed = 3
    client = ros_domain()
    bridge = Bridge(client, launch(NODE, ros=client, task=name, seed=seed, spawn=variant, **FAST), name)
    env = SeROEnv(name, variant)
    task = bridge.task

    def assert_same(obs: np.ndarray, info: dict, qpos: np.ndarray, qvel: np.ndarray) -> None:
        np.testing.assert_allclose(task.observation(qpos, qvel), obs, rtol=1e-6, atol=1e-6)
        assert task.is_in_distribution(qpos, qvel) == info["in_distribution"]
        assert task.forward_position(qpos) == pytest.approx(info["x_position"], abs=1e-9)

    obs, info = env.reset(seed=seed)  # the bridge's startup state
    qpos, qvel = bridge.state()
    assert_same(obs, info, qpos, qvel)
    rng = np.random.default_rng(11)
    for _ in range(50):
        action = rng.uniform(-1.2, 1.2, env.action_space.shape)  # also beyond the bounds: clipped
        obs, reward, _, _, info = env.step(action)
        qpos_before = qpos
        qpos, qvel = bridge.step(action)
        assert_same(obs, info, qpos, qvel)
        applied = np.clip(action, env.action_space.low, env.action_space.high)
        task_reward = task.task_reward(qpos_before, qpos, qvel, applied, ood_task=variant == "ood")
        assert task_reward == pytest.approx(info["task_reward"], rel=1e-6, abs=1e-6)
        if variant == "normal":  # the OOD env pays 0 out of distribution
            assert task_reward == pytest.approx(reward, rel=1e-6, abs=1e-6)
    obs, info = env.reset()  # the next episode: /sim/reset draws like a later env.reset()
    bridge.trigger(RESET_SERVICE)
    assert_same(obs, info, *bridge.state())
