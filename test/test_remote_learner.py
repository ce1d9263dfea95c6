"""RemoteLearner (sero_ros.runtime.remote): the policy side of a learner in another process,
no ROS. Transitions go out numbered, progress and weights come in; a silent learner never
holds the loop, and foreign weights never reach the acting policy."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from sero_ros.core.agent import Agent, AgentSpec
from sero_ros.core.checkpoint import load_checkpoint
from sero_ros.core.methods import method_config
from sero_ros.core.networks import GaussianPolicy
from sero_ros.core.wire import (LearnerProgress, WeightsHeader, WireError, decode_transition, encode_weights,
                                transition_label)
from sero_ros.runtime.remote import RemoteLearner

TASK, OBS, ACT, HIDDEN = "half_cheetah", 2, 1, 8
OBSERVATION = np.array([0.3, -0.2], dtype=np.float32)


CONFIG = method_config("sero-oc", 3.0, 0.5, batch_size=16)


def make_agent(seed: int = 0) -> Agent:
    """A tiny agent to act only, in its retraining phase (pi_org set), as the policy node's
    assembly builds it. No dropout, so that a deterministic action is a function of the weights alone."""
    torch.manual_seed(seed)
    agent = Agent(AgentSpec(TASK, OBS, ACT, hidden_size=HIDDEN, dropout_p=0.0, mc_samples=2),
                  method_config("sac", 0.0, 0.0, batch_size=16), sigma_max=torch.ones(HIDDEN), learning=False)
    agent.freeze_policy_org()
    return agent


class Sent(list):
    """What ``send`` got: the encoded arrays, decoded on demand."""

    def transitions(self):
        return [decode_transition(values, transition_label(TASK), TASK, OBS, ACT, action_low=np.array([-1.0]),
                                  action_high=np.array([1.0])) for values in self]


def make_remote(silence_s: float = 5.0, **options) -> tuple[RemoteLearner, Sent]:
    sent = Sent()
    return RemoteLearner(make_agent(), sent.append, CONFIG, silence_s=silence_s, **options), sent


def add(remote: RemoteLearner, reward: float = 0.0, obs=(0.1, 0.2)) -> None:
    remote.add_transition(np.array(obs), np.array([0.5]), np.array([0.3, 0.4]), reward, False, True, 0.25, 0.5)


def progress(acknowledged: int, buffer_size: int = 0, updates: int = 0, alpha: float = 1.0,
             failed: bool = False) -> LearnerProgress:
    return LearnerProgress(acknowledged, buffer_size, updates, policy_version=0, alpha=alpha, failed=failed)


def new_policy() -> GaussianPolicy:
    """Weights other than the remote's own (another seed), as a learner would send them."""
    return make_agent(seed=1).policy


def weights_payload(policy: GaussianPolicy, task: str = TASK, policy_version: int = 7,
                    hidden_size: int = HIDDEN) -> bytes:
    return encode_weights(policy, WeightsHeader(task, OBS, ACT, hidden_size, policy_version, updates=40))


def state(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: tensor.clone() for name, tensor in policy.state_dict().items()}


def assert_same_tensors(actual: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> None:
    assert set(actual) == set(expected)
    for name, tensor in expected.items():
        assert torch.equal(actual[name], tensor), name


# --- transitions out ---------------------------------------------------------------------
def test_transitions_are_sent_numbered_from_1_in_the_wire_layout() -> None:
    remote, sent = make_remote()
    for reward in (1.0, 2.0, 3.0):
        add(remote, reward)
    transitions = sent.transitions()
    assert [t.sequence for t in transitions] == [1, 2, 3]
    assert [t.task_reward for t in transitions] == [1.0, 2.0, 3.0]
    first = transitions[0]
    assert first.obs.tolist() == [0.1, 0.2] and first.action.tolist() == [0.5]
    assert first.next_obs.tolist() == [0.3, 0.4]
    assert (first.terminated, first.in_distribution, first.uncertainty, first.next_uncertainty) == \
        (False, True, 0.25, 0.5)
    assert remote.counts["transitions_sent"] == 3 and remote.stats().stored == 3


@pytest.mark.parametrize("reward, obs", [(0.0, (float("nan"), 0.2)), (float("inf"), (0.1, 0.2))],
                         ids=["nan obs", "inf reward"])
def test_a_non_finite_transition_raises_and_sends_nothing(reward: float, obs) -> None:
    remote, sent = make_remote()
    with pytest.raises(ValueError, match="non-finite"):
        add(remote, reward, obs)
    assert sent == [] and remote.counts["transitions_sent"] == 0 and remote.buffer_size == 0
    add(remote)   # the refused one used no sequence number
    assert [t.sequence for t in sent.transitions()] == [1]


# --- behind / caught up ------------------------------------------------------------------
def test_behind_only_while_enabled_and_a_sent_transition_is_unacknowledged() -> None:
    remote, _ = make_remote()
    remote.set_enabled(True)
    assert not remote.behind()                      # nothing sent yet
    add(remote)
    assert remote.behind()                          # 1 sent, 0 acknowledged
    remote.set_enabled(False)
    assert not remote.behind() and remote.enabled is False   # task mode: never held
    remote.set_enabled(True)
    add(remote)
    remote.on_progress(progress(1))
    assert remote.behind()                          # 2 sent, 1 acknowledged
    remote.on_progress(progress(2))
    assert not remote.behind()
    assert remote.wait_until_caught_up(timeout_s=0.0) is True


def test_waiting_for_an_unacknowledged_transition_times_out_false() -> None:
    remote, _ = make_remote()
    remote.set_enabled(True)
    add(remote)
    start = time.monotonic()
    assert remote.wait_until_caught_up(timeout_s=0.1) is False
    assert time.monotonic() - start >= 0.09 and remote.behind()


def test_progress_from_another_thread_wakes_a_waiting_loop() -> None:
    remote, _ = make_remote()
    remote.set_enabled(True)
    add(remote)

    def acknowledge() -> None:
        time.sleep(0.1)
        remote.on_progress(progress(1))

    transport = threading.Thread(target=acknowledge)
    start = time.monotonic()
    transport.start()
    caught_up = remote.wait_until_caught_up(timeout_s=5.0)
    waited = time.monotonic() - start
    transport.join()
    assert caught_up is True and not remote.behind()
    assert 0.09 <= waited < 2.0   # it did wait for the acknowledgement, and woke on it, not at the timeout


def test_stop_from_another_thread_releases_a_waiting_loop() -> None:
    remote, _ = make_remote()
    remote.set_enabled(True)
    add(remote)
    stopper = threading.Timer(0.1, remote.stop)
    start = time.monotonic()
    stopper.start()
    assert remote.wait_until_caught_up(timeout_s=5.0) is True
    assert time.monotonic() - start < 2.0
    stopper.join()


def test_a_silent_learner_never_holds_the_loop_and_is_heard_again_on_progress() -> None:
    remote, _ = make_remote(silence_s=0.2)
    remote.set_enabled(True)
    remote.start()   # a learner gets silence_s from here to show up
    add(remote)
    add(remote)
    assert remote.behind() and not remote.silent()
    time.sleep(0.3)
    assert remote.silent() and not remote.behind()
    assert remote.wait_until_caught_up(timeout_s=0.0) is True
    remote.on_progress(progress(1))   # heard again, and 2 is still owed
    assert not remote.silent() and remote.behind()


def test_good_weights_count_as_hearing_from_the_learner() -> None:
    remote, _ = make_remote(silence_s=0.2)
    time.sleep(0.3)
    assert remote.silent()
    remote.on_weights(weights_payload(new_policy()))
    assert not remote.silent()


def test_an_acknowledgement_above_what_was_sent_is_not_taken_for_this_runs() -> None:
    """A learner that served an earlier run of this policy node says 500 until it has taken
    this run's first transition: the lock-step loop still waits for its own."""
    remote, _ = make_remote()
    remote.set_enabled(True)
    add(remote)
    add(remote)
    remote.on_progress(progress(500, buffer_size=600))
    assert remote.behind() and remote.wait_until_caught_up(timeout_s=0.0) is False
    assert remote.buffer_size == 602   # the two are still on their way
    remote.on_progress(progress(2, buffer_size=602))
    assert not remote.behind() and remote.buffer_size == 602


def test_an_acknowledgement_that_comes_before_send_returns_counts() -> None:
    # The transport's thread may deliver it while the control thread is still in send.
    sent = []

    def send(values: np.ndarray) -> None:
        sent.append(values)
        remote.on_progress(progress(len(sent)))

    remote = RemoteLearner(make_agent(), send, CONFIG)
    remote.set_enabled(True)
    add(remote)
    assert not remote.behind() and remote.buffer_size == 0


def test_progress_acknowledging_0_a_restarted_learner_counts_as_caught_up() -> None:
    remote, _ = make_remote()
    remote.set_enabled(True)
    for _ in range(3):
        add(remote)
    remote.on_progress(progress(0, buffer_size=10))
    assert not remote.behind() and remote.wait_until_caught_up(timeout_s=0.0) is True
    assert remote.buffer_size == 10   # nothing of the 3 is counted as still on its way
    add(remote)                       # a new one is owed again
    assert remote.behind() and remote.buffer_size == 11


def test_buffer_size_is_the_reported_size_plus_the_unacknowledged_sends() -> None:
    remote, _ = make_remote()
    for _ in range(3):
        add(remote)
    assert remote.buffer_size == 3                                 # 0 reported + 3 sent
    remote.on_progress(progress(1, buffer_size=100, updates=40, alpha=0.25))
    assert remote.buffer_size == 100 + 3 - 1 == 102
    stats = remote.stats()
    assert (stats.buffer_size, stats.stored, stats.updates, stats.alpha) == (102, 3, 40, 0.25)
    assert remote.updates == 40                                    # the learner's count, mirrored
    remote.on_progress(progress(3, buffer_size=102))
    assert remote.buffer_size == 102


# --- the learner's failure ---------------------------------------------------------------
def test_a_failed_learner_sets_error_and_is_reported_once_as_a_local_learner_would() -> None:
    failures: list[str] = []
    remote, _ = make_remote(on_error=failures.append)
    remote.set_enabled(True)
    remote.on_progress(progress(0, alpha=1.0))
    assert remote.error is None and failures == []
    remote.on_progress(progress(0, alpha=float("nan"), failed=True))
    remote.on_progress(progress(0, alpha=float("nan"), failed=True))   # the heartbeat says it again
    assert len(failures) == 1 and "learner_node's learner failed" in failures[0]
    assert "/diagnostics" in failures[0]
    assert remote.error == failures[0] and remote.stats().error == failures[0]


def test_retraining_again_on_a_learner_still_failed_is_reported_again() -> None:
    """The loop forgets a failure when it switches to retraining (a local learner retries):
    the next progress of a learner still failed ends that retraining too."""
    failures: list[str] = []
    remote, _ = make_remote(on_error=failures.append)
    remote.set_enabled(True)
    remote.on_progress(progress(0, failed=True))
    remote.set_enabled(False)   # task mode
    remote.on_progress(progress(0, failed=True))
    assert len(failures) == 1
    remote.set_enabled(True)    # retraining again
    remote.on_progress(progress(0, failed=True))
    assert len(failures) == 2


def test_a_learner_that_reports_no_failure_again_clears_error_and_a_new_one_is_reported() -> None:
    failures: list[str] = []
    remote, _ = make_remote(on_error=failures.append)
    remote.on_progress(progress(0, failed=True))
    remote.on_progress(progress(0, failed=False))   # restarted (resume) and learning
    assert remote.error is None and remote.stats().error is None
    remote.on_progress(progress(0, failed=True))
    assert len(failures) == 2 and remote.error is not None


# --- weights in --------------------------------------------------------------------------
def test_good_weights_become_the_acting_policy() -> None:
    remote, _ = make_remote()
    before = remote.act(OBSERVATION, deterministic=True)
    policy = new_policy()
    expected = policy.act(torch.as_tensor(OBSERVATION), True).numpy()
    assert not np.array_equal(before, expected)   # the two policies act differently
    remote.on_weights(weights_payload(policy, policy_version=7))
    assert np.array_equal(remote.act(OBSERVATION, deterministic=True), expected)
    assert_same_tensors(remote.acting_policy.state_dict(), policy.state_dict())
    assert remote.acting_policy is not policy    # a copy: the sender's object is not shared
    assert remote.policy_version == 7 and remote.stats().policy_version == 7
    assert remote.counts["weights_taken"] == 1 and remote.counts["weights_refused"] == 0


def test_the_acting_policy_seen_before_a_swap_is_left_as_it_was() -> None:
    remote, _ = make_remote()
    old = remote.acting_policy
    old_state = state(old)
    remote.on_weights(weights_payload(new_policy()))
    assert remote.acting_policy is not old
    assert_same_tensors(old.state_dict(), old_state)   # a control step still acting with it sees no mixture
    assert not torch.equal(remote.acting_policy.state_dict()["heads.weight"], old_state["heads.weight"])


@pytest.mark.parametrize("payload, problem", [
    (weights_payload(new_policy(), task="ant"), "weights for ant"),
    (encode_weights(GaussianPolicy(OBS, ACT, 16), WeightsHeader(TASK, OBS, ACT, 16, 7, 40)), "sizes"),
    (b"\x00" * 32, "no safetensors data"),
], ids=["another task", "another hidden size", "not safetensors"])
def test_bad_weights_are_refused_counted_and_leave_the_acting_policy(payload: bytes, problem: str) -> None:
    remote, _ = make_remote()
    remote.on_weights(weights_payload(new_policy(), policy_version=4))   # good ones first
    acting, acting_state = remote.acting_policy, state(remote.acting_policy)
    action = remote.act(OBSERVATION, deterministic=True)
    with pytest.raises(WireError, match=problem):
        remote.on_weights(payload)
    assert remote.acting_policy is acting
    assert_same_tensors(acting.state_dict(), acting_state)
    assert np.array_equal(remote.act(OBSERVATION, deterministic=True), action)
    assert remote.policy_version == 4
    assert remote.counts["weights_refused"] == 1 and remote.counts["weights_taken"] == 1
    assert problem in remote.last_refusal


def test_weights_holding_nan_are_refused() -> None:
    remote, _ = make_remote()
    policy = new_policy()
    with torch.no_grad():
        policy.encoder.fc1.weight[0, 0] = float("nan")
    with pytest.raises(WireError, match="non-finite"):
        remote.on_weights(weights_payload(policy))
    assert torch.isfinite(remote.acting_policy.encoder.fc1.weight).all()
    assert remote.counts["weights_refused"] == 1 and remote.policy_version == 0


def _scaled(policy: GaussianPolicy, scale: float, *names: str) -> GaussianPolicy:
    with torch.no_grad():
        for name in names:
            policy.get_parameter(name).mul_(scale)
    return policy


def _acts_finite(policy: GaussianPolicy, obs) -> bool:
    obs = torch.as_tensor(obs, dtype=torch.float32)
    return all(bool(torch.isfinite(policy.act(obs, deterministic)).all()) for deterministic in (True, False))


def test_finite_weights_that_act_nan_are_refused() -> None:
    """1e30 weights are finite, but their float32 products overflow: every command NaN."""
    remote, _ = make_remote()
    remote.on_weights(weights_payload(new_policy(), policy_version=4))
    acting, action = remote.acting_policy, remote.act(OBSERVATION, deterministic=True)
    huge = _scaled(new_policy(), 1e30, *(name for name, _ in new_policy().named_parameters()))
    assert not _acts_finite(huge, np.zeros(OBS))   # what taking them would do
    with pytest.raises(WireError, match=r"weights of version 5 give the mean action \[nan\] on the zero "
                                        r"observation: not finite"):
        remote.on_weights(weights_payload(huge, policy_version=5))
    assert remote.acting_policy is acting and np.array_equal(remote.act(OBSERVATION, deterministic=True), action)
    assert remote.policy_version == 4 and remote.counts["weights_refused"] == 1
    assert "zero observation" in remote.last_refusal


def test_weights_that_act_nan_only_where_the_robot_is_are_refused() -> None:
    remote, _ = make_remote()
    remote.act(OBSERVATION, deterministic=False)
    policy = _scaled(new_policy(), 1e30, "encoder.fc1.weight", "encoder.fc2.weight")
    with torch.no_grad():
        policy.encoder.fc1.bias.zero_()   # the zero observation then never meets the huge weights
    assert _acts_finite(policy, np.zeros(OBS)) and not _acts_finite(policy, OBSERVATION)
    with pytest.raises(WireError, match="on the last observation acted on: not finite"):
        remote.on_weights(weights_payload(policy))
    assert remote.counts["weights_refused"] == 1 and remote.policy_version == 0
    assert _acts_finite(remote.acting_policy, OBSERVATION)


def test_older_weights_of_a_restarted_learner_are_taken_with_one_warning() -> None:
    warnings: list[str] = []
    remote, _ = make_remote(warn=warnings.append)
    remote.on_weights(weights_payload(new_policy(), policy_version=7))
    restarted = make_agent(seed=2).policy
    remote.on_weights(weights_payload(restarted, policy_version=0))   # its first publication
    assert warnings == ["learner_node restarted: acting on its weights of version 0 (was 7)"]
    assert remote.policy_version == 0
    assert_same_tensors(remote.acting_policy.state_dict(), restarted.state_dict())
    remote.on_weights(weights_payload(restarted, policy_version=0))   # the latched copy again
    remote.on_weights(weights_payload(new_policy(), policy_version=1))
    assert len(warnings) == 1 and remote.policy_version == 1 and remote.counts["weights_taken"] == 4


# --- saves and settings ------------------------------------------------------------------
def test_save_writes_the_acting_weights_with_pi_org_as_a_checkpoint(tmp_path: Path) -> None:
    remote, _ = make_remote()
    pi_org = state(remote.agent.policy_org)
    policy = new_policy()
    remote.on_weights(weights_payload(policy, policy_version=7))
    remote.on_progress(progress(0, updates=40))
    path = remote.save(tmp_path / "remote.safetensors", "sero-oc", extra={"reason": "test"})
    loaded, header = Agent.load(path, TASK, OBS, ACT)
    assert_same_tensors(loaded.policy.state_dict(), policy.state_dict())   # the acting weights
    assert_same_tensors(loaded.policy_org.state_dict(), pi_org)            # pi_org untouched by the swap
    assert header.extra["learner"] == "remote" and header.extra["policy_version"] == 7
    assert header.extra["reason"] == "test" and header.extra["acting_only"] is True
    assert header.method == "sero-oc" and header.updates == 40 and header.learner_config == CONFIG.as_dict()
    # no learning state: the learner's is learner_node's, and a load for learning starts a fresh one
    assert not any(name.startswith(("critic.", "target_critic.", "optimizer.", "log_alpha"))
                   for name in load_checkpoint(path, TASK)[1])
    assert loaded.learner.updates == 0 and loaded.learner.alpha == pytest.approx(1.0)


def test_a_setting_changed_here_warns_that_the_learner_node_decides() -> None:
    warnings: list[str] = []
    remote, _ = make_remote(warn=warnings.append)
    remote.set_config(aux_coef=0.25)
    assert remote.config.aux_coef == 0.25
    with pytest.raises(ValueError, match="aux_coef"):
        remote.set_config(aux_coef=-1.0)
    assert remote.config.aux_coef == 0.25
    assert len(warnings) == 1 and "aux_coef" in warnings[0] and "learner_node" in warnings[0]


def test_updates_per_step_changed_here_warns_that_the_learner_node_decides() -> None:
    warnings: list[str] = []
    remote, _ = make_remote(warn=warnings.append)
    remote.updates_per_step = 4.0
    assert remote.updates_per_step == 4.0
    assert len(warnings) == 1 and "updates_per_step" in warnings[0] and "learner_node" in warnings[0]
