"""Reliability of the running stack: real node processes, real signals, real files.

- Faults (one stack, tests in file order): kill -9 the sim bridge (policy and monitor stay
  up, report the stale input, learning pauses), bad joint states while it is down (no
  command, no d^u, nothing stored, ERROR), the sim started again (learning resumes), kill -9
  the monitor (the policy keeps controlling on its own d^u and reports the silent monitor).
- A learner exception in a real policy_node: a resume file whose replay buffer holds
  absurd (finite) rewards makes the first update's critic loss overflow; the node goes back
  to task mode with the last good weights, says so in /diagnostics and the log, and does
  not save the damaged state over the good file.
- Crash-safe retraining: rounds of resume -> retrain with frequent saves -> kill -9 (in the
  middle of a save, just after one, at random moments); after each kill the save file
  loads, and the next node resumes with exactly its update count and buffer size.
- Startup with a truncated checkpoint or parameters of the wrong type or out of range:
  exit non-zero with the reason. Two save requests at once: the second is refused.
- SIGINT and SIGTERM end each of the three nodes within 2 s, exit code 0, no traceback,
  the policy's learning state saved.
"""
from __future__ import annotations

import hashlib
import os
import random
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from ros_helpers import Inbox, RosClient
from sero_helpers import tiny_checkpoint, wait_diagnostics, wait_settled
from sero_ros.core.agent import Agent
from sero_ros.core.checkpoint import read_header, stale_temporaries
from sero_ros.core.methods import method_config
from sero_ros.core.replay import ReplayBuffer
from sero_ros.nodes.node_support import EVERY_STATE_QOS
from sero_ros.nodes.ros_conversions import joint_state_msg, to_stamp
from sero_ros.tasks import get_task
from sero_ros.tools.processes import NodeProcess

POLICY, MONITOR, SIM = "policy_node", "ood_monitor_node", "sim_bridge"
MODULES = {POLICY: "sero_ros.nodes.policy_node", MONITOR: "sero_ros.nodes.ood_monitor_node",
           SIM: "sim_bridge.sim_bridge_node"}
TASK = "half_cheetah"
SPEC = get_task(TASK).spec
JOINTS = ("rootx", "rootz", "rooty", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
START_TIMEOUT = 60.0
STALE_S = 0.5
SHUTDOWN_S = 2.0
STOP_TIMEOUT_S = 20.0
"""How long a test that only needs the node stopped waits (the 2 s deadline is the serial test's)."""
SMALL_LEARNER = dict(batch_size=32, learning_starts=32, diagnostics_period_s=0.2,
                     in_distribution_exit_s=0.0, max_episode_steps=100_000)
"""Small updates, no automatic return to task, no time-limit resets: learning runs steadily."""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory)


def diagnostics_of(inbox: Inbox[DiagnosticArray], node: str, predicate=lambda v: True,
                   timeout: float = 20.0) -> dict[str, str]:
    """The first /diagnostics values of ``node`` from now on that satisfy ``predicate``."""
    return wait_diagnostics(inbox, node, lambda values, _: predicate(values), timeout=timeout,
                            after=len(inbox))


def explain(*processes: NodeProcess) -> str:
    return "\n".join(f"--- {p.module} (running: {p.running()})\n{p.output()}" for p in processes)


def wait_output(client: RosClient, process: NodeProcess, text: str, timeout: float = 5.0) -> None:
    client.spin_until(lambda: text in process.output(), timeout, f"{text!r} in the log of {process.module}")


def kill_9(process: NodeProcess) -> None:
    os.kill(process.pid, signal.SIGKILL)
    assert process.wait(10.0) == -signal.SIGKILL


def resume_file(path: Path, checkpoint: Path, rows: int, task_reward: float | None = None) -> Path:
    """A retraining save of the tiny policy with ``rows`` made-up transitions (rewards
    ``task_reward`` when given)."""
    agent, _ = Agent.load(checkpoint, TASK, SPEC.obs_size, SPEC.action_size)
    agent.begin_retraining(method_config("sero-oc", SPEC.aux_coef, SPEC.upc_coef))
    rng = np.random.default_rng(0)
    column = lambda *shape: rng.standard_normal((rows, *shape)).astype(np.float32)  # noqa: E731
    replay = ReplayBuffer(SPEC.obs_size, SPEC.action_size, rows)
    replay.load_state_dict({
        "obs": column(SPEC.obs_size) * 0.1, "action": np.tanh(column(SPEC.action_size)),
        "next_obs": column(SPEC.obs_size) * 0.1,
        "task_reward": column() if task_reward is None else np.full(rows, task_reward, np.float32),
        "terminated": np.zeros(rows, np.float32), "in_distribution": np.ones(rows, np.float32),
        "uncertainty": np.full(rows, 0.1, np.float32), "next_uncertainty": np.full(rows, 0.1, np.float32)})
    return agent.save(path, "sero-oc", replay, extra={"online": True})


def load_save(path: Path) -> tuple[Agent, int, int]:
    """The agent of a save file, its update count and its buffer size (fails if damaged)."""
    replay = ReplayBuffer(SPEC.obs_size, SPEC.action_size, 1_000_000)
    agent, header = Agent.load(path, TASK, SPEC.obs_size, SPEC.action_size, replay=replay)
    for module in (agent.policy, agent.critic, agent.learner.target_critic):
        assert all(bool(torch.isfinite(p).all()) for p in module.parameters()), path
    return agent, header.updates, len(replay)


# --- faults: sim bridge and monitor killed ---------------------------------------------------
@pytest.fixture(scope="class")
def stack(ros, launch, checkpoint, tmp_path_factory):
    inboxes = dict(commands=ros.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS),
                   distances=ros.inbox(Float32, "/sero/uncertainty_distance", EVERY_STATE_QOS),
                   diagnostics=ros.inbox(DiagnosticArray, "/diagnostics", 50))
    sim = launch(MODULES[SIM], task=TASK, lockstep=True)
    monitor = launch(MODULES[MONITOR], task=TASK, checkpoint=str(checkpoint), diagnostics_period_s=0.2,
                     stale_timeout_s=STALE_S)
    policy = launch(MODULES[POLICY], task=TASK, checkpoint=str(checkpoint), initial_mode="retraining",
                    stale_timeout_s=STALE_S, save_on_shutdown=False,
                    save_path=str(tmp_path_factory.mktemp("faults") / "online.safetensors"), **SMALL_LEARNER)
    processes = dict(sim=sim, monitor=monitor, policy=policy)
    try:
        diagnostics_of(inboxes["diagnostics"], POLICY, lambda v: int(v["online_updates"]) > 20,
                       timeout=START_TIMEOUT)
        inboxes["distances"].wait(timeout=START_TIMEOUT)
    except TimeoutError:
        raise TimeoutError(explain(*processes.values())) from None
    yield dict(processes, **inboxes, record={})
    for process in processes.values():
        process.interrupt()


class TestFaults:
    """In order, on one stack: the sim killed, bad states meanwhile, the sim back, the monitor killed."""

    def test_killed_sim_policy_and_monitor_stay_up_report_stale_and_learning_pauses(self, ros, stack) -> None:
        policy, monitor, commands, diagnostics = (stack[k] for k in ("policy", "monitor", "commands", "diagnostics"))
        sent = len(commands)
        kill_9(stack["sim"])
        stale = diagnostics_of(diagnostics, POLICY, lambda v: v["stale"] == "True", timeout=10.0)
        assert stale["_level"] == "1" and "no valid state" in stale["_message"], stale   # WARN
        monitor_stale = diagnostics_of(diagnostics, MONITOR, lambda v: v["stale"] == "True", timeout=10.0)
        assert monitor_stale["_level"] == "1" and "no valid state" in monitor_stale["_message"], monitor_stale
        # Learning pauses: once the learner's credit is spent (on a loaded machine it may take
        # a while: CI saw 2 updates left 0.5 s after stale), no update and no transition.
        paused = wait_settled(diagnostics, POLICY, period_s=SMALL_LEARNER["diagnostics_period_s"])
        ros.spin_for(1.0)
        later = diagnostics_of(diagnostics, POLICY)
        assert later["stale"] == "True" and later["mode"] == "retraining", later
        for key in ("online_updates", "transitions", "buffer_size", "commands"):
            assert later[key] == paused[key], (key, paused, later)
        # One zero command released the actuators, and it was the last one.
        after_kill = [tuple(msg.data) for msg in commands.messages[sent:]]
        zeros = [data for data in after_kill if not any(data)]
        assert len(zeros) == 1 and after_kill[-1] == zeros[0], after_kill[-5:]
        assert policy.running() and monitor.running(), explain(policy, monitor)
        wait_output(ros, policy, "no valid state for")
        wait_output(ros, monitor, "no valid state for")
        stack["record"]["paused"] = int(later["online_updates"])

    def test_bad_states_get_no_command_no_distance_nothing_stored_and_an_error(self, ros, stack) -> None:
        # The sim is down: every joint state now comes from here.
        commands, distances, diagnostics = stack["commands"], stack["distances"], stack["diagnostics"]
        good = np.zeros(len(JOINTS))
        bad = [joint_state_msg(JOINTS, [*good[:-1], float("nan")], good, None, to_stamp(1000.0)),
               joint_state_msg(JOINTS, good, [*good[:-1], float("inf")], None, to_stamp(1000.05)),
               joint_state_msg(JOINTS[:-1], good[:-1], good[:-1], None, to_stamp(1000.1)),   # joint missing
               joint_state_msg(JOINTS, good, good[:-2], None, to_stamp(1000.15))]            # wrong length
        publisher = ros.node.create_publisher(JointState, "/joint_states", EVERY_STATE_QOS)
        ros.spin_until(lambda: publisher.get_subscription_count() >= 2, 10.0, "policy and monitor subscribed")
        before = diagnostics_of(diagnostics, POLICY)
        monitor_before = diagnostics_of(diagnostics, MONITOR)
        sent, measured = len(commands), len(distances)
        for msg in bad:
            publisher.publish(msg)
        values = diagnostics_of(diagnostics, POLICY, lambda v: int(v["bad_states"]) >= int(before["bad_states"]) + 4)
        assert values["_level"] == "2" and values["_message"].startswith("bad states: JointState"), values
        monitor_values = diagnostics_of(
            diagnostics, MONITOR, lambda v: int(v["bad_states"]) >= int(monitor_before["bad_states"]) + 4)
        assert monitor_values["_level"] == "2" and "JointState" in monitor_values["last_error"], monitor_values
        ros.spin_for(0.3)
        assert len(commands) == sent, "a bad state must get no command (the actuators hold the last one)"
        assert len(distances) == measured, "a bad state must get no d^u"
        for key in ("transitions", "buffer_size", "online_updates", "commands", "states"):
            assert values[key] == before[key], (key, before, values)
        assert values["stale"] == "True", "a bad state is no valid state"
        output = stack["policy"].output()
        assert "bad state ignored (no command, nothing stored): JointState" in output
        assert "non-finite" in output or "lacks joints" in output or "names but" in output
        ros.node.destroy_publisher(publisher)

    def test_restarted_sim_brings_states_back_and_learning_resumes(self, ros, launch, stack) -> None:
        diagnostics = stack["diagnostics"]
        measured = len(stack["distances"])
        stack["sim"] = launch(MODULES[SIM], task=TASK, lockstep=True)
        try:
            back = diagnostics_of(diagnostics, POLICY, lambda v: v["stale"] == "False", timeout=START_TIMEOUT)
        except TimeoutError:
            raise TimeoutError(explain(stack["sim"], stack["policy"])) from None
        assert back["mode"] == "retraining", back
        paused = stack["record"]["paused"]
        diagnostics_of(diagnostics, POLICY, lambda v: int(v["online_updates"]) > paused + 20)
        stack["distances"].wait(after=measured, timeout=10.0)
        monitor_back = diagnostics_of(diagnostics, MONITOR, lambda v: v["stale"] == "False")
        assert "no valid state" not in monitor_back["_message"], monitor_back
        wait_output(ros, stack["policy"], "states are back")
        wait_output(ros, stack["monitor"], "states are back")

    def test_killed_monitor_policy_keeps_controlling_and_reports_the_stale_distance(self, ros, stack) -> None:
        commands, diagnostics = stack["commands"], stack["diagnostics"]
        kill_9(stack["monitor"])
        sent = len(commands)
        # 30 s: a CI run beside three busy processes once saw none within 10 s
        try:
            values = diagnostics_of(diagnostics, POLICY, lambda v: "silent" in v["_message"], timeout=30.0)
        except TimeoutError as error:   # seen once in CI: say what the stack was doing
            raise TimeoutError(f"{error}\n{explain(stack['sim'], stack['policy'])}") from None
        assert values["_level"] == "1" and "uses its own" in values["_message"], values    # WARN
        assert float(values["monitor_age_s"]) > STALE_S and values["stale"] == "False", values
        # The documented fallback: control and learning go on with the node's own d^u.
        commands.wait(after=sent + 100, timeout=20.0)
        assert all(np.all(np.isfinite(msg.data)) and len(msg.data) == SPEC.action_size
                   for msg in commands.messages[sent:])
        later = diagnostics_of(diagnostics, POLICY, lambda v: int(v["online_updates"]) > int(values["online_updates"]) + 20)
        assert later["mode"] == "retraining" and np.isfinite(float(later["uncertainty_distance"])), later
        assert later["_level"] == "1" and stack["policy"].running()


# --- a learner exception in a running policy node --------------------------------------------
def test_learner_exception_back_to_task_with_the_last_good_weights(ros_domain, launch, checkpoint,
                                                                   tmp_path) -> None:
    client = ros_domain()
    # Finite but absurd rewards: the squared TD error overflows float32 in the first update.
    save = resume_file(tmp_path / "corrupt.safetensors", checkpoint, rows=64, task_reward=1e30)
    saved_bytes = hashlib.sha256(save.read_bytes()).hexdigest()
    commands = client.inbox(Float64MultiArray, "/effort_controller/commands", EVERY_STATE_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 50)
    sim = launch(MODULES[SIM], ros=client, task=TASK, lockstep=True)
    policy = launch(MODULES[POLICY], ros=client, task=TASK, checkpoint=str(checkpoint), save_path=str(save),
                    resume=True, initial_mode="retraining", **SMALL_LEARNER)
    try:
        values = diagnostics_of(diagnostics, POLICY, lambda v: v["last_error"] != "" and v["mode"] == "task",
                                timeout=START_TIMEOUT)
    except TimeoutError:
        raise TimeoutError(explain(sim, policy)) from None
    assert values["_level"] == "2" and values["_message"].startswith("learner failed: "), values
    assert "LearnerFailure: non-finite losses" in values["last_error"], values
    assert values["policy_version"] == "0", "the acting weights must stay the last good ones (the loaded)"
    sent = len(commands)
    commands.wait(after=sent + 50, timeout=20.0)       # control goes on, in task mode
    assert all(np.all(np.isfinite(msg.data)) for msg in commands.messages[sent:])
    later = diagnostics_of(diagnostics, POLICY)
    assert later["mode"] == "task" and later["online_updates"] == values["online_updates"], later
    wait_output(client, policy, "learner failed, retraining stops, last good weights kept: ")
    wait_output(client, policy, "mode: retraining -> task (learner error")
    # The damaged learner state is not saved over the last good file.
    assert policy.stop(signal.SIGINT, timeout=STOP_TIMEOUT_S) == 0
    assert "not saved on shutdown: the learner failed" in policy.output()
    assert hashlib.sha256(save.read_bytes()).hexdigest() == saved_bytes
    sim.stop(signal.SIGINT)


# --- crash-safe retraining: kill -9 at any moment -------------------------------------------
def _wait_file(predicate, timeout: float, what: str, process: NodeProcess) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {what} within {timeout} s\n{explain(process)}")
        if not process.running():
            raise AssertionError(f"{process.module} ended\n{process.output()}")
        time.sleep(0.001)


def _two_saves_at_once(client: RosClient) -> list[Trigger.Response]:
    service = client.node.create_client(Trigger, "/sero/save_checkpoint")
    try:
        client.spin_until(service.service_is_ready, 10.0, "the save service")
        futures = [service.call_async(Trigger.Request()) for _ in range(2)]
        client.spin_until(lambda: all(f.done() for f in futures), 30.0, "both save responses")
        return [f.result() for f in futures]
    finally:
        client.node.destroy_client(service)


def test_kill_9_at_any_moment_leaves_the_last_save_loadable_and_resume_continues(
        ros_domain, launch, checkpoint, tmp_path) -> None:
    client = ros_domain()
    save = resume_file(tmp_path / "online.safetensors", checkpoint, rows=150_000)  # ~27 MB: saves take a while
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 50)
    sim = launch(MODULES[SIM], ros=client, task=TASK, lockstep=True)
    seed = random.randrange(2**32)
    rng = random.Random(seed)
    moments = ["mid-save", "random", "after a save", "random", "mid-save"]
    _, updates, rows = load_save(save)
    for round_, moment in enumerate([*moments, "check only"]):
        policy = launch(MODULES[POLICY], ros=client, task=TASK, checkpoint=str(checkpoint), save_path=str(save),
                        resume=True, save_every_updates=5, retraining_enabled=False, **SMALL_LEARNER)
        try:   # task mode (the killed node's last words were in retraining): nothing learns yet,
            # so the counters are exactly the file's
            values = diagnostics_of(diagnostics, POLICY, lambda v: v["mode"] == "task", timeout=START_TIMEOUT)
        except TimeoutError:
            raise TimeoutError(explain(sim, policy)) from None
        assert (int(values["updates"]), int(values["buffer_size"])) == (updates, rows), (moment, seed, values)
        assert values["online_updates"] == "0"
        assert f"resumed: {updates} updates, {rows} transitions" in policy.output()
        assert not stale_temporaries(save), "the temporary file of a cut-off save is removed at start"
        if moment == "check only":
            assert policy.stop(signal.SIGTERM, timeout=STOP_TIMEOUT_S) == 0
            break
        if round_ == 0:
            responses = _two_saves_at_once(client)
            assert [r.success for r in responses] == [True, False], [r.message for r in responses]
            assert responses[0].message == f"saved {save}"
            assert responses[1].message == "a save is already running; try again when it has finished"
        assert client.call(SetBool, "/sero/set_retraining", SetBool.Request(data=True)).message == "retraining"
        # A periodic save of this run has completed: the file has moved on.
        _wait_file(lambda: read_header(save).updates > updates, 30.0, "periodic save", policy)
        if moment == "mid-save":
            _wait_file(lambda: stale_temporaries(save), 30.0, "save in progress", policy)
        elif moment == "after a save":
            mark = save.stat().st_mtime_ns
            _wait_file(lambda: save.stat().st_mtime_ns != mark, 30.0, "next save", policy)
        else:
            time.sleep(rng.uniform(0.0, 1.0))   # the moment of the kill, not a wait for something
        in_progress = bool(stale_temporaries(save))
        kill_9(policy)
        if moment == "mid-save":
            assert in_progress, "killed while the save's temporary file existed"
        _, saved_updates, saved_rows = load_save(save)      # the last complete save loads
        assert saved_updates > updates and saved_rows >= rows, (moment, seed)
        updates, rows = saved_updates, saved_rows
    sim.stop(signal.SIGINT)


# --- bad startup -----------------------------------------------------------------------------
def test_bad_checkpoint_or_parameters_end_the_node_at_start_with_the_reason(ros_domain, launch, checkpoint,
                                                                            tmp_path) -> None:
    client = ros_domain()
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(checkpoint.read_bytes()[: checkpoint.stat().st_size // 2])
    good = dict(task=TASK, checkpoint=str(checkpoint))
    cases = {
        "truncated checkpoint": (POLICY, dict(good, checkpoint=str(truncated)), "truncated checkpoint"),
        "truncated resume file": (POLICY, dict(good, save_path=str(truncated), resume=True), "truncated checkpoint"),
        "wrong type": (POLICY, dict(good, batch_size="many"), "batch_size"),
        "out of range": (POLICY, dict(good, uncertainty_threshold=1.5), "uncertainty_threshold"),
        "monitor out of range": (MONITOR, dict(good, mc_samples=1), "mc_samples"),
        "monitor wrong type": (MONITOR, dict(good, stale_timeout_s="soon"), "stale_timeout_s"),
    }
    processes = {name: launch(MODULES[node], ros=client, **params) for name, (node, params, _) in cases.items()}
    for name, process in processes.items():
        code = process.wait(START_TIMEOUT)
        output = process.output()
        assert code != 0, f"{name}: exit code 0\n{output}"
        assert cases[name][2] in output, f"{name}: the reason is not named\n{output}"
        assert "Traceback" not in output, f"{name}\n{output}"


# --- clean shutdown --------------------------------------------------------------------------
@pytest.mark.serial
def test_sigint_and_sigterm_end_each_node_within_2_s_cleanly_and_the_policy_saves(
        ros_domain, launch, checkpoint, tmp_path) -> None:
    stacks = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        client = ros_domain()
        save = tmp_path / f"{sig.name}.safetensors"
        stacks[sig] = dict(client=client, save=save,
                           diagnostics=client.inbox(DiagnosticArray, "/diagnostics", 50),
                           nodes={POLICY: launch(MODULES[POLICY], ros=client, task=TASK, checkpoint=str(checkpoint),
                                                 initial_mode="retraining", save_path=str(save), **SMALL_LEARNER),
                                  MONITOR: launch(MODULES[MONITOR], ros=client, task=TASK,
                                                  checkpoint=str(checkpoint), diagnostics_period_s=0.2),
                                  SIM: launch(MODULES[SIM], ros=client, task=TASK, lockstep=True)})
    for sig, stack in stacks.items():   # all up: the policy learns, the monitor measures
        try:
            diagnostics_of(stack["diagnostics"], POLICY, lambda v: int(v["online_updates"]) > 10,
                           timeout=START_TIMEOUT)
            diagnostics_of(stack["diagnostics"], MONITOR, lambda v: int(v["published"]) > 10)
        except TimeoutError:
            raise TimeoutError(explain(*stack["nodes"].values())) from None
    times = {}
    for sig, stack in stacks.items():
        for name, process in stack["nodes"].items():    # the policy first: it is learning
            started = time.monotonic()
            code = process.stop(sig, timeout=SHUTDOWN_S)  # TimeoutError past 2 s
            times[f"{name} {sig.name}"] = round(time.monotonic() - started, 3)
            output = process.output()
            assert code == 0, f"{name} {sig.name}: exit code {code}\n{output}"
            assert "Traceback" not in output, f"{name} {sig.name}\n{output}"
        assert f"saved {stack['save']}" in stack["nodes"][POLICY].output()
        _, updates, rows = load_save(stack["save"])
        assert updates > 10 and rows >= 32, (sig.name, updates, rows)
    print("shutdown times (s):", times)
    assert max(times.values()) < SHUTDOWN_S, times
