"""OnlineLearner (sero_ros.core.online): the learner thread beside a control loop, no ROS."""
from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from sero_ros.core.agent import Agent, AgentSpec
from sero_ros.core.methods import method_config
from sero_ros.core.online import OnlineLearner, OnlineStats
from sero_ros.core.replay import ReplayBuffer

OBS, ACT, HIDDEN = 5, 2, 32


def make_online(capacity: int = 10_000, **options) -> OnlineLearner:
    torch.manual_seed(0)
    agent = Agent(AgentSpec("half_cheetah", OBS, ACT, hidden_size=HIDDEN, mc_samples=4),
                  method_config("sac", 0.0, 0.0, batch_size=16), sigma_max=torch.ones(HIDDEN))
    agent.begin_retraining(method_config("sero-oc", 3.0, 0.5, batch_size=16))
    defaults = dict(learning_starts=16, updates_per_step=1.0, publish_every=5, max_backlog=10.0)
    return OnlineLearner(agent, ReplayBuffer(OBS, ACT, capacity), **{**defaults, **options})


def add(online: OnlineLearner, count: int, rng: np.random.Generator) -> None:
    for _ in range(count):
        online.add_transition(rng.standard_normal(OBS), rng.uniform(-1, 1, ACT), rng.standard_normal(OBS),
                              float(rng.standard_normal()), False, bool(rng.random() < 0.5),
                              float(rng.random()), float(rng.random()))


def wait_for(condition, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.01)


def _settled(online: OnlineLearner, quiet_s: float = 0.2) -> bool:
    """No update owed and none finished for ``quiet_s`` (the one in flight is done)."""
    before = online.stats().online_updates
    time.sleep(quiet_s)
    return not online.behind() and online.stats().online_updates == before


def weights(policy) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in policy.parameters()])


@pytest.fixture
def online():
    learner = make_online()
    learner.start()
    yield learner
    learner.stop()


def test_disabled_learner_does_not_update(online: OnlineLearner) -> None:
    add(online, 100, np.random.default_rng(0))
    time.sleep(0.3)
    assert online.stats().online_updates == 0
    assert online.stats().buffer_size == 100


def test_updates_follow_the_data_and_pause_without_it(online: OnlineLearner) -> None:
    rng = np.random.default_rng(1)
    online.set_enabled(True)
    add(online, 15, rng)                  # below learning_starts: no credit
    time.sleep(0.2)
    assert online.stats().online_updates == 0
    add(online, 5, rng)                   # 20 in the buffer, 5 transitions with credit
    wait_for(lambda: online.stats().online_updates == 5)
    time.sleep(0.3)
    stats = online.stats()
    assert stats.online_updates == 5      # no more data, no more updates: learning pauses
    assert stats.update_to_data == pytest.approx(1.0)
    assert set(stats.losses) >= {"critic_loss", "policy_loss", "alpha_loss"}


def test_backlog_is_bounded(online: OnlineLearner) -> None:
    rng = np.random.default_rng(2)
    add(online, 16, rng)
    online.set_enabled(False)
    with online._cond:                    # hold the learner off while 50 transitions arrive
        online._enabled = True
    online._learn_lock.acquire()
    try:
        add(online, 50, rng)
    finally:
        online._learn_lock.release()
    wait_for(lambda: online.stats().online_updates >= 10)
    wait_for(lambda: _settled(online))    # no update owed any more: all the credit there was is spent
    # The credit is capped at max_backlog (10); one update may have taken its credit and been
    # waiting on the lock before the cap was reached.
    assert 10 <= online.stats().online_updates <= 11


def test_published_weights_are_a_copy_swapped_every_k_updates() -> None:
    online = make_online(max_backlog=100.0)
    online.start()
    try:
        check_publication(online)
    finally:
        online.stop()


def check_publication(online: OnlineLearner) -> None:
    rng = np.random.default_rng(3)
    first = online.acting_policy
    before = weights(first).clone()
    assert first is not online.agent.policy
    online.set_enabled(True)
    add(online, 15 + 12, rng)             # credit from the 16th transition on: 12 updates
    wait_for(lambda: online.stats().online_updates == 12)
    assert online.policy_version == 2     # publish_every=5: after updates 5 and 10
    assert online.acting_policy is not first and online.acting_policy is not online.agent.policy
    assert torch.equal(weights(first), before), "a published policy must never change"
    assert not torch.equal(weights(online.acting_policy), before)
    online.publish_now(wait=True)
    assert torch.equal(weights(online.acting_policy), weights(online.agent.policy))
    action = online.act(np.zeros(OBS, np.float32), deterministic=True)
    assert action.shape == (ACT,)


def test_bad_transition_is_rejected_and_nothing_stored(online: OnlineLearner) -> None:
    with pytest.raises(ValueError, match="not finite"):
        online.add_transition(np.full(OBS, np.nan), np.zeros(ACT), np.zeros(OBS), 0.0, False, True, 0.1, 0.1)
    with pytest.raises(ValueError, match="shape"):
        online.add_transition(np.zeros(OBS + 1), np.zeros(ACT), np.zeros(OBS), 0.0, False, True, 0.1, 0.1)
    assert online.stats().buffer_size == 0 and online.stats().stored == 0


def test_learner_exception_stops_learning_and_keeps_the_last_good_weights() -> None:
    errors: list[str] = []
    online = make_online(on_error=errors.append)
    online.start()
    try:
        rng = np.random.default_rng(4)
        online.set_enabled(True)
        add(online, 26, rng)
        # About 10 updates owed (26 stored, learning from 16; one more when the learner saw
        # the 16th before the rest): published at 10, then nothing until 15.
        wait_for(lambda: online.policy_version == 2 and not online.behind())
        wait_for(lambda: _settled(online))
        assert online.policy_version == 2 and 10 <= online.stats().online_updates < 15
        good = online.acting_policy
        good_weights = weights(good).clone()

        real_update = online.agent.learner.update

        def broken(batch):
            # What an overflowing loss does: the step writes non-finite values everywhere.
            real_update(batch)
            with torch.no_grad():
                next(online.agent.policy.parameters()).fill_(float("nan"))
                next(online.agent.critic.parameters()).fill_(float("nan"))
                online.agent.learner.log_alpha.fill_(float("nan"))
            return {"critic_loss": float("nan")}

        online.agent.learner.update = broken
        add(online, 1, rng)
        wait_for(lambda: online.error is not None)
        assert "non-finite losses" in online.error and errors == [online.error]
        assert online.acting_policy is good and torch.equal(weights(good), good_weights)
        wait_for(lambda: _settled(online))
        failed_at = online.stats().online_updates
        add(online, 5, rng)
        wait_for(lambda: _settled(online))
        assert online.stats().error is not None
        assert online.stats().online_updates == failed_at, "no more updates while failed"

        # Re-enabling restores the whole learning state of the last good copy and carries on
        # (with the critic or alpha left damaged, the next update would fail again).
        online.agent.learner.update = real_update
        online.set_enabled(False)
        online.set_enabled(True)
        assert online.error is None
        assert torch.equal(weights(online.agent.policy), good_weights)
        assert all(bool(torch.isfinite(p).all()) for p in online.agent.critic.parameters())
        assert math.isfinite(online.agent.learner.alpha)
        # The updates owed for the transitions added while failed may still be under way:
        # count from a caught-up learner, and ask for at least three more (not an exact count,
        # which a loaded machine's timing decides).
        wait_for(lambda: not online.behind())
        updates = online.stats().online_updates
        add(online, 3, rng)
        wait_for(lambda: online.stats().online_updates >= updates + 3)
        assert online.error is None
    finally:
        online.stop()


def test_set_config_applies_to_the_next_update(online: OnlineLearner) -> None:
    online.set_config(aux_coef=1.5, upc_coef=0.0, uncertainty_threshold=0.3)
    config = online.agent.learner.config
    assert (config.aux_coef, config.upc_coef, config.uncertainty_threshold) == (1.5, 0.0, 0.3)
    with pytest.raises(ValueError):
        online.set_config(uncertainty_threshold=2.0)
    assert online.agent.learner.config.uncertainty_threshold == 0.3


@pytest.mark.parametrize("capacity", [100_000, 300])
def test_save_while_the_control_thread_adds(tmp_path, capacity: int) -> None:
    """A save between updates, with transitions arriving all the while, is one instant of the
    buffer (whole rows, consecutive, none torn) and loads back with the learner's counters;
    also after the ring has wrapped."""
    online = make_online(capacity=capacity)
    online.start()
    online.set_enabled(True)
    stop = threading.Event()
    counter = iter(range(10**9))
    scale = 1e-6   # transition k holds k * scale: numbered, and small enough for the learner not to diverge

    def numbered() -> None:
        k = float(next(counter)) * scale
        online.add_transition(np.full(OBS, k), np.zeros(ACT), np.full(OBS, k + 0.5 * scale), k, False, True, 0.1, 0.1)

    for _ in range(200):
        numbered()

    def control() -> None:
        while not stop.is_set():
            numbered()

    writer = threading.Thread(target=control)
    writer.start()
    try:
        wait_for(lambda: online.stats().online_updates > 0)
        path = online.save(tmp_path / "online.safetensors", "sero-oc", extra={"note": "test"})
    finally:
        stop.set()
        writer.join()
        online.stop()
    replay = ReplayBuffer(OBS, ACT, capacity)
    agent, header = Agent.load(path, "half_cheetah", OBS, ACT, replay=replay)
    assert header.method == "sero-oc" and header.extra["note"] == "test"
    assert header.updates == agent.learner.updates > 0
    assert agent.policy_org is not None and torch.equal(agent.sigma_max, torch.ones(HIDDEN))
    state = replay.state_dict()
    ks = np.round(state["task_reward"].astype(np.float64) / scale)   # float32 keeps k * 1e-6 to 6e-8 of it
    assert len(ks) == min(capacity, int(ks[-1]) + 1)
    np.testing.assert_array_equal(np.diff(ks), 1.0)           # consecutive, oldest first
    np.testing.assert_array_equal(state["obs"], np.repeat(state["task_reward"][:, None], OBS, axis=1))
    np.testing.assert_array_equal(np.round(state["next_obs"].astype(np.float64) / scale * 2),
                                  np.repeat(2 * ks[:, None] + 1, OBS, axis=1))


def test_a_failed_periodic_save_is_reported_and_learning_goes_on(tmp_path) -> None:
    with pytest.raises(ValueError, match="on_save_error"):
        make_online(save_every_updates=5, periodic_save=lambda: None)   # its failures would go nowhere
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    target = blocker / "online.safetensors"   # its parent is a regular file: every save fails
    failures: list[str] = []
    online = make_online(save_every_updates=5, on_save_error=failures.append, max_backlog=100.0,
                         periodic_save=lambda: online.save(target, "sero-oc"))
    online.start()
    try:
        online.set_enabled(True)
        add(online, 40, np.random.default_rng(6))
        wait_for(lambda: online.stats().online_updates >= 20)
    finally:
        online.stop()
    stats = online.stats()   # stopped: every update done had its save attempted
    assert stats.error is None and not stats.saving and online.enabled
    assert len(failures) == stats.online_updates // 5 >= 4
    assert all(failure.startswith(("FileExistsError", "NotADirectoryError")) for failure in failures), failures
    assert sorted(tmp_path.iterdir()) == [blocker] and blocker.read_text() == ""   # nothing partial left


def test_saving_lasts_until_the_last_of_two_overlapping_saves_ends(tmp_path) -> None:
    online = make_online()
    gates = iter([threading.Event(), threading.Event()])
    writing: queue.Queue[threading.Event] = queue.Queue()
    write = online.agent.save

    def held_write(*args, **kwargs):   # the file write, held open until the test lets it go
        gate = next(gates)
        writing.put(gate)
        assert gate.wait(10.0)
        return write(*args, **kwargs)

    online.agent.save = held_write
    saves = [threading.Thread(target=online.save, args=(tmp_path / f"{name}.safetensors", "sero-oc"))
             for name in ("first", "second")]
    saves[0].start()
    first = writing.get(timeout=10.0)                 # the first save is writing
    saves[1].start()
    wait_for(lambda: online._pause_requests == 2)     # the second is waiting for the first
    first.set()
    saves[0].join(10.0)
    second = writing.get(timeout=10.0)                # the second save is writing
    assert online.stats().saving and online.saving
    second.set()
    saves[1].join(10.0)
    assert not online.stats().saving and not online.saving
    assert sorted(path.name for path in tmp_path.iterdir()) == ["first.safetensors", "second.safetensors"]


def test_wait_until_caught_up_lets_a_lockstep_loop_keep_pace_with_the_learner() -> None:
    online = make_online()
    online.start()
    try:
        rng = np.random.default_rng(7)
        online.set_enabled(True)
        add(online, 15, rng)
        assert not online.behind()                # below learning_starts: nothing owed
        for step in range(10):
            add(online, 1, rng)                   # one transition, one update owed
            assert online.wait_until_caught_up(10.0)
            assert not online.behind()            # taken: it may still be running
        online.set_enabled(False)                 # the update in flight still finishes
        deadline = time.monotonic() + 10.0
        while online.stats().online_updates < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert online.stats().online_updates == 10
        assert online.stats().update_to_data == pytest.approx(1.0)
    finally:
        online.stop()


def test_a_lockstep_loop_waits_through_a_save_for_the_updates_owed(tmp_path) -> None:
    """A save pauses the learner; the updates owed meanwhile are still owed: a loop that keeps
    pace (sync_updates) waits for them, else each transition past the backlog lost its update."""
    online = make_online()
    gate, writing, write = threading.Event(), threading.Event(), online.agent.save

    def held_write(*args, **kwargs):
        writing.set()
        assert gate.wait(10.0)
        return write(*args, **kwargs)

    online.agent.save = held_write
    online.start()
    save = threading.Thread(target=online.save, args=(tmp_path / "held.safetensors", "sero-oc"))
    try:
        online.set_enabled(True)
        add(online, 16, np.random.default_rng(12))
        assert online.wait_until_caught_up(10.0)
        save.start()
        assert writing.wait(10.0)
        add(online, 1, np.random.default_rng(13))    # owed while the learner is paused
        assert online.behind() and not online.wait_until_caught_up(0.2)
        gate.set()
        save.join(10.0)
        assert online.wait_until_caught_up(10.0) and online.wait_until_idle(10.0)
        assert online.stats().online_updates == 2
    finally:
        gate.set()
        online.stop()


def test_wait_until_idle_waits_for_the_update_still_running() -> None:
    """Caught up means the last update owed was taken, not done; idle means done, so a count
    read then includes it."""
    online = make_online()
    slow, update = threading.Event(), online.agent.learner.update

    def slow_update(batch):
        slow.wait(10.0)
        return update(batch)

    online.agent.learner.update = slow_update
    online.start()
    try:
        online.set_enabled(True)
        add(online, 16, np.random.default_rng(10))   # learning_starts reached: one update owed
        assert online.wait_until_caught_up(10.0)      # taken at once, and held by slow_update
        assert online.stats().online_updates == 0
        assert not online.wait_until_idle(0.2)        # still running
        slow.set()
        assert online.wait_until_idle(10.0) and online.stats().online_updates == 1
    finally:
        slow.set()
        online.stop()


def test_wait_until_caught_up_times_out_while_updates_are_owed_and_ends_on_failure() -> None:
    online = make_online()            # thread not started: owed updates are never taken
    rng = np.random.default_rng(8)
    online.set_enabled(True)
    add(online, 17, rng)
    assert online.behind()
    started = time.monotonic()
    assert not online.wait_until_caught_up(0.2)
    assert time.monotonic() - started >= 0.19
    waiter = threading.Thread(target=lambda: results.append(online.wait_until_caught_up(10.0)))
    results: list[bool] = []
    waiter.start()
    online._fail(RuntimeError("provoked"))  # what the learner thread does when an update fails
    waiter.join(5.0)
    assert results == [True] and not online.behind()


def test_stopping_the_learner_ends_a_wait_for_it() -> None:
    online = make_online()            # thread not started: owed updates are never taken
    rng = np.random.default_rng(9)
    online.set_enabled(True)
    add(online, 17, rng)
    results: list[bool] = []
    waiter = threading.Thread(target=lambda: results.append(online.wait_until_caught_up(10.0)))
    waiter.start()
    time.sleep(0.1)
    started = time.monotonic()
    online.stop()
    waiter.join(5.0)
    assert results == [True] and time.monotonic() - started < 1.0


def test_a_save_that_waited_for_an_update_that_failed_writes_nothing(tmp_path) -> None:
    """The save asks while the update runs; the update fails (non-finite losses) and lets go of
    the lock just before its failure is set: the save must not write the damaged networks."""
    from sero_ros.core.online import LearnerFailure

    online = make_online(nice=0)
    learn = online.agent.learner.update
    inside, release = threading.Event(), threading.Event()

    def failing_update(batch):
        losses = learn(batch)
        with torch.no_grad():
            for parameter in online.agent.policy.parameters():
                parameter.fill_(math.nan)
        inside.set()
        release.wait(10.0)
        return {**losses, "critic_loss": math.nan}

    online.agent.learner.update = failing_update
    online.start()
    online.set_enabled(True)
    try:
        add(online, 17, np.random.default_rng(0))   # one update owed
        assert inside.wait(10.0)
        outcome: dict[str, object] = {}

        def save() -> None:
            try:
                outcome["path"] = online.save(tmp_path / "save.safetensors", "sero-oc")
            except LearnerFailure as error:
                outcome["refused"] = str(error)

        saving = threading.Thread(target=save)
        saving.start()
        wait_for(lambda: online.saving)   # queued behind the update
        release.set()
        saving.join(10.0)
        assert "refused" in outcome and "keeps the last good state" in outcome["refused"], outcome
        assert not (tmp_path / "save.safetensors").exists()
    finally:
        release.set()
        online.stop()


def test_a_save_refuses_non_finite_weights_behind_finite_losses(tmp_path) -> None:
    """An optimiser step can blow the weights up after the losses were computed (finite): the
    failure shows at the next update or publication, but a save in between must not write them."""
    from sero_ros.core.online import LearnerFailure

    errors: list[str] = []
    online = make_online(publish_every=1000, on_error=errors.append)
    with torch.no_grad():
        online.agent.policy.heads.weight.fill_(math.inf)
    assert online.error is None
    with pytest.raises(LearnerFailure, match=r"non-finite values in policy\.heads\.weight"):
        online.save(tmp_path / "save.safetensors", "sero-oc")
    assert not (tmp_path / "save.safetensors").exists()
    # Found by the save, it is a learner failure as after an update: learning stops, it is reported.
    assert online.error is not None and errors == [online.error]


def test_the_stats_go_to_diagnostics_rounded() -> None:
    stats = OnlineStats(enabled=True, updates=12, online_updates=2, updates_per_s=1.23456, stored=4, buffer_size=300,
                        update_to_data=0.123456, alpha=0.1234567, policy_version=1, losses={"critic": 0.12345678},
                        error="LearnerFailure: boom", saving=True)
    assert stats.as_values() == {
        "updates": 12, "online_updates": 2, "updates_per_s": 1.235, "update_to_data": 0.1235, "buffer_size": 300,
        "alpha": 0.123457, "policy_version": 1, "critic": 0.123457, "saving": True,
        "last_error": "LearnerFailure: boom"}
    assert replace(stats, error=None).as_values()["last_error"] == ""
