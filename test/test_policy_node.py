"""policy_node as its own process with sim_bridge_node and ood_monitor_node, observed with rclpy.

The nodes of this module run for all its tests, which run in file order: task mode, the
service round trip, an OOD push detected by the policy itself, episodes and resets in
retraining, the automatic return to task, run-time parameters, a checkpoint save, SIGTERM.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float32, Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger

from sero_helpers import (ROS_OWN_PARAMETERS, YAML_PARAMETER_TYPE, declared_parameter_types, get_parameter,
                          readme_parameters, set_parameter, tiny_checkpoint, untrained_checkpoint,
                          wait_diagnostics, wait_settled)
from sero_ros.core.agent import Agent
from sero_ros.core.checkpoint import load_checkpoint
from sero_ros.core.replay import ReplayBuffer
from sero_ros.nodes.node_support import EVERY_STATE_QOS
from sero_ros.nodes.parameters import node_parameters
from sero_ros.nodes.ros_conversions import LATCHED_QOS, answered_stamp, diagnostic_values, to_stamp
from sero_ros.resources import shipped_checkpoint
from sero_ros.tasks import TASK_NAMES, get_task
from sim_bridge.sim_bridge_node import state_messages
from sim_bridge.simulation import Simulation

POLICY = "policy_node"
TASK = get_task("half_cheetah")
START_TIMEOUT = 60.0
DIAGNOSTICS_S = 0.25
"""policy_node's /diagnostics period in the module's stack."""
PARAMS_DIR = Path(__file__).resolve().parent.parent / "params"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory)


@pytest.fixture(scope="module")
def save_path(tmp_path_factory):
    return tmp_path_factory.mktemp("policy") / "online.safetensors"


@pytest.fixture(scope="module")
def stack(ros, launch, checkpoint, save_path):
    inboxes = {
        "mode": ros.inbox(String, "/sero/mode", LATCHED_QOS),
        "commands": ros.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS),
        "ood": ros.inbox(Bool, "/sero/is_ood", EVERY_STATE_QOS),
        "diagnostics": ros.inbox(DiagnosticArray, "/diagnostics", 50),
    }
    sim = launch("sim_bridge.sim_bridge_node", task="half_cheetah", lockstep=True)
    monitor = launch("sero_ros.nodes.ood_monitor_node", task="half_cheetah", checkpoint=str(checkpoint))
    policy = launch("sero_ros.nodes.policy_node", task="half_cheetah", checkpoint=str(checkpoint),
                    save_path=str(save_path), batch_size=64, learning_starts=64, in_distribution_exit_s=0.0,
                    max_episode_steps=300, diagnostics_period_s=DIAGNOSTICS_S, seed=1)
    processes = dict(sim=sim, monitor=monitor, policy=policy)
    try:
        inboxes["mode"].wait(timeout=START_TIMEOUT)
        inboxes["commands"].wait(timeout=START_TIMEOUT)
    except TimeoutError:
        raise TimeoutError("\n".join(f"--- {name}\n{p.output()}" for name, p in processes.items())) from None
    yield dict(processes, **inboxes)
    # Whatever the tests did to it, no control step may have failed (they are caught and
    # logged so that a bug cannot silence the robot, which would hide it from the tests).
    assert "control step failed" not in policy.output()


def policy_diagnostics(stack, predicate=lambda values: True, timeout: float = 30.0) -> dict[str, str]:
    """The first policy diagnostics from now on that satisfy ``predicate``."""
    inbox = stack["diagnostics"]
    return wait_diagnostics(inbox, POLICY, lambda values, _: predicate(values), timeout=timeout,
                            after=len(inbox))


def wait_mode(stack, mode: str, after: int, timeout: float = 20.0) -> None:
    stack["mode"].wait(lambda msg: msg.data == mode, after=after, timeout=timeout)


def wait_output(ros, process, text: str, timeout: float = 5.0) -> None:
    """Until ``text`` is in the process's log (it may come a moment after the message)."""
    ros.spin_until(lambda: text in process.output(), timeout, f"{text!r} in the log of {process.module}")


def test_topics_and_services_exist_with_their_types(ros, stack) -> None:
    topics = ros.topic_types()
    assert topics["/effort_controller/commands"] == ["std_msgs/msg/Float64MultiArray"]
    assert topics["/sero/mode"] == ["std_msgs/msg/String"]
    assert topics["/diagnostics"] == ["diagnostic_msgs/msg/DiagnosticArray"]
    assert topics["/sero/uncertainty_distance"] == ["std_msgs/msg/Float32"]
    services = dict(ros.node.get_service_names_and_types())
    assert services["/sero/set_retraining"] == ["std_srvs/srv/SetBool"]
    assert services["/sero/save_checkpoint"] == ["std_srvs/srv/Trigger"]


def test_task_mode_publishes_one_bounded_command_per_state(stack) -> None:
    assert stack["mode"].messages[-1].data == "task"          # latched: a late subscriber gets it
    commands = stack["commands"]
    start = len(commands)
    commands.wait(after=start + 50, timeout=20.0)
    actions = np.array([msg.data for msg in commands.messages[start:start + 50]])
    assert actions.shape == (50, TASK.spec.action_size)
    assert np.all(np.abs(actions) <= 1.0)
    policy_diagnostics(stack, lambda v: int(v["commands"]) > 50)
    # d^u of a single state may spike during normal running (the decision rule is built to
    # ignore that, and CI saw 0.73 once): judge it over nine reports, 2 s of running.
    reports: list[dict[str, str]] = []
    policy_diagnostics(stack, lambda v: reports.append(v) or len(reports) == 9)
    assert all(v["mode"] == "task" and v["online_updates"] == "0" for v in reports), reports
    assert np.median([float(v["uncertainty_distance"]) for v in reports]) < 0.4, reports


def test_service_switches_mode_and_learning_runs(ros, stack) -> None:
    mode_count = len(stack["mode"])
    response = ros.call(SetBool, "/sero/set_retraining", SetBool.Request(data=True))
    assert response.success and response.message == "retraining"
    wait_mode(stack, "retraining", mode_count)
    first = policy_diagnostics(stack, lambda v: int(v["online_updates"]) > 0)
    later = policy_diagnostics(stack, lambda v: int(v["online_updates"]) > int(first["online_updates"]) + 20)
    assert later["mode"] == "retraining"
    assert int(later["buffer_size"]) >= 64 and float(later["updates_per_s"]) > 0
    for key in ("alpha", "critic_loss", "policy_loss"):
        assert np.isfinite(float(later[key])), later

    # Asked for task mode, the robot stays where retraining left it, maybe lying over: the
    # automatic switch, re-armed by a few states below the threshold, may rightly take it back
    # to retraining before this episode ends (seen in CI within one diagnostics period). Off
    # until the next episode starts at the normal spawn, so that task mode stays to be judged.
    assert set_parameter(ros, POLICY, "retraining_enabled", False).successful
    mode_count = len(stack["mode"])
    response = ros.call(SetBool, "/sero/set_retraining", SetBool.Request(data=False))
    assert response.success and response.message == "task"
    wait_mode(stack, "task", mode_count)
    # The update in flight at the switch may still finish: settled once the count stays for 1 s.
    settled = wait_settled(stack["diagnostics"], POLICY, period_s=DIAGNOSTICS_S,
                           predicate=lambda v: v["mode"] == "task")
    ros.spin_for(1.0)
    assert policy_diagnostics(stack)["online_updates"] == settled["online_updates"], "task mode must not learn"
    policy_diagnostics(stack, lambda v: int(v["episodes"]) > int(settled["episodes"]))
    assert set_parameter(ros, POLICY, "retraining_enabled", True).successful
    assert len(stack["mode"]) == mode_count + 1, "no switch while the automatic one was off"


def test_push_ood_makes_the_policy_retrain_by_itself(ros, stack) -> None:
    # The robot may still lie flipped from retraining: wait for the task-mode episode to end
    # (time limit, reset to the normal spawn) and the automatic switch to re-arm.
    armed = policy_diagnostics(stack, lambda v: v["mode"] == "task" and v["auto_armed"] == "True"
                               and float(v["uncertainty_distance"]) < 0.3)
    # Then push at the start of an episode: a push in its last states was undone by the time
    # limit's reset to the normal spawn before ood_confirm_states had passed (seen in CI).
    policy_diagnostics(stack, lambda v: int(v["episodes"]) > int(armed["episodes"]) and v["auto_armed"] == "True")
    mode_count, ood_count = len(stack["mode"]), len(stack["ood"])
    switches = int(policy_diagnostics(stack)["switches"])
    response = ros.call(Trigger, "/sim/push_ood")
    assert response.success, response.message
    wait_mode(stack, "retraining", mode_count)
    values = policy_diagnostics(stack, lambda v: int(v["switches"]) > switches)
    assert values["mode"] == "retraining"
    wait_output(ros, stack["policy"], "retraining (d^u")         # the switch is logged with its reason
    stack["ood"].wait(lambda msg: msg.data, after=ood_count, timeout=10.0)   # the monitor agrees
    updates = int(values["online_updates"])
    policy_diagnostics(stack, lambda v: int(v["online_updates"]) > updates + 20)


def test_retraining_episodes_end_and_reset_to_the_ood_spawn(ros, stack) -> None:
    # max_episode_steps 300: a flipped robot that does not recover is truncated, then reset.
    before = policy_diagnostics(stack)
    assert before["mode"] == "retraining"
    values = policy_diagnostics(stack, lambda v: int(v["resets"]) > int(before["resets"]), timeout=60.0)
    assert values["mode"] == "retraining"
    assert int(values["episodes"]) > int(before["episodes"])
    # Upside down the tiny policy does not come back in-distribution: the time limit ends it.
    assert int(values["truncations"]) > int(before["truncations"])
    assert get_parameter(ros, "sim_bridge", "spawn") == "ood"
    wait_output(ros, stack["sim"], "reset half_cheetah to its ood spawn")


def test_service_brings_it_back_to_task(ros, stack) -> None:
    # Automatic switches off: the tiny policy's d^u can dip under the threshold for the
    # re-arm states and rise again (the designed re-arm), which would race the check.
    assert set_parameter(ros, POLICY, "retraining_enabled", False).successful
    try:
        # Retraining for sure: on a busy machine the test before may end with the policy back
        # in task mode by its criterion, and then asking for task mode switches nothing.
        assert ros.call(SetBool, "/sero/set_retraining", SetBool.Request(data=True)).message == "retraining"
        switches = int(policy_diagnostics(stack, lambda v: v["mode"] == "retraining")["switches"])
        mode_count = len(stack["mode"])
        response = ros.call(SetBool, "/sero/set_retraining", SetBool.Request(data=False))
        assert response.success and response.message == "task"
        wait_mode(stack, "task", mode_count)
        # The first diagnostics published after the switch (one from before may still be in flight).
        values = policy_diagnostics(stack, lambda v: int(v["switches"]) > switches)
        mode_lines = [line for line in stack["policy"].output().splitlines() if "mode:" in line]
        assert values["mode"] == "task", mode_lines[-4:]
    finally:
        assert set_parameter(ros, POLICY, "retraining_enabled", True).successful


def test_back_to_task_after_staying_in_distribution(ros, stack) -> None:
    # The explicit criterion (the task's predicate) here: with the stochastic actions of
    # retraining the tiny policy's d^u often spikes over 0.4 even upright, so 1 s without a
    # spike (the own criterion) can take long; its exit path is the same code.
    assert set_parameter(ros, POLICY, "retraining_enabled", False).successful
    assert ros.call(SetBool, "/sero/set_retraining", SetBool.Request(data=False)).message == "task"
    assert set_parameter(ros, POLICY, "criterion", "explicit").successful
    assert set_parameter(ros, "sim_bridge", "spawn", "normal").successful
    assert ros.call(Trigger, "/sim/reset").success
    policy_diagnostics(stack, lambda v: float(v["uncertainty_distance"]) < 0.2)
    assert set_parameter(ros, POLICY, "in_distribution_exit_s", 1.0).successful
    mode_count = len(stack["mode"])
    try:
        assert ros.call(SetBool, "/sero/set_retraining", SetBool.Request(data=True)).message == "retraining"
        wait_mode(stack, "retraining", mode_count)
        wait_mode(stack, "task", mode_count + 1, timeout=30.0)     # 1 s of sim time in-distribution
        wait_output(ros, stack["policy"], "in-distribution (explicit criterion)")
        # The switch happens inside a control step: that step must not fail.
        assert "control step failed" not in stack["policy"].output()
    finally:
        ros.call(SetBool, "/sero/set_retraining", SetBool.Request(data=False))
        for name, value in (("in_distribution_exit_s", 0.0), ("criterion", "own"), ("retraining_enabled", True)):
            assert set_parameter(ros, POLICY, name, value).successful


def test_parameters_at_run_time(ros, stack) -> None:
    assert set_parameter(ros, POLICY, "uncertainty_threshold", 0.5).successful
    assert get_parameter(ros, POLICY, "uncertainty_threshold") == pytest.approx(0.5)
    assert set_parameter(ros, POLICY, "aux_coef", 1.5).successful
    assert set_parameter(ros, POLICY, "upc_coef", 0.25).successful
    values = policy_diagnostics(stack, lambda v: v["threshold"] == "0.5")
    assert values["aux_coef"] == "1.5" and values["upc_coef"] == "0.25"
    rejected = {
        "uncertainty_threshold": 1.5,     # out of range
        "ood_confirm_states": 0,          # out of range
        "aux_coef": -1.0,                 # out of range
        "upc_coef": "strong",             # wrong type
        "retraining_enabled": 1,          # wrong type
        "criterion": "telepathy",         # not a choice
        "checkpoint": "/elsewhere",       # read-only
    }
    for name, value in rejected.items():
        result = set_parameter(ros, POLICY, name, value)
        assert not result.successful and result.reason, (name, value)
    assert "own" in set_parameter(ros, POLICY, "criterion", "telepathy").reason
    assert "hysteresis" in set_parameter(ros, POLICY, "uncertainty_threshold", 0.02).reason   # below it: no rule
    assert get_parameter(ros, POLICY, "uncertainty_threshold") == pytest.approx(0.5)
    assert set_parameter(ros, POLICY, "criterion", "explicit").successful
    assert policy_diagnostics(stack, lambda v: v["criterion"] == "explicit")["method"] == "sero"
    for name, value in (("uncertainty_threshold", 0.4), ("aux_coef", TASK.spec.aux_coef),
                        ("upc_coef", TASK.spec.upc_coef), ("criterion", "own")):
        assert set_parameter(ros, POLICY, name, value).successful


def test_params_files_name_declared_parameters_with_their_types(ros, stack) -> None:
    declared = declared_parameter_types(ros, POLICY)
    for task in TASK_NAMES:
        spec = get_task(task).spec
        path = PARAMS_DIR / f"{task}.yaml"
        policy = node_parameters(path, "/robot1/policy_node")
        assert set(policy) <= set(declared), set(policy) - set(declared)
        for name, value in policy.items():   # a 3 where a double is declared would fail at start
            assert YAML_PARAMETER_TYPE[type(value)] == declared[name], (task, name, value)
        assert policy["task"] == task
        assert (policy["aux_coef"], policy["upc_coef"]) == (spec.aux_coef, spec.upc_coef)
        assert node_parameters(path, "/robot1/ood_monitor_node")["task"] == task
        assert node_parameters(path, "/robot1/sim_bridge")["task"] == task


def test_readme_documents_every_declared_parameter(ros, stack) -> None:
    assert readme_parameters(POLICY) == set(declared_parameter_types(ros, POLICY)) - ROS_OWN_PARAMETERS


def test_save_checkpoint_holds_the_learning_state(ros, stack, save_path) -> None:
    assert ros.call(SetBool, "/sero/set_retraining", SetBool.Request(data=True)).message == "retraining"
    updates = int(policy_diagnostics(stack)["online_updates"])
    policy_diagnostics(stack, lambda v: int(v["online_updates"]) > updates + 10)
    response = ros.call(Trigger, "/sero/save_checkpoint", timeout=30.0)
    assert response.success, response.message
    assert str(save_path) in response.message
    replay = ReplayBuffer(TASK.spec.obs_size, TASK.spec.action_size, 1_000_000)
    agent, header = Agent.load(save_path, "half_cheetah", TASK.spec.obs_size, TASK.spec.action_size,
                               replay=replay)
    assert header.method == "sero-oc" and header.updates > 0 and header.extra["online"]
    assert agent.policy_org is not None and agent.sigma_max is not None
    assert len(replay) >= 64
    rows = replay.state_dict()
    # The stored d^u(s') of a transition is the d^u(s) stored with the next one (same state).
    follows = np.all(rows["next_obs"][:-1] == rows["obs"][1:], axis=1)
    assert follows.sum() > 10
    np.testing.assert_array_equal(rows["next_uncertainty"][:-1][follows], rows["uncertainty"][1:][follows])
    # in_distribution is the task's predicate of s (rooty is obs[1]).
    expected = np.abs(rows["obs"][:, 1]) <= np.pi / 2
    np.testing.assert_array_equal(rows["in_distribution"] > 0.5, expected)
    assert np.all((rows["uncertainty"] >= 0) & (rows["uncertainty"] <= 1))


def test_sigterm_saves_and_exits_cleanly(stack, save_path) -> None:
    policy = stack["policy"]
    before = save_path.stat().st_mtime_ns
    assert policy.stop(signal.SIGTERM, timeout=20.0) == 0
    output = policy.output()
    assert "Traceback" not in output, output
    assert f"saved {save_path}" in output
    assert save_path.stat().st_mtime_ns > before


def _run_once(domain_id: int, *arguments: str, timeout: float = START_TIMEOUT) -> subprocess.Popen:
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "sero_ros.nodes.policy_node", "--ros-args", *arguments],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def test_bad_checkpoints_exit_nonzero_with_the_reason(ros, checkpoint, tmp_path) -> None:
    """A missing or foreign checkpoint ends the node at start, non-zero, with the reason
    (also when everything else comes from a params file)."""
    cases = {
        "missing": (["--params-file", str(PARAMS_DIR / "hopper.yaml"),
                     "-p", f"checkpoint:={tmp_path / 'missing.safetensors'}"], "checkpoint not found"),
        "other robot": (["-p", "task:=walker2d", "-p", f"checkpoint:={checkpoint}"], "half_cheetah"),
    }
    processes = {name: _run_once(ros.domain_id, *arguments) for name, (arguments, _) in cases.items()}
    for name, process in processes.items():
        output, _ = process.communicate(timeout=START_TIMEOUT)
        assert process.returncode != 0, f"{name}: exit code 0\n{output}"
        assert cases[name][1] in output, f"{name}: reason not named\n{output}"
        assert "Traceback" not in output, output


def test_a_misspelled_parameter_ends_the_node_before_it_sends_anything(ros_domain, checkpoint) -> None:
    """With autostart the node would configure, activate and publish its mode first (a domain
    of its own: this module's stack publishes a mode too)."""
    client = ros_domain()
    modes = client.inbox(String, "/sero/mode", LATCHED_QOS)
    process = _run_once(client.domain_id, "-p", f"checkpoint:={checkpoint}", "-p", "uncertainty_treshold:=0.5")
    output, _ = process.communicate(timeout=START_TIMEOUT)
    assert process.returncode == 1 and "unknown parameter 'uncertainty_treshold'" in output, output
    client.spin_for(1.0)
    assert len(modes) == 0, [msg.data for msg in modes.messages]
    assert "active (task)" not in output, output


def test_invalid_service_names_end_the_node_with_a_one_line_reason(ros) -> None:
    cases = {"reset_service": "bad name", "sim_node": "/bad name"}
    processes = {name: _run_once(ros.domain_id, "-p", f"{name}:={value}") for name, value in cases.items()}
    for name, process in processes.items():
        output, _ = process.communicate(timeout=START_TIMEOUT)
        assert process.returncode == 1, f"{name}: exit code {process.returncode}\n{output}"
        assert "Traceback" not in output, output
        reason = [line for line in output.splitlines() if "Invalid service name" in line]
        assert len(reason) == 1 and reason[0].startswith("policy_node: "), output
        assert f"'{cases[name]}" in reason[0], output      # the offending name, on the same line


def test_floating_base_robot_retraining_in_sync_with_the_learner(ros_domain, launch, tmp_path) -> None:
    """Ant: the nodes pair /joint_states with /odom; the policy retrains from the start with
    ``sync_updates`` (a new state waits until the learner has done its updates), so the
    lock-step loop runs at exactly one update per stored transition; the monitor answers
    every state. Untrained networks: only the plumbing is under test here."""
    client = ros_domain()
    checkpoint = untrained_checkpoint(tmp_path / "ant.safetensors", "ant")
    commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    distances = client.inbox(Float32, "/sero/uncertainty_distance", EVERY_STATE_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 50)
    launch("sim_bridge.sim_bridge_node", ros=client, task="ant", lockstep=True)
    monitor = launch("sero_ros.nodes.ood_monitor_node", ros=client, task="ant", checkpoint=str(checkpoint))
    policy = launch("sero_ros.nodes.policy_node", ros=client, task="ant", checkpoint=str(checkpoint),
                    initial_mode="retraining", sync_updates=True, batch_size=32, learning_starts=32,
                    in_distribution_exit_s=0.0, save_on_shutdown=False, diagnostics_period_s=0.25)
    try:
        commands.wait(lambda msg: True, after=100, timeout=START_TIMEOUT)
        distances.wait(timeout=START_TIMEOUT)
    except TimeoutError:
        raise TimeoutError(f"--- policy\n{policy.output()}\n--- monitor\n{monitor.output()}") from None
    assert {len(msg.data) for msg in commands.messages} == {get_task("ant").spec.action_size}
    values = wait_diagnostics(diagnostics, POLICY, lambda v, _: int(v["online_updates"]) > 100,
                              after=len(diagnostics), timeout=60.0)
    assert values["mode"] == "retraining" and values["bad_states"] == "0" and values["stale"] == "False"
    assert float(values["update_to_data"]) >= 0.95, values
    assert int(values["held_states"]) > 0, values
    monitor_values = wait_diagnostics(diagnostics, "ood_monitor_node", lambda v, _: int(v["published"]) > 100)
    assert monitor_values["bad_states"] == "0", monitor_values


def test_the_automatic_switch_waits_for_ood_confirm_states_in_a_row(ros_domain, launch) -> None:
    """States published by the test itself (no simulator, non-episodic): two far-OOD states
    between normal ones never switch; the third in a row does, and only then.

    The shipped policy, not the test's quickly trained one: that one's d^u of the resting
    state jumps to 1 in about 0.5 % of the MC-dropout draws (hidden units that hardly varied
    in its 1500 training states), so a normal state could complete a run of three."""
    client = ros_domain()
    checkpoint = shipped_checkpoint("half_cheetah")
    sim = Simulation(TASK.spec)
    agent, _ = Agent.load(checkpoint, TASK.spec.name, TASK.spec.obs_size, TASK.spec.action_size)
    estimator = agent.uncertainty_estimator()
    normal = (sim.init_qpos, sim.init_qvel)
    far_ood = (sim.init_qpos, np.full_like(sim.init_qvel, 40.0))   # spinning fast: d^u saturates
    for (qpos, qvel), low in ((normal, True), (far_ood, False)):
        distances = [float(estimator(torch.as_tensor(TASK.observation(qpos, qvel)))) for _ in range(50)]
        assert (max(distances) < 0.2) if low else (min(distances) > 0.9), distances  # precondition
    modes = client.inbox(String, "/sero/mode", LATCHED_QOS)
    commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    flags = client.inbox(Bool, "/sero/is_ood", EVERY_STATE_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 50)
    policy = launch("sero_ros.nodes.policy_node", ros=client, task="half_cheetah", checkpoint=str(checkpoint),
                    reset_service="", ood_confirm_states=3, save_on_shutdown=False, diagnostics_period_s=0.2)
    # The monitor runs the same rule with the same settings: its flag rises on the same state.
    monitor = launch("sero_ros.nodes.ood_monitor_node", ros=client, task="half_cheetah",
                     checkpoint=str(checkpoint), ood_confirm_states=3, diagnostics_period_s=0.2)
    publisher = client.publisher(JointState, "/joint_states", timeout=START_TIMEOUT)
    try:
        modes.wait(lambda msg: msg.data == "task", timeout=START_TIMEOUT)
        client.spin_until(lambda: "monitoring" in monitor.output(), START_TIMEOUT, "the monitor's start")
        # Both matched: every state published from now on reaches both (their counts are judged).
        client.spin_until(lambda: publisher.get_subscription_count() >= 2, START_TIMEOUT,
                          "the policy's and the monitor's subscriptions")
    except TimeoutError:
        raise TimeoutError(policy.output() + monitor.output()) from None
    stamps = iter(range(1, 1000))
    published = [0]

    def answer(state) -> None:
        """Publish one state and wait for the command that answers it."""
        sim.reset(*state)
        stamp = next(stamps) * 50_000_000
        joint_state, _ = state_messages(sim, to_stamp(stamp * 1e-9))
        for _ in range(int(START_TIMEOUT / 0.5)):   # a retry, should the answer be slow
            publisher.publish(joint_state)
            published[0] += 1
            try:
                commands.wait(lambda msg: answered_stamp(msg) == stamp, timeout=0.5, after=0)
                return
            except TimeoutError:
                continue
        raise TimeoutError(f"no command for the state stamped {stamp}")

    def nothing_switched_yet() -> None:
        """Each node's report once it has taken every state published so far (a repeat counts
        as one more): no switch, no state flagged."""
        count = published[0]
        values = wait_diagnostics(diagnostics, POLICY, lambda v, _: int(v["states"]) >= count, timeout=10.0)
        assert values["switches"] == "0" and values["mode"] == "task", values
        watched = wait_diagnostics(diagnostics, "ood_monitor_node", lambda v, _: int(v["states"]) >= count,
                                   timeout=10.0)
        assert watched["ood_states"] == "0" and watched["is_ood"] == "False", watched
        assert [msg.data for msg in modes.messages] == ["task"]
        assert not any(msg.data for msg in flags.messages), "the monitor's flag rose early"

    for sequence in ([normal] * 3, [far_ood] * 2, [normal], [far_ood] * 2, [normal]):
        for state in sequence:
            answer(state)
    nothing_switched_yet()
    answer(far_ood)
    answer(far_ood)
    nothing_switched_yet()
    answer(far_ood)   # the third in a row
    modes.wait(lambda msg: msg.data == "retraining", timeout=5.0)
    flags.wait(lambda msg: msg.data, timeout=5.0)


def test_unstamped_states_are_answered_and_learned_from(ros_domain, launch, checkpoint) -> None:
    """A driver that leaves the stamp at 0: the same state published again and again (a
    robot standing still) is a new state every time, answered by an untagged command and,
    in retraining, stored as a transition; the node says once that states are unstamped."""
    client = ros_domain()
    commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 50)
    policy = launch("sero_ros.nodes.policy_node", ros=client, task="half_cheetah", checkpoint=str(checkpoint),
                    reset_service="", initial_mode="retraining", in_distribution_exit_s=0.0,
                    learning_starts=100_000, save_on_shutdown=False, diagnostics_period_s=0.25)
    sim = Simulation(TASK.spec)
    still, _ = state_messages(sim, to_stamp(0.0))
    client.publisher(JointState, "/joint_states", timeout=START_TIMEOUT)   # the node is up (slow under load)
    for _ in range(int(START_TIMEOUT / 0.5)):    # the first states may go out before matching
        client.publish(JointState, "/joint_states", still)
        try:
            commands.wait(timeout=0.5)
            break
        except TimeoutError:
            continue
    else:
        raise TimeoutError(f"no command for an unstamped state\n{policy.output()}")
    client.spin_for(0.3)   # answers to the retries above
    for _ in range(10):
        after = len(commands)
        client.publish(JointState, "/joint_states", still)
        commands.wait(after=after, timeout=5.0)   # one command for each, however alike
    assert all(answered_stamp(msg) is None for msg in commands.messages)
    values = wait_diagnostics(diagnostics, POLICY, lambda v, _: int(v["states"]) >= 11, after=len(diagnostics))
    assert int(values["commands"]) == int(values["states"]) == int(values["unstamped_states"]), values
    assert values["resent"] == "0" and values["mode"] == "retraining", values
    assert int(values["transitions"]) == int(values["states"]) - 1, values
    assert "unstamped" in values["last_warning"], values
    assert policy.output().count("states arrive unstamped") == 1, policy.output()
    assert policy.stop(signal.SIGINT, timeout=20.0) == 0


def test_a_failed_periodic_save_is_a_warning_and_retraining_goes_on(ros_domain, launch, checkpoint,
                                                                     tmp_path) -> None:
    """The save path's folder becomes a regular file once the node runs (a save path bad from
    the start is refused at start): every periodic save fails. The node warns (log,
    /diagnostics) and keeps retraining; no file appears."""
    client = ros_domain()
    blocker = tmp_path / "saves"
    blocker.mkdir()
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 50)
    launch("sim_bridge.sim_bridge_node", ros=client, task="half_cheetah", lockstep=True)
    policy = launch("sero_ros.nodes.policy_node", ros=client, task="half_cheetah", checkpoint=str(checkpoint),
                    save_path=str(blocker / "online.safetensors"), save_every_updates=5, retraining_enabled=False,
                    batch_size=32, learning_starts=32, in_distribution_exit_s=0.0, save_on_shutdown=False,
                    diagnostics_period_s=0.25)
    try:
        wait_diagnostics(diagnostics, POLICY, lambda v, _: v["mode"] == "task", timeout=START_TIMEOUT)
        blocker.rmdir()   # task mode learns nothing, so nothing was saved there yet
        blocker.write_text("")
        response = client.call(SetBool, "/sero/set_retraining", SetBool.Request(data=True))
        assert response.success, response.message
        failed = wait_diagnostics(diagnostics, POLICY, lambda v, _: int(v["save_failures"]) >= 2,
                                  timeout=START_TIMEOUT + 60.0)
    except TimeoutError:
        raise TimeoutError(policy.output()) from None
    assert failed["mode"] == "retraining" and failed["last_error"] == "", failed
    assert failed["_level"] == "1" and "periodic save failed" in failed["_message"], failed
    assert "periodic save to" in failed["last_warning"], failed
    updates = int(failed["online_updates"])
    later = wait_diagnostics(diagnostics, POLICY, lambda v, _: int(v["online_updates"]) > updates + 20,
                             after=len(diagnostics), timeout=60.0)
    assert later["mode"] == "retraining" and int(later["save_failures"]) > int(failed["save_failures"]), later
    output = policy.output()
    assert "retraining goes on" in output and "learner failed" not in output, output
    assert sorted(tmp_path.iterdir()) == [blocker] and blocker.read_text() == ""
    assert policy.stop(signal.SIGINT, timeout=20.0) == 0


def test_retraining_starts_fresh_and_updates_only_after_the_random_steps(ros_domain, launch, checkpoint,
                                                                         tmp_path) -> None:
    """The study's start over ROS: only the actor carries over (the saved learner counts its
    updates and Adam steps from 0, not from the trained checkpoint's), and no update runs
    before ``random_steps`` transitions are in."""
    client = ros_domain()
    trained_updates = Agent.load(checkpoint, TASK.spec.name, TASK.spec.obs_size, TASK.spec.action_size)[1].updates
    assert trained_updates > 0   # precondition: a kept learner would count on from here
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 200)
    save_path = tmp_path / "online.safetensors"
    launch("sim_bridge.sim_bridge_node", ros=client, task="half_cheetah", lockstep=True)
    policy = launch("sero_ros.nodes.policy_node", ros=client, task="half_cheetah", checkpoint=str(checkpoint),
                    initial_mode="retraining", sync_updates=True, batch_size=32, learning_starts=32,
                    random_steps=300, in_distribution_exit_s=0.0, save_path=str(save_path),
                    save_every_updates=0, diagnostics_period_s=0.1, max_episode_steps=100_000)
    try:
        learning = wait_diagnostics(diagnostics, POLICY, lambda v, _: int(v["online_updates"]) >= 20,
                                    timeout=START_TIMEOUT + 30.0)
    except TimeoutError:
        raise TimeoutError(policy.output()) from None
    seen = [values for values in (diagnostic_values(status) for array in diagnostics.messages
                                  for status in array.status if status.name.startswith(POLICY))]
    during_random_phase = [v for v in seen if 0 < int(v["transitions"]) < 300]
    assert during_random_phase, seen   # reports every 0.1 s: some came while the 300 random steps ran
    assert all(int(v["online_updates"]) == 0 for v in during_random_phase), seen
    assert int(learning["transitions"]) >= 300, learning
    assert policy.stop(signal.SIGINT, timeout=30.0) == 0
    header, tensors = load_checkpoint(save_path, "half_cheetah")
    assert 20 <= header.updates < trained_updates
    assert int(tensors["optimizer.0.step"].item()) == header.updates   # a new Adam


def test_a_managed_policy_controls_only_while_active(ros_domain, launch, checkpoint, tmp_path) -> None:
    """autostart false: unconfigured until the lifecycle services say; configure loads the
    checkpoint (no command, no mode yet), activate starts control and publishes the mode,
    deactivate sends one zero command and answers no more, cleanup saves what was learned;
    configure and activate again work."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    client = ros_domain()
    save = tmp_path / "managed.safetensors"
    policy = launch("sero_ros.nodes.policy_node", ros=client, task="half_cheetah", checkpoint=str(checkpoint),
                    reset_service="", autostart=False, initial_mode="retraining", learning_starts=16,
                    batch_size=16, save_path=str(save), in_distribution_exit_s=0.0)
    commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    modes = client.inbox(String, "/sero/mode", LATCHED_QOS)
    state = lambda: client.call(GetState, "/policy_node/get_state", timeout=START_TIMEOUT).current_state.label  # noqa: E731

    def change(transition: int) -> None:
        assert client.call(ChangeState, "/policy_node/change_state",
                           ChangeState.Request(transition=Transition(id=transition)), timeout=30.0).success, \
            policy.output()

    sim = Simulation(TASK.spec)
    stamps = iter(range(1, 100_000))

    def answered(timeout: float = 2.0, sent: set[int] | None = None) -> bool:
        """A new state published: answered (it, or one of ``sent``) within ``timeout``?"""
        stamp = to_stamp(next(stamps) * 0.05)
        sent = set() if sent is None else sent
        sent.add(stamp.sec * 10**9 + stamp.nanosec)
        msg, _ = state_messages(sim, stamp)
        client.publish(JointState, "/joint_states", msg)
        try:
            commands.wait(lambda m: answered_stamp(m) in sent, timeout=timeout, after=0)
            return True
        except TimeoutError:
            return False

    def answers_again(within: float = 30.0) -> bool:
        """A new state every 0.5 s until one is answered (the check that it answers; that it
        does not is ``answered``'s one try): just after a transition the test's publisher may
        still count a subscription that is gone, and its one message go there."""
        sent: set[int] = set()
        deadline = time.monotonic() + within
        while time.monotonic() < deadline:
            if answered(timeout=0.5, sent=sent):
                return True
        return False

    assert state() == "unconfigured"
    refused = client.call(Trigger, "/sero/save_checkpoint", timeout=START_TIMEOUT)
    assert not refused.success and refused.message.startswith("not configured"), refused
    change(Transition.TRANSITION_CONFIGURE)
    assert state() == "inactive" and not answered()
    assert len(modes) == 0   # a mode message means "acting" (sero demo's clock starts on it)
    change(Transition.TRANSITION_ACTIVATE)
    assert state() == "active" and answers_again()
    assert modes.wait(timeout=5.0).data == "retraining"
    for _ in range(40):   # transitions to learn from (16 before updates start)
        answered()
    before = len(commands)
    change(Transition.TRANSITION_DEACTIVATE)
    commands.wait(after=before, timeout=5.0)
    assert np.all(np.asarray(commands.messages[before].data) == 0.0)   # one zero command
    assert not answered()
    change(Transition.TRANSITION_CLEANUP)
    assert state() == "unconfigured"
    client.spin_until(lambda: "saved" in policy.output() or save.exists(), 10.0, "the save at cleanup")
    assert load_checkpoint(save)[0].updates > 0
    change(Transition.TRANSITION_CONFIGURE)
    change(Transition.TRANSITION_ACTIVATE)
    assert answers_again()


def test_a_refused_configure_leaves_nothing_on_the_graph(ros_domain, launch, tmp_path) -> None:
    """A configure that fails (here: a missing checkpoint) leaves the managed node unconfigured
    with none of its publishers or side nodes, however often it is tried."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    client = ros_domain()
    policy = launch("sero_ros.nodes.policy_node", ros=client, task="half_cheetah", autostart=False,
                    learner="remote", checkpoint=str(tmp_path / "missing.safetensors"))
    for _ in range(2):
        assert not client.call(ChangeState, "/policy_node/change_state", ChangeState.Request(
            transition=Transition(id=Transition.TRANSITION_CONFIGURE)), timeout=START_TIMEOUT).success
    assert "configure failed" in policy.output() and "missing.safetensors" in policy.output(), policy.output()
    client.spin_for(0.5)   # the graph's view of destroyed entities
    publishers = {topic: client.node.count_publishers(topic)
                  for topic in ("/effort_controller/commands", "/sero/mode", "/sero/transitions")}
    assert publishers == dict.fromkeys(publishers, 0), publishers
    assert not [name for name in client.node.get_node_names() if name.startswith("policy_node_")]
    assert "Traceback" not in policy.output()
