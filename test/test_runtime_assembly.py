"""What policy_node (and the in-process side of `sero bench ros`) builds from its parameter
values (runtime.assembly), the loop's run-time changes and status, and the learner's saves
(runtime.saves): ROS-free, on a real tiny checkpoint."""
from __future__ import annotations

import math
import threading
from pathlib import Path
from types import SimpleNamespace

import pytest

from sero_helpers import tiny_checkpoint
from sero_ros.core.agent import Agent
from sero_ros.core.online import LearnerFailure
from sero_ros.core.wire import LearnerProgress
from sero_ros.nodes.parameters import POLICY_NODE, by_name, defaults, detection_settings
from sero_ros.runtime.assembly import LOOP_SETTINGS, build_recovery
from sero_ros.runtime.recovery import RETRAINING_MODE, TASK_MODE
from sero_ros.runtime.remote import RemoteLearner
from sero_ros.runtime.saves import loop_saves, remove_unfinished_saves
from sero_ros.tasks import get_task

SPEC = get_task("half_cheetah").spec


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_checkpoint(tmp_path_factory)


def _values(checkpoint: Path, **changes) -> dict:
    return {**defaults(POLICY_NODE, SPEC), "checkpoint": str(checkpoint), "torch_threads": 1, **changes}


def _build(values: dict, **kwargs) -> SimpleNamespace:
    """The loop, its learner thread with the agent and replay buffer, and where its policy came from."""
    loop, source = build_recovery(values, detection_settings(values), **kwargs)
    return SimpleNamespace(loop=loop, online=loop.online, agent=loop.online.agent,
                           replay=getattr(loop.online, "replay", None), source=source)   # a remote learner has none


def test_the_defaults_build_the_studys_retraining_start_in_task_mode(checkpoint: Path) -> None:
    values = _values(checkpoint, random_steps=500, learning_starts=256)
    recovery = _build(values)
    learner = recovery.agent.learner
    assert recovery.loop.mode == TASK_MODE
    assert learner.updates == 0 and learner.alpha == pytest.approx(1.0)   # fresh learner, alpha = 1
    assert recovery.agent.policy_org is not None                          # pi_org: the trained actor
    # No update during the random steps: the first comes with transition 501, the policy's
    # first, as offline (`sero retrain`: the first update at step random_steps + 1).
    assert recovery.online.learning_starts == 501
    assert _build(_values(checkpoint, random_steps=0, learning_starts=256)).online.learning_starts == 256
    settings = recovery.loop.settings
    assert settings.random_steps == 500 and settings.own_criterion_epsilon == SPEC.own_criterion_epsilon
    assert learner.config.aux_coef == SPEC.aux_coef and learner.config.upc_coef == SPEC.upc_coef
    assert "training steps" in recovery.source and recovery.replay.capacity == values["replay_capacity"]
    assert recovery.loop.status()["method"] == "sero-oc"   # the own criterion is SeRO+OC


@pytest.mark.parametrize("name", ["random_steps", "learning_starts"])
def test_a_start_the_replay_buffer_can_never_reach_is_refused(checkpoint: Path, name: str) -> None:
    """Each within its own range, together no update would ever run (random actions for good)."""
    with pytest.raises(ValueError, match=f"{name} 5000 is more than replay_capacity 1000: no update would ever run"):
        _build(_values(checkpoint, replay_capacity=1000, **{name: 5000}))


def test_initial_mode_retraining_starts_there(checkpoint: Path) -> None:
    switches = []
    recovery = _build(_values(checkpoint, initial_mode=RETRAINING_MODE),
                      on_switch=lambda *switch: switches.append(switch))
    assert recovery.loop.mode == RETRAINING_MODE and switches == [(TASK_MODE, RETRAINING_MODE,
                                                                   "initial_mode parameter")]


def test_run_time_changes_reach_the_loop_and_the_learner(checkpoint: Path) -> None:
    loop = _build(_values(checkpoint)).loop
    loop.apply_changes({"criterion": "explicit", "task_return_floor": 100.0, "updates_per_step": 2.0,
                        "aux_coef": 0.25, "own_criterion_epsilon": 0.3, "uncertainty_threshold": 0.5})
    assert loop.settings.criterion == "explicit" and loop.settings.task_return_floor == 100.0
    assert loop.settings.own_criterion_epsilon == 0.3 and loop.online.updates_per_step == 2.0
    config = loop.online.agent.learner.config   # the learner thread is not running: applied at once
    assert (config.criterion, config.aux_coef, config.uncertainty_threshold) == ("explicit", 0.25, 0.3)
    status = loop.status()
    assert status["method"] == "sero" and status["aux_coef"] == 0.25 and status["epsilon"] == 0.3


def test_an_invalid_learner_change_is_refused_and_changes_nothing(checkpoint: Path) -> None:
    loop = _build(_values(checkpoint)).loop
    before = loop.online.agent.learner.config
    with pytest.raises(ValueError, match="uncertainty_threshold"):
        loop.check_changes({"own_criterion_epsilon": 1.5})
    with pytest.raises(ValueError, match="aux_coef"):
        loop.check_changes({"aux_coef": -1.0})
    assert loop.online.agent.learner.config == before


def test_saves_resume_and_report_what_they_did(checkpoint: Path, tmp_path: Path) -> None:
    save_path = tmp_path / "retrained.safetensors"
    with pytest.raises(ValueError, match=f"save_path {tmp_path} is a directory: the node could not save"):
        _build(_values(checkpoint), save_path=tmp_path)   # refused at start, not at the first save
    first = _build(_values(checkpoint, resume=True), save_path=save_path)   # no save yet: said so
    assert f"resume asked, but there is no save at {save_path} yet: started from the checkpoint" in first.source
    recovery = _build(_values(checkpoint))
    saves = loop_saves(recovery.loop, save_path, save_replay=False)
    assert not saves.unsaved() and saves.last == "" and saves.failure is None
    path = saves.save("service")
    assert path == save_path and "at 0 updates (service)" in saves.last
    agent, header = Agent.load(save_path, SPEC.name, SPEC.obs_size, SPEC.action_size)
    assert header.extra["saved_because"] == "service" and agent.policy_org is not None

    resumed = _build(_values(checkpoint, resume=True), save_path=save_path)
    assert "resumed" in resumed.source
    fresh = _build(_values(checkpoint, resume=False), save_path=save_path)
    assert "training steps" in fresh.source


def test_a_remote_learner_loop_acts_without_learning_state_and_saves_the_acting_policy(checkpoint: Path,
                                                                                     tmp_path: Path) -> None:
    """learner: remote: the policy side loads its checkpoint to act only (no critic, no optimiser:
    the learning is learner_node's), keeps pi_org for d^u, and its saves say what they hold."""
    sent = []
    recovery = _build(_values(checkpoint, learner="remote", aux_coef=0.25), send_transition=sent.append)
    assert isinstance(recovery.online, RemoteLearner) and recovery.agent.critic is None
    assert recovery.agent.policy_org is not None and recovery.online.config.aux_coef == 0.25
    assert recovery.loop.status()["aux_coef"] == 0.25
    saves = loop_saves(recovery.loop, tmp_path / "remote.safetensors", save_replay=True)
    saves.save("service")
    agent, header = Agent.load(saves.path, SPEC.name, SPEC.obs_size, SPEC.action_size)
    assert header.extra["acting_only"] is True and header.extra["learner"] == "remote"
    resumed = _build(_values(checkpoint, learner="remote", resume=True), save_path=saves.path,
                     send_transition=sent.append)
    assert "resumed" in resumed.source
    local = _build(_values(checkpoint, resume=True), save_path=saves.path)   # the same save, learned here
    assert "the learner starts fresh" in local.source and local.online.updates == 0


def test_a_remote_learners_failure_ends_retraining_as_a_local_ones_does(checkpoint: Path) -> None:
    """learner_node's progress says its learner failed: the loop gets it through the same
    callback as a failure of its own learner thread (policy_node sets ``learner_failure``)."""
    failures: list[str] = []
    recovery = _build(_values(checkpoint, learner="remote", initial_mode="retraining"), send_transition=[].append,
                      on_learner_error=failures.append)
    recovery.online.on_progress(LearnerProgress(0, 0, 5, 0, math.nan, failed=True))
    recovery.online.on_progress(LearnerProgress(0, 0, 5, 0, math.nan, failed=True))   # said once
    assert failures == [recovery.online.error] and "learner_node's learner failed" in failures[0]
    recovery.loop.learner_failure = failures[0]
    recovery.loop.check_learner()
    assert recovery.loop.mode == TASK_MODE and not recovery.loop.auto_armed


def test_a_background_save_refuses_a_second_one_meanwhile(checkpoint: Path, tmp_path: Path) -> None:
    recovery = _build(_values(checkpoint))
    saves = loop_saves(recovery.loop, tmp_path / "p.safetensors", save_replay=False)
    release, done = threading.Event(), []
    real_save = recovery.online.save

    def slow_save(*args, **kwargs):
        release.wait(10.0)
        return real_save(*args, **kwargs)

    recovery.online.save = slow_save
    assert saves.in_background("service", lambda path, error: done.append((path, error)))
    assert not saves.in_background("service", lambda path, error: None)   # one at a time
    release.set()
    saves.join(10.0)
    assert done == [(tmp_path / "p.safetensors", None)]
    recovery.online.save = lambda *args, **kwargs: (_ for _ in ()).throw(OSError("disk full"))
    assert saves.in_background("service", lambda path, error: done.append((path, error)))
    saves.join(10.0)
    assert isinstance(done[-1][1], OSError) and saves.failure == "service save failed: disk full"


def test_every_loop_setting_but_episodic_is_a_policy_node_parameter() -> None:
    assert "episodic" not in LOOP_SETTINGS and set(LOOP_SETTINGS) <= set(by_name(POLICY_NODE))


def test_the_save_at_shutdown_saves_what_is_unsaved_and_says_what_it_did(checkpoint: Path, tmp_path: Path) -> None:
    recovery = _build(_values(checkpoint))
    saves = loop_saves(recovery.loop, tmp_path / "p.safetensors", save_replay=True)
    assert saves.save_at_shutdown(True) is None   # nothing learned: nothing to save
    obs = [0.0] * SPEC.obs_size
    recovery.online.add_transition(obs, [0.0] * SPEC.action_size, obs, 0.0, False, True, 0.1, 0.1)
    assert saves.save_at_shutdown(False) is None and saves.unsaved()   # not asked to
    assert saves.save_at_shutdown(True) == f"saved {saves.path}" and not saves.unsaved()
    recovery.online.add_transition(obs, [0.0] * SPEC.action_size, obs, 0.0, False, True, 0.1, 0.1)
    recovery.online._fail(LearnerFailure("boom"))   # noqa: SLF001 - as a failed update does
    said = saves.save_at_shutdown(True)
    assert said.startswith("not saved on shutdown: the learner failed (") and "boom" in said, said
    assert f"{saves.path} keeps the last good state" in said


def test_a_failed_periodic_save_is_counted_and_unfinished_saves_are_removed(checkpoint: Path,
                                                                            tmp_path: Path) -> None:
    saves = loop_saves(_build(_values(checkpoint)).loop, tmp_path / "p.safetensors", save_replay=False)
    assert saves.periodic_failed("OSError: disk full") == (f"periodic save to {saves.path} failed, learning goes "
                                                           "on: OSError: disk full")
    assert saves.periodic_failed("x", goes_on="retraining").endswith("failed, retraining goes on: x")
    assert saves.periodic_failures == 2
    stale = tmp_path / ".p.safetensors.x1y2.tmp"   # as core.checkpoint.write_atomically names them
    stale.write_bytes(b"half")
    told: list[str] = []
    remove_unfinished_saves(saves.path, told.append)
    assert not stale.exists() and told == [f"removed {stale}: a save that did not finish (the process died)"]
