"""learner_node with policy nodes of ``learner: remote``, all real processes over DDS: the
study's one update per step across two processes in lock-step, one learner for two robots,
refusals of what does not fit on both ends, and a learner killed with SIGKILL and resumed
while the policy keeps control (README, "The learner on another machine")."""
from __future__ import annotations

import math
import signal

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import GetParameters
from std_msgs.msg import Float64MultiArray, UInt8MultiArray

from sero_helpers import (ROS_OWN_PARAMETERS, declared_parameter_types, readme_parameters, tiny_checkpoint,
                          untrained_checkpoint, wait_diagnostics)
from sero_ros.core.agent import Agent
from sero_ros.core.checkpoint import load_checkpoint
from sero_ros.core.methods import method_config
from sero_ros.core.replay import ReplayBuffer
from sero_ros.core.wire import (TRANSITION_VERSION, WeightsHeader, decode_progress, encode_transition, encode_weights,
                                transition_label)
from sero_ros.nodes.node_support import EVERY_STATE_QOS
from sero_ros.nodes.ros_conversions import LATCHED_QOS, TRANSITIONS_QOS, array_label, array_msg
from sero_ros.tasks import get_task

START_TIMEOUT = 90.0
LEARNING_STARTS = 64
SPEC = get_task("half_cheetah").spec


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory)


def _number(values: dict[str, str], key: str) -> float:
    return float(values[key])


def _remote_policy(launch, checkpoint, tmp_path, name: str = "policy", **params):
    return launch("sero_ros.nodes.policy_node", task="half_cheetah", checkpoint=str(checkpoint), learner="remote",
                  initial_mode="retraining", in_distribution_exit_s=0.0, save_path=str(tmp_path / f"{name}.safetensors"),
                  diagnostics_period_s=0.25, **params)


def _learner(launch, checkpoint, tmp_path, **params):
    return launch("sero_ros.nodes.learner_node", task="half_cheetah", checkpoint=str(checkpoint),
                  learning_starts=LEARNING_STARTS, batch_size=64, save_path=str(tmp_path / "learner.safetensors"),
                  diagnostics_period_s=0.25, progress_period_s=0.2, **params)


def _explain(processes) -> str:
    return "\n".join(f"--- {p.module}\n{p.tail(30)}" for p in processes)


def test_lockstep_over_dds_keeps_one_update_per_step_and_the_policy_acts_with_the_learned_weights(
        ros, launch, checkpoint, tmp_path) -> None:
    diagnostics = ros.inbox(DiagnosticArray, "/diagnostics", 200)
    processes = [launch("sim_bridge.sim_bridge_node", task="half_cheetah", lockstep=True, spawn="ood"),
                 _learner(launch, checkpoint, tmp_path, sync_updates=True, save_every_updates=0),
                 _remote_policy(launch, checkpoint, tmp_path, sync_updates=True)]
    try:
        learner = wait_diagnostics(diagnostics, "learner_node", lambda v, _: _number(v, "updates") >= 300,
                                   timeout=START_TIMEOUT)
        policy = wait_diagnostics(diagnostics, "policy_node", lambda v, _: int(v["policy_version"]) > 0,
                                  after=len(diagnostics) - 1, timeout=10.0)
    except TimeoutError:
        raise TimeoutError(_explain(processes)) from None
    # One update per stored transition from the learning_starts-th on: the update of the
    # newest one may be in flight when the status is taken.
    owed = _number(learner, "buffer_size") - (LEARNING_STARTS - 1)
    assert owed - 1 <= _number(learner, "online_updates") <= owed, learner
    assert learner["refused"] == "0" and learner["own.transitions"] == learner["buffer_size"], learner
    assert _number(learner, "weights_bytes") > 100_000   # HalfCheetah's policy: about 295 kB
    assert policy["learner"] == "remote" and policy["learner_silent"] == "False", policy
    assert int(policy["weights_taken"]) >= 1 and policy["weights_refused"] == "0", policy
    assert int(policy["transitions_sent"]) >= 300 + LEARNING_STARTS - 1
    assert policy["_message"] == "retraining", policy


def test_one_learner_takes_both_robots_transitions_into_one_buffer_and_both_take_its_weights(
        ros_domain, launch, checkpoint, tmp_path) -> None:
    client = ros_domain()
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 400)
    processes = []
    for robot in ("robot1", "robot2"):
        namespace = ("-r", f"__ns:=/{robot}")
        processes += [launch("sim_bridge.sim_bridge_node", ros=client, ros_arguments=namespace, task="half_cheetah",
                             lockstep=True, spawn="ood"),
                      _remote_policy(launch, checkpoint, tmp_path, name=robot, ros=client, ros_arguments=namespace)]
    processes.append(_learner(launch, checkpoint, tmp_path, ros=client, robots=["robot1", "robot2"],
                              save_every_updates=0))
    try:
        learner = wait_diagnostics(diagnostics, "learner_node", lambda v, _: min(
            _number(v, "robot1.transitions"), _number(v, "robot2.transitions")) >= 200 and _number(v, "updates") > 50,
                                   timeout=START_TIMEOUT)
    except TimeoutError:
        raise TimeoutError(_explain(processes)) from None
    received = _number(learner, "robot1.transitions") + _number(learner, "robot2.transitions")
    assert _number(learner, "buffer_size") == received, learner   # one buffer holds both
    assert learner["refused"] == "0"
    # Both policy nodes report as "policy_node": what each acted with is in its own save at shutdown.
    for process in processes[1:4:2]:
        assert process.stop(signal.SIGINT, timeout=20.0) == 0, process.tail()
    for robot in ("robot1", "robot2"):
        header, _ = load_checkpoint(tmp_path / f"{robot}.safetensors", "half_cheetah")
        assert header.extra["learner"] == "remote" and header.extra["policy_version"] > 0, (robot, header.extra)


def _weights_for(task: str, tmp_path, version: int, poison: bool = False) -> UInt8MultiArray:
    spec = get_task(task).spec
    agent, _ = Agent.load(untrained_checkpoint(tmp_path / f"{task}-{version}.safetensors", task), task,
                          spec.obs_size, spec.action_size)
    if poison:
        with torch.no_grad():
            agent.policy.heads.weight[0, 0] = math.nan
    msg = UInt8MultiArray()
    msg.data = encode_weights(agent.policy, WeightsHeader(task, spec.obs_size, spec.action_size,
                                                          agent.spec.hidden_size, version, 123))
    return msg


def _transition(sequence: int) -> np.ndarray:
    return encode_transition(sequence, np.zeros(SPEC.obs_size), np.zeros(SPEC.action_size), np.zeros(SPEC.obs_size),
                             1.0, False, True, 0.1, 0.2)


def _progress(msg: Float64MultiArray):
    return decode_progress(msg.data, array_label(msg))


def test_what_does_not_fit_is_refused_and_counted_on_both_ends_and_a_silent_learner_is_reported(
        ros_domain, launch, checkpoint, tmp_path) -> None:
    client = ros_domain()
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 400)
    progress = client.inbox(Float64MultiArray, "/sero/learner_progress", TRANSITIONS_QOS)
    learner = _learner(launch, checkpoint, tmp_path, ros=client, save_every_updates=0)
    label = transition_label("half_cheetah")
    nan, huge, beyond_range, old_version = _transition(2), _transition(3), _transition(4), _transition(5)
    nan[5] = math.nan
    huge[5] = 1e30                                                                # finite, no physical state
    beyond_range[4 + SPEC.obs_size] = 2.0                                         # the first action, range [-1, 1]
    old_version[0] = TRANSITION_VERSION + 1
    hopper = get_task("hopper").spec
    bad = [array_msg(_transition(2)[:-1], label),                                 # wrong length
           array_msg(nan, label),                                                 # NaN in obs
           array_msg(huge, label),                                                # beyond the state bound
           array_msg(beyond_range, label),                                        # beyond the action range
           array_msg(old_version, label),                                         # another format version
           array_msg(_transition(5), f"sero_transition/{TRANSITION_VERSION + 1}/half_cheetah"),   # another label
           array_msg(encode_transition(5, np.zeros(hopper.obs_size), np.zeros(hopper.action_size),
                                       np.zeros(hopper.obs_size), 1.0, False, True, 0.1, 0.2),
                     transition_label("hopper"))]                                 # another robot
    client.publish(Float64MultiArray, "/sero/transitions", array_msg(_transition(1), label), TRANSITIONS_QOS)
    for msg in bad:
        client.publish(Float64MultiArray, "/sero/transitions", msg, TRANSITIONS_QOS)
    try:
        # Refused ones of this stream are acknowledged too (a lock-step policy waits for them)...
        progress.wait(lambda msg: _progress(msg).acknowledged_sequence == 4, timeout=START_TIMEOUT)
        client.publish(Float64MultiArray, "/sero/transitions", array_msg(_transition(5), label), TRANSITIONS_QOS)
        values = wait_diagnostics(diagnostics, "learner_node", lambda v, _: v["buffer_size"] == "2"
                                  and v["refused"] == str(len(bad)), timeout=START_TIMEOUT)
    except TimeoutError:
        raise TimeoutError(_explain([learner])) from None
    assert "hopper" in values["last_refusal"], values
    # ... and none of them counts as lost or as a restart of the policy node.
    assert (values["own.lost"], values["own.restarts"], values["own.transitions"]) == ("0", "0", "2"), values
    # What it declares is what the README's table lists.
    assert readme_parameters("learner_node") == set(declared_parameter_types(client, "learner_node")) - ROS_OWN_PARAMETERS
    # Every parameter has a value (`ros2 param dump` fails on one left unset): robots its default.
    names = sorted(declared_parameter_types(client, "learner_node"))
    response = client.call(GetParameters, "/learner_node/get_parameters", GetParameters.Request(names=names))
    assert len(response.values) == len(names), "a parameter without a value fails the whole request"
    assert list(dict(zip(names, response.values))["robots"].string_array_value) == [""]
    assert learner.stop(signal.SIGINT) == 0
    # Stopped before its first update (learning_starts not reached): its transitions are saved all the same.
    header, tensors = load_checkpoint(tmp_path / "learner.safetensors", "half_cheetah")
    assert header.updates == 0 and tensors["replay.obs"].shape[0] == 2, header

    # The policy end, with no learner at all (a learner's latched weights would race ours).
    policy = _remote_policy(launch, checkpoint, tmp_path, ros=client, learner_timeout_s=1.0,
                            save_on_shutdown=False)
    weights = client.publisher(UInt8MultiArray, "/sero/policy_weights", LATCHED_QOS, timeout=START_TIMEOUT)
    try:
        silent = wait_diagnostics(diagnostics, "policy_node", lambda v, _: v["learner_silent"] == "True",
                                  after=len(diagnostics), timeout=START_TIMEOUT)
        assert silent["_level"] == "1", silent    # WARN (no state comes either: that is its message)
        # One at a time: the weights topic keeps only the latest message (a late joiner gets that).
        for count, (msg, reason) in enumerate(((_weights_for("hopper", tmp_path, 1), "hopper"),
                                               (_weights_for("half_cheetah", tmp_path, 2, poison=True), "non-finite")),
                                              start=1):
            weights.publish(msg)
            refused = wait_diagnostics(diagnostics, "policy_node", lambda v, _, n=count: v["weights_refused"] == str(n),
                                       after=len(diagnostics), timeout=10.0)
            assert refused["weights_taken"] == "0" and refused["policy_version"] == "0", refused
            assert reason in refused["last_weights_refusal"], refused
        weights.publish(_weights_for("half_cheetah", tmp_path, 7))
        taken = wait_diagnostics(diagnostics, "policy_node", lambda v, _: v["weights_taken"] == "1",
                                 after=len(diagnostics), timeout=10.0)
    except TimeoutError:
        raise TimeoutError(_explain([policy])) from None
    assert taken["policy_version"] == "7" and taken["weights_refused"] == "2", taken


def _failing_save(path, checkpoint) -> None:
    """A save to resume from whose made-up rewards (1e30, beyond what the wire takes) overflow
    the first update's squared TD error."""
    agent, _ = Agent.load(checkpoint, "half_cheetah", SPEC.obs_size, SPEC.action_size)
    agent.begin_retraining(method_config("sero-oc", SPEC.aux_coef, SPEC.upc_coef))
    replay = ReplayBuffer(SPEC.obs_size, SPEC.action_size, LEARNING_STARTS)
    for _ in range(LEARNING_STARTS):
        replay.add(np.zeros(SPEC.obs_size), np.zeros(SPEC.action_size), np.zeros(SPEC.obs_size), 1e30, False, True,
                   0.1, 0.1)
    agent.save(path, "sero-oc", replay, extra={"online": True})


def test_a_failed_learner_says_so_in_every_progress_message(ros_domain, launch, checkpoint, tmp_path) -> None:
    """What ends a remote policy node's retraining (its RemoteLearner reports it as a local
    learner's failure)."""
    client = ros_domain()
    progress = client.inbox(Float64MultiArray, "/sero/learner_progress", TRANSITIONS_QOS)
    _failing_save(tmp_path / "learner.safetensors", checkpoint)
    learner = _learner(launch, checkpoint, tmp_path, ros=client, resume=True, save_every_updates=0)
    try:
        progress.wait(lambda msg: _progress(msg).buffer_size == LEARNING_STARTS, timeout=START_TIMEOUT)
        assert not any(_progress(msg).failed for msg in progress.messages)
        client.publish(Float64MultiArray, "/sero/transitions", array_msg(_transition(1), transition_label("half_cheetah")),
                       TRANSITIONS_QOS)   # the credit for the first update
        failed = progress.wait(lambda msg: _progress(msg).failed, timeout=30.0)
        later = progress.wait(after=len(progress), timeout=5.0)   # a heartbeat since
    except TimeoutError:
        raise TimeoutError(_explain([learner])) from None
    assert _progress(failed).acknowledged_sequence == 1, _progress(failed)
    assert _progress(later).failed, _progress(later)
    assert learner.stop(signal.SIGINT) == 0
    assert "learner failed, learning stops" in learner.output()


def test_a_namespace_listed_twice_in_two_spellings_is_refused_at_start(launch, checkpoint, tmp_path) -> None:
    # 'robot1' and '/robot1/' are one namespace: two subscriptions would store each transition twice.
    learner = _learner(launch, checkpoint, tmp_path, robots=["robot1", "/robot1/"])
    assert learner.wait(START_TIMEOUT) == 1, learner.output()
    assert "robots lists a namespace twice: ['robot1', '/robot1/']" in learner.output(), learner.output()


def test_a_learner_killed_mid_retraining_resumes_from_its_last_save_and_the_policy_never_stops(
        ros_domain, launch, checkpoint, tmp_path) -> None:
    save_every = 100
    client = ros_domain()
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 400)
    commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    processes = [launch("sim_bridge.sim_bridge_node", ros=client, task="half_cheetah", lockstep=True, spawn="ood"),
                 _learner(launch, checkpoint, tmp_path, ros=client, sync_updates=True, save_every_updates=save_every),
                 _remote_policy(launch, checkpoint, tmp_path, ros=client, sync_updates=True, learner_timeout_s=1.0,
                                save_on_shutdown=False)]
    try:
        before = wait_diagnostics(diagnostics, "learner_node", lambda v, _: _number(v, "updates") >= 350,
                                  timeout=START_TIMEOUT)
        processes[1].interrupt(signal.SIGKILL)
        processes[1].wait(10.0)
        # The lock-step policy no longer waits for acknowledgements once the learner is silent.
        silent = wait_diagnostics(diagnostics, "policy_node", lambda v, _: v["learner_silent"] == "True",
                                  after=len(diagnostics), timeout=20.0)
        commands.wait(after=len(commands) + 200, timeout=30.0)
        processes.append(_learner(launch, checkpoint, tmp_path, ros=client, sync_updates=True,
                                  save_every_updates=save_every, resume=True))
        resumed = wait_diagnostics(diagnostics, "learner_node", after=len(diagnostics), timeout=START_TIMEOUT)
        back = wait_diagnostics(diagnostics, "policy_node", lambda v, _: v["learner_silent"] == "False",
                                after=len(diagnostics), timeout=30.0)
    except TimeoutError:
        raise TimeoutError(_explain(processes)) from None
    assert _number(resumed, "updates") >= _number(before, "updates") - save_every, (before, resumed)
    assert _number(resumed, "buffer_size") > 0
    assert silent["_level"] == "1" and "learner_node silent" in silent["_message"], silent
    assert back["_message"] == "retraining", back
