"""Hostile input at the state boundary: huge finite values, stamps that go back, misspelled
parameters (real node processes); and a property test of message -> observation -> d^u."""
from __future__ import annotations

import math

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float64MultiArray, String

from sero_helpers import set_parameter, tiny_checkpoint, wait_diagnostics, wait_settled
from sero_ros.core.agent import Agent
from sero_ros.core.checkpoint import CheckpointError, load_checkpoint
from sero_ros.nodes.node_support import EVERY_STATE_QOS
from sero_ros.nodes.ros_conversions import LATCHED_QOS, answered_stamp, joint_state_msg, state_from_msgs, to_stamp
from sero_ros.tasks import get_task
from sim_bridge.sim_bridge_node import state_messages
from sim_bridge.simulation import Simulation

TASK = get_task("half_cheetah")
START_TIMEOUT = 60.0
POLICY, MONITOR = "sero_ros.nodes.policy_node", "sero_ros.nodes.ood_monitor_node"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory)


class StatePublisher:
    """Publishes states of a HalfCheetah simulation with the stamps the test chooses and
    waits for the policy's answer to each."""

    def __init__(self, client, commands):
        self.client, self.commands = client, commands
        self.sim = Simulation(TASK.spec)

    def message(self, stamp_s: float, position_of: dict[int, float] | None = None) -> JointState:
        joint_state, _ = state_messages(self.sim, to_stamp(stamp_s))
        for index, value in (position_of or {}).items():
            joint_state.position[index] = value
        return joint_state

    def answer(self, stamp_s: float, timeout: float = START_TIMEOUT) -> None:
        """Publish the state stamped ``stamp_s`` until a command answers it."""
        stamp_ns = to_stamp(stamp_s).sec * 1_000_000_000 + to_stamp(stamp_s).nanosec
        message = self.message(stamp_s)
        for _ in range(int(timeout / 0.5)):   # the first states may go out before matching
            self.client.publish(JointState, "/joint_states", message)
            try:
                self.commands.wait(lambda msg: answered_stamp(msg) == stamp_ns, timeout=0.5, after=0)
                return
            except TimeoutError:
                continue
        raise TimeoutError(f"no command for the state stamped {stamp_s} s")


class PolicyAndMonitor:
    """policy_node and ood_monitor_node on HalfCheetah, fed by a StatePublisher: both have
    answered the state stamped 1 s (the policy a command, the monitor a d^u)."""

    def __init__(self, client, launch, checkpoint, **params) -> None:
        self.commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
        self.distances = client.inbox(Float32, "/sero/uncertainty_distance", EVERY_STATE_QOS)
        self.diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 200)
        self.policy = launch(POLICY, ros=client, task="half_cheetah", checkpoint=str(checkpoint), reset_service="",
                             retraining_enabled=False, save_on_shutdown=False, diagnostics_period_s=0.2, **params)
        self.monitor = launch(MONITOR, ros=client, task="half_cheetah", checkpoint=str(checkpoint),
                              diagnostics_period_s=0.2, **params)
        self.states = StatePublisher(client, self.commands)
        try:
            self.states.answer(1.0)
            # The monitor may have matched the publisher after the policy: the same state again
            # (a republication to the policy) until it has its d^u too.
            for _ in range(int(START_TIMEOUT / 0.5)):
                if self.distances.messages:
                    break
                client.publish(JointState, "/joint_states", self.states.message(1.0))
                client.spin_for(0.5)
            else:
                raise TimeoutError("no d^u from the monitor")
        except TimeoutError:
            raise TimeoutError(f"{self.policy.output()}\n{self.monitor.output()}") from None
        client.spin_for(0.5)   # the monitor's answers to the repeated first state


def test_a_huge_finite_joint_value_is_refused_by_both_nodes_and_never_seen_as_in_distribution(
        ros_domain, launch, checkpoint) -> None:
    client = ros_domain()
    # No valid state comes after the first: a stale policy would send its zero command meanwhile.
    stack = PolicyAndMonitor(client, launch, checkpoint, stale_timeout_s=60.0)
    commands, distances, diagnostics, states = stack.commands, stack.distances, stack.diagnostics, stack.states
    policy, monitor = stack.policy, stack.monitor
    # The node's own counts before the glitches (once the answers to the start's repeated
    # state are in); a command sent before this client's reader matched counts there only.
    before = wait_settled(diagnostics, "policy_node", keys=("states", "commands", "resent"),
                          quiet_s=0.4, timeout=20.0)
    answered, published = len(commands), len(distances)
    for stamp_s, value in ((1.05, 1e19), (1.10, 1e300), (1.15, -3e38)):
        client.publish(JointState, "/joint_states", states.message(stamp_s, {3: value}))   # bthigh
    client.spin_for(1.0)
    assert len(commands) == answered, "a command answered a glitched state"
    assert len(distances) == published, [msg.data for msg in distances.messages[published:]]
    assert all(math.isfinite(msg.data) and 0.0 <= msg.data <= 1.0 for msg in distances.messages)
    values = wait_diagnostics(diagnostics, "policy_node",
                              lambda v, _: int(v["bad_states"]) >= int(before["bad_states"]) + 3, timeout=10.0)
    assert "beyond the bound 1e+06" in values["last_bad_state"] and values["_level"] == "2", values
    assert values["nonfinite_distances"] == "0", values
    for key in ("commands", "resent"):   # none for the glitches
        assert values[key] == before[key], (key, before, values)
    watched = wait_diagnostics(diagnostics, "ood_monitor_node", lambda v, _: int(v["bad_states"]) >= 3,
                               after=0, timeout=10.0)
    assert "beyond the bound" in watched["last_error"] and watched["_level"] == "2", watched
    assert "qpos[3]=1e+19" in policy.output() and "qpos[3]=1e+19" in monitor.output()
    states.answer(1.2)   # and the next good state is answered as before


def test_a_sensor_stuck_beyond_the_bounds_is_no_valid_state_so_the_nodes_go_stale(
        ros_domain, launch, checkpoint) -> None:
    # Refused states once counted as input: the node never went stale, and the actuators held
    # the last command for as long as the sensor stayed stuck.
    client = ros_domain()
    stack = PolicyAndMonitor(client, launch, checkpoint, stale_timeout_s=0.5)
    commands, diagnostics, states, policy, monitor = (stack.commands, stack.diagnostics, stack.states,
                                                      stack.policy, stack.monitor)
    answered = len(commands)
    for k in range(30):   # 1.5 s stuck at 1e19, three stale timeouts
        client.publish(JointState, "/joint_states", states.message(1.05 + 0.05 * k, {3: 1e19}))
        client.spin_for(0.05)
    released = commands.wait(lambda msg: not any(msg.data), after=answered, timeout=5.0)
    assert answered_stamp(released) is None   # the release answers no state
    stale = wait_diagnostics(diagnostics, "policy_node", lambda v, _: v["stale"] == "True", after=0, timeout=5.0)
    assert int(stale["bad_states"]) > 0, stale   # stale while the stuck states kept coming
    client.spin_until(lambda: "no valid state for" in monitor.output(), 5.0, "the monitor's stale warning")
    states.answer(3.0)   # a good state again: answered
    client.spin_until(lambda: "states are back" in policy.output(), 10.0, "the policy's 'states are back'")


def test_a_stamp_that_goes_back_is_a_jump_and_restarts_the_exit_timer(ros_domain, launch, checkpoint) -> None:
    client = ros_domain()
    commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    modes = client.inbox(String, "/sero/mode", LATCHED_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 100)
    policy = launch(POLICY, ros=client, task="half_cheetah", checkpoint=str(checkpoint), reset_service="",
                    initial_mode="retraining", criterion="explicit", in_distribution_exit_s=0.0,
                    learning_starts=100_000, save_on_shutdown=False, diagnostics_period_s=0.2)
    states = StatePublisher(client, commands)
    try:
        states.answer(2000.0)
    except TimeoutError:
        raise TimeoutError(policy.output()) from None
    for k in range(1, 5):
        states.answer(2000.0 + 0.05 * k)   # 4 transitions
    for k in range(10):
        states.answer(1.0 + 0.05 * k)      # back to 1 s: a jump, then 9 transitions
    values = wait_diagnostics(diagnostics, "policy_node", lambda v, _: int(v["states"]) >= 15,
                              after=len(diagnostics), timeout=10.0)
    assert values["stamps_back"] == "1" and values["transitions"] == str(4 + 9), values
    assert "stamp went back" in values["last_warning"] and values["mode"] == "retraining", values
    # The in-distribution timer counts from the jump's stamp (1 s), not from 2000 s.
    assert set_parameter(client, "policy_node", "in_distribution_exit_s", 0.3).successful
    states.answer(1.5)
    modes.wait(lambda msg: msg.data == "task", timeout=5.0)
    assert "state stamp went back 1999.200 s" in policy.output()


@pytest.mark.parametrize("module, arguments, ros_arguments, params, reason", [
    (POLICY, (), (), dict(uncertainty_treshold=0.9),
     "unknown parameter 'uncertainty_treshold' (did you mean 'uncertainty_threshold'?)"),
    (POLICY, ("stray_arg",), (), {}, "unexpected arguments ['stray_arg']"),
    (MONITOR, (), (), dict(hysteresys=0.1), "unknown parameter 'hysteresys' (did you mean 'hysteresis'?)"),
    (POLICY, (), ("--params-file", "{typo_file}"), {},
     "unknown parameter 'uncertainty_treshold' (did you mean 'uncertainty_threshold'?)"),
])
def test_a_misspelled_parameter_or_stray_argument_ends_the_node_at_start_naming_it(
        ros_domain, launch, checkpoint, tmp_path, module, arguments, ros_arguments, params, reason) -> None:
    typo_file = tmp_path / "typo.yaml"
    typo_file.write_text("policy_node:\n  ros__parameters:\n    uncertainty_treshold: 0.9\n")
    process = launch(module, ros=ros_domain(), arguments=arguments,
                     ros_arguments=tuple(a.format(typo_file=typo_file) for a in ros_arguments),
                     task="half_cheetah", checkpoint=str(checkpoint), **params)
    assert process.wait(START_TIMEOUT) == 1, process.output()
    output = process.output()
    assert reason in output and "Traceback" not in output, output


def test_a_params_file_keyed_for_the_root_is_refused_by_a_namespaced_node(ros_domain, launch, checkpoint,
                                                                           tmp_path) -> None:
    # rcl gives a bare 'policy_node' section to /policy_node only: /robot1/policy_node would
    # run on its defaults without a word.
    root_file = tmp_path / "root.yaml"
    root_file.write_text("policy_node:\n  ros__parameters:\n    uncertainty_threshold: 0.9\n")
    process = launch(POLICY, ros=ros_domain(), ros_arguments=("-r", "__ns:=/robot1", "--params-file", str(root_file)),
                     task="half_cheetah", checkpoint=str(checkpoint))
    assert process.wait(START_TIMEOUT) == 1, process.output()
    output = process.output()
    assert "section 'policy_node' does not apply to this node, /robot1/policy_node" in output, output
    assert "Key it '/**/policy_node'" in output and "Traceback" not in output, output


def test_a_params_file_section_for_an_unknown_node_is_a_warning(ros_domain, launch, checkpoint, tmp_path) -> None:
    client = ros_domain()
    typo_file = tmp_path / "typo.yaml"
    typo_file.write_text("policy_nod:\n  ros__parameters:\n    uncertainty_threshold: 0.9\n")
    modes = client.inbox(String, "/sero/mode", LATCHED_QOS)
    policy = launch(POLICY, ros=client, ros_arguments=("--params-file", str(typo_file)), task="half_cheetah",
                    checkpoint=str(checkpoint), reset_service="", save_on_shutdown=False)
    modes.wait(timeout=START_TIMEOUT)
    client.spin_until(lambda: "names no node" in policy.output(), 10.0, "the section warning")
    assert "section 'policy_nod' names no node of this stack" in policy.output()
    assert "did you mean 'policy_node'?" in policy.output()


def test_a_checkpoint_path_that_is_a_directory_says_so(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="is a directory, not a checkpoint file"):
        load_checkpoint(tmp_path)


# --- the state boundary, property-based ------------------------------------------------------
_AGENT_CACHE: dict[str, Agent] = {}

finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(-1e3, 1e3), st.sampled_from([1e19, -1e19, 1e300, 3.4e38, 1e6, 1e6 + 1]))


@st.composite
def joint_states(draw) -> JointState:
    names = list(TASK.spec.joint_names)
    if draw(st.booleans()):
        names = draw(st.lists(st.sampled_from(names + ["extra", "rootx"]), min_size=0, max_size=12))
    count = len(names) + draw(st.sampled_from([0, 0, 0, -1, 1]))
    positions = draw(st.lists(finite_or_not, min_size=max(count, 0), max_size=max(count, 0)))
    velocities = draw(st.lists(finite_or_not, min_size=len(names), max_size=len(names)))
    return joint_state_msg(names, positions, velocities, None, to_stamp(1.0))


def _agent(checkpoint) -> Agent:
    if "agent" not in _AGENT_CACHE:
        _AGENT_CACHE["agent"] = Agent.load(checkpoint, TASK.spec.name, TASK.spec.obs_size,
                                           TASK.spec.action_size)[0]
    return _AGENT_CACHE["agent"]


def _d_u_and_command_are_sound(agent: Agent, obs: np.ndarray) -> None:
    distance = agent.uncertainty_estimator().state_distance(obs)
    assert 0.0 <= distance <= 1.0
    action = agent.act(obs, deterministic=True)
    assert action.shape == (TASK.spec.action_size,) and np.all(np.isfinite(action))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(message=joint_states())
def test_any_joint_state_is_refused_with_a_reason_or_gives_d_u_in_0_1_and_a_finite_command(
        checkpoint, message: JointState) -> None:
    try:
        qpos, qvel = state_from_msgs(TASK.spec, message)
        obs = TASK.checked_observation(qpos, qvel)
    except ValueError as error:
        assert str(error), "a refusal names its reason"
        return
    _d_u_and_command_are_sound(_agent(checkpoint), obs)


within_bounds = st.floats(-TASK.spec.state_bound, TASK.spec.state_bound)


# Most messages above are refused (18 values each within the bound about half the time), so the
# accepted side gets its own property: every well-formed state within the bounds, however odd.
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(positions=st.lists(within_bounds, min_size=len(TASK.spec.joint_names), max_size=len(TASK.spec.joint_names)),
       velocities=st.lists(within_bounds, min_size=len(TASK.spec.joint_names), max_size=len(TASK.spec.joint_names)))
def test_every_joint_state_within_the_bounds_is_taken_with_d_u_in_0_1_and_a_finite_command(
        checkpoint, positions: list[float], velocities: list[float]) -> None:
    message = joint_state_msg(list(TASK.spec.joint_names), positions, velocities, None, to_stamp(1.0))
    qpos, qvel = state_from_msgs(TASK.spec, message)
    _d_u_and_command_are_sound(_agent(checkpoint), TASK.checked_observation(qpos, qvel))


def test_states_dropped_under_a_flood_are_counted(ros_domain, launch, checkpoint) -> None:
    """A burst far beyond what the node answers: every state it did not take shows up in
    ``dropped_states`` (from the publisher's sequence numbers), none goes missing silently."""
    client = ros_domain()
    commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 100)
    policy = launch(POLICY, ros=client, task="half_cheetah", checkpoint=str(checkpoint), reset_service="",
                    retraining_enabled=False, save_on_shutdown=False, diagnostics_period_s=0.2)
    states = StatePublisher(client, commands)
    try:
        states.answer(1.0)
    except TimeoutError:
        raise TimeoutError(policy.output()) from None
    client.spin_for(0.5)
    before = wait_diagnostics(diagnostics, "policy_node", after=len(diagnostics), timeout=10.0)
    burst = 2000
    publisher = client.publisher(JointState, "/joint_states")
    for k in range(burst):
        publisher.publish(states.message(2.0 + 0.001 * k))

    def accounted(values: dict[str, str]) -> int:
        """States of the burst taken or counted as dropped, by ``values``."""
        return sum(int(values[key]) - int(before[key]) for key in ("states", "dropped_states"))

    # Until the burst's last state (which the queue keeps) is taken: then every one is accounted for.
    after = wait_diagnostics(diagnostics, "policy_node", lambda v, _: accounted(v) >= burst,
                             after=len(diagnostics), timeout=30.0)
    taken = int(after["states"]) - int(before["states"])
    dropped = int(after["dropped_states"]) - int(before["dropped_states"])
    assert dropped > 0 and taken + dropped == burst, (taken, dropped, after)
    later = wait_diagnostics(diagnostics, "policy_node", after=len(diagnostics), timeout=10.0)
    assert accounted(later) == burst, (later, before)   # and no more (none counted twice)
