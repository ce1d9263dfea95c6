"""RecoveryLoop (sero_ros.runtime.recovery), the per-state logic policy_node drives, without ROS:
the mode machine, the study's episode rules and the transitions it stores, on hand-made
states and d^u sequences. The task and the learner are the real ones; d^u comes from a
script, so that each case says exactly which states are OOD."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sero_ros.core.agent import Agent, AgentSpec
from sero_ros.core.detection import DetectionSettings, OodDetector
from sero_ros.core.methods import method_config
from sero_ros.core.online import OnlineLearner
from sero_ros.core.replay import ReplayBuffer
from sero_ros.runtime.episode_log import EpisodeLog, read_episode_log
from sero_ros.runtime.recovery import (REARM_STATES, REPEATED_STAMPS_WARN, RETRAINING_MODE, STAMP_LEAP_PERIODS, TASK_MODE,
                                       LoopSettings, RecoveryLoop, RobotState)
from sero_ros.tasks import get_task

TASK = get_task("half_cheetah")
SPEC = TASK.spec
DT_NS = 50_000_000
UPRIGHT = np.zeros(9)
FLIPPED = np.zeros(9)
FLIPPED[2] = math.pi   # rooty: on its back, out of distribution


class ScriptedDistance:
    """Stands in for the MC-dropout estimator: the next d^u of a script per call."""

    def __init__(self) -> None:
        self.script: list[float] = []
        self.nonfinite_distances = 0
        self.seen: list[np.ndarray] = []

    def state_distance(self, obs: np.ndarray, on_nonfinite=None) -> float:
        self.seen.append(obs.copy())
        distance = self.script.pop(0)
        if math.isfinite(distance):
            return distance
        # As UncertaintyEstimator: counted, told and taken as the worst case.
        self.nonfinite_distances += 1
        if on_nonfinite is not None:
            on_nonfinite("d^u came out non-finite: taken as 1, the worst case")
        return 1.0


class Driver:
    """Feeds states with stamps one dt apart and keeps what the loop sent."""

    def __init__(self, tmp_path=None, detection: DetectionSettings = DetectionSettings(0.5, 3, 1, 0.05),
                 **settings) -> None:
        torch.manual_seed(0)
        agent = Agent(AgentSpec(SPEC.name, SPEC.obs_size, SPEC.action_size, hidden_size=32, mc_samples=4),
                      method_config("sac", 0.0, 0.0, batch_size=16), sigma_max=torch.ones(32))
        agent.begin_retraining(method_config("sero-oc", 3.0, 0.5, batch_size=16))
        self.online = OnlineLearner(agent, ReplayBuffer(SPEC.obs_size, SPEC.action_size, 1000), learning_starts=16)
        self.distance = ScriptedDistance()
        self.switches: list[tuple[str, str, str]] = []
        self.warnings: list[str] = []
        self.log_path = tmp_path / "episodes.csv" if tmp_path else None
        self.loop = RecoveryLoop(
            TASK, self.online, self.distance, OodDetector(detection),
            LoopSettings(**{"own_criterion_epsilon": 0.4, "in_distribution_exit_s": 0.5, **settings}),
            action_low=-np.ones(SPEC.action_size), action_high=np.ones(SPEC.action_size), seed=7,
            episode_log=EpisodeLog(self.log_path) if self.log_path else None,
            on_switch=lambda *switch: self.switches.append(switch), warn=self.warnings.append)
        self.stamp_ns = 0
        self.sent: list[np.ndarray] = []

    def state(self, qpos: np.ndarray, advance: bool = True) -> RobotState:
        if advance:
            self.stamp_ns += DT_NS
        return RobotState(qpos.copy(), np.zeros(9), self.stamp_ns)

    def feed(self, qpos: np.ndarray, distance: float, advance: bool = True):
        self.distance.script.append(distance)
        return self.loop.step(self.state(qpos, advance), self.sent.append)

    def run(self, qpos: np.ndarray, distances: list[float]) -> list:
        return [self.feed(qpos, d) for d in distances]


def test_a_spike_never_switches_and_a_sustained_rise_switches_after_the_confirm_states() -> None:
    driver = Driver()
    driver.run(UPRIGHT, [0.1, 0.9, 0.1, 0.9, 0.9, 0.1])   # never three in a row
    assert driver.loop.mode == TASK_MODE and driver.switches == []
    driver.run(FLIPPED, [0.9, 0.9])
    assert driver.loop.mode == TASK_MODE
    driver.feed(FLIPPED, 0.9)   # the third in a row
    assert driver.loop.mode == RETRAINING_MODE
    assert driver.switches[0][:2] == (TASK_MODE, RETRAINING_MODE) and "above 0.5 for 3 states" in driver.switches[0][2]
    assert len(driver.sent) == 9   # every state was answered, the switching one too


def test_retraining_stores_each_transition_with_the_d_u_of_exactly_its_states() -> None:
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    distances = [0.8, 0.7, 0.6, 0.5]
    driver.run(FLIPPED, distances)
    replay = driver.online.replay
    assert len(replay) == 3 and driver.loop.counts["transitions"] == 3
    batch = replay.state_dict()
    assert np.allclose(batch["uncertainty"][:3], distances[:3])
    assert np.allclose(batch["next_uncertainty"][:3], distances[1:])
    assert np.allclose(batch["obs"][1], driver.distance.seen[1]) and np.allclose(batch["next_obs"][0], batch["obs"][1])
    assert np.allclose(batch["action"][:3], np.stack(driver.sent[:3]))
    assert not batch["in_distribution"][:3].any() and not batch["terminated"][:3].any()


def test_back_to_task_after_exit_s_of_robot_time_by_the_criterion() -> None:
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    # Own criterion: d^u < 0.4. Upright but d^u 0.45 does not count; 0.3 from the 3rd state on.
    driver.run(UPRIGHT, [0.45, 0.45] + [0.3] * 10)   # exit_s 0.5 s = 10 states of 0.05 s after the first
    assert driver.loop.mode == RETRAINING_MODE
    driver.feed(UPRIGHT, 0.3)
    assert driver.loop.mode == TASK_MODE and "own criterion" in driver.switches[-1][2]
    # The explicit criterion: the task's predicate, whatever d^u says.
    explicit = Driver(criterion="explicit")
    explicit.loop.set_mode(RETRAINING_MODE, "test")
    explicit.run(UPRIGHT, [0.9] * 11)
    assert explicit.loop.mode == TASK_MODE


def test_an_exit_time_no_episode_lasts_is_a_warning() -> None:
    """The time in distribution starts again with each episode: an exit time of at least an
    episode's length (Hopper's 1000 steps are 8 s) would keep the policy retraining for good."""
    assert Driver().warnings == []                                  # 0.5 s against 1000 x 0.05 s
    short = Driver(max_episode_steps=10)                            # 10 x 0.05 s = 0.5 s, not more
    assert short.warnings == ["in_distribution_exit_s 0.5 s is not shorter than an episode (10 steps of "
                              "0.05 s = 0.5 s): retraining will never go back to task mode by itself"]
    driver = Driver()
    driver.loop.apply_changes({"in_distribution_exit_s": 60.0})     # at run time too
    assert len(driver.warnings) == 1 and "60 s is not shorter than an episode" in driver.warnings[0]
    assert Driver(episodic=False, in_distribution_exit_s=60.0).warnings == []   # a robot: no episodes
    assert Driver(max_episode_steps=10, in_distribution_exit_s=0.0).warnings == []   # 0: never, asked for


def test_the_ood_task_terminates_on_leaving_the_distribution_again_and_task_mode_does_not() -> None:
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(FLIPPED, [1.0, 1.0])
    driver.feed(UPRIGHT, 0.5)     # got up ...
    result = driver.feed(FLIPPED, 1.0)   # ... and fell again
    assert result.episode_over and result.terminated and len(driver.sent) == 3   # no command for it
    assert driver.online.replay.state_dict()["terminated"][len(driver.online.replay) - 1]
    assert driver.loop.counts["terminations"] == 1
    task = Driver(detection=DetectionSettings(0.99, 3, 1, 0.05))   # the rule never fires here
    task.feed(UPRIGHT, 0.1)
    assert not any(r.episode_over for r in task.run(FLIPPED, [0.9] * 5))   # task mode: no termination


def test_the_time_limit_truncates_and_the_next_state_starts_a_new_episode() -> None:
    driver = Driver(max_episode_steps=5)
    driver.loop.set_mode(RETRAINING_MODE, "test")
    results = driver.run(FLIPPED, [1.0] * 6)
    assert results[-1].episode_over and not results[-1].terminated
    assert driver.loop.counts["truncations"] == 1 and driver.loop.last_episode_return == 0.0
    driver.feed(FLIPPED, 1.0)   # the reset's state: a new episode, nothing across the gap
    assert driver.loop.episode_steps == 0 and len(driver.online.replay) == 5


def test_after_an_operator_task_the_switch_rearms_only_below_the_threshold() -> None:
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "service")
    driver.loop.set_mode(TASK_MODE, "service")
    driver.loop.disarm("asked for task mode")
    driver.run(FLIPPED, [0.9] * 6)
    assert driver.loop.mode == TASK_MODE and not driver.loop.auto_armed
    driver.run(UPRIGHT, [0.1] * (REARM_STATES - 1))
    assert not driver.loop.auto_armed
    driver.feed(UPRIGHT, 0.1)
    assert driver.loop.auto_armed
    driver.run(FLIPPED, [0.9] * 3)
    assert driver.loop.mode == RETRAINING_MODE


def test_rearming_never_switches_on_a_state_below_the_threshold() -> None:
    """The flag raised while disarmed falls only below threshold - hysteresis (0.45): states
    at 0.48 re-arm the switch but must not fire it; new OOD states do."""
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "service")
    driver.loop.set_mode(TASK_MODE, "service")
    driver.loop.disarm("asked for task mode")
    driver.run(FLIPPED, [0.9] * 3)
    driver.run(UPRIGHT, [0.48] * (REARM_STATES + 2))
    assert driver.loop.auto_armed and driver.loop.mode == TASK_MODE, driver.switches
    driver.run(FLIPPED, [0.9] * 3)
    assert driver.loop.mode == RETRAINING_MODE


def test_the_rule_starts_afresh_with_each_episode() -> None:
    """A reset puts the robot elsewhere: two OOD states at one episode's end and one at the
    next one's start are not three in a row (sero calibrate measures the rule per episode)."""
    driver = Driver(max_episode_steps=5)
    driver.run(UPRIGHT, [0.1, 0.1, 0.1, 0.1, 0.9])
    assert driver.feed(UPRIGHT, 0.9).episode_over        # the time limit; the sim resets
    driver.feed(UPRIGHT, 0.9)                            # the reset's state: a new episode
    driver.feed(UPRIGHT, 0.1)
    assert driver.loop.mode == TASK_MODE, driver.switches


def test_nothing_counts_across_a_break_in_the_states() -> None:
    """After stale input (drop_episode) the time in distribution starts again: a gap of 5 s
    is no time in distribution, and no state in a row for the rule."""
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(UPRIGHT, [0.1] * 3)
    driver.loop.drop_episode()
    driver.stamp_ns += 5 * 10**9
    driver.feed(UPRIGHT, 0.1)
    assert driver.loop.mode == RETRAINING_MODE, driver.switches
    task = Driver()
    task.run(FLIPPED, [0.9] * 2)
    task.loop.drop_episode()
    task.feed(FLIPPED, 0.9)
    assert task.loop.mode == TASK_MODE          # two before the break and one after: not three in a row


def test_a_jump_and_a_stamp_going_back_store_no_transition() -> None:
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(FLIPPED, [1.0, 1.0])
    moved = FLIPPED.copy()
    moved[0] = 3.0
    driver.feed(moved, 1.0, advance=False)   # the same stamp, other numbers
    assert len(driver.online.replay) == 1
    driver.stamp_ns -= 10 * DT_NS   # the clock went back
    driver.feed(FLIPPED, 1.0)
    assert len(driver.online.replay) == 1 and driver.loop.counts["stamps_back"] == 1
    driver.feed(FLIPPED, 1.0)
    assert len(driver.online.replay) == 2


def test_a_run_of_states_with_one_stamp_is_a_stopped_clock_and_is_warned_of() -> None:
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(FLIPPED, [1.0, 1.0])
    moved = FLIPPED.copy()
    for k in range(1, REPEATED_STAMPS_WARN + 1):
        moved[0] = 3.0 + k
        driver.feed(moved, 1.0, advance=False)   # the clock stands still, the robot moves
        assert driver.loop.counts["stamps_repeated"] == k
        assert any("stamps stopped advancing" in w for w in driver.warnings) == (k >= REPEATED_STAMPS_WARN)
    assert f"{REPEATED_STAMPS_WARN} states in a row" in driver.warnings[-1]
    assert len(driver.online.replay) == 1   # no transition across any of them
    driver.feed(FLIPPED, 1.0)   # the clock goes on: transitions again, from the last moved state
    assert len(driver.online.replay) == 2 and driver.loop.counts["stamps_repeated"] == REPEATED_STAMPS_WARN


def test_a_stamp_that_leaps_ahead_is_a_jump_and_no_time_in_distribution() -> None:
    # Once stored as one transition, and counted as 1.5 s in distribution: back to task mode
    # on the second in-distribution state.
    driver = Driver()   # in_distribution_exit_s 0.5 s: 10 HalfCheetah states
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(UPRIGHT, [0.1, 0.1])
    stored = len(driver.online.replay)
    driver.stamp_ns += (STAMP_LEAP_PERIODS + 10) * DT_NS
    driver.feed(UPRIGHT, 0.1)
    assert driver.loop.counts["stamps_leapt"] == 1 and len(driver.online.replay) == stored
    assert driver.loop.mode == RETRAINING_MODE and "leapt 1.550 s ahead (31 control periods" in driver.warnings[-1]
    driver.stamp_ns += (STAMP_LEAP_PERIODS - 1) * DT_NS   # a gap of the bound itself: a transition
    driver.feed(UPRIGHT, 0.1)
    assert driver.loop.counts["stamps_leapt"] == 1 and len(driver.online.replay) == stored + 1
    assert driver.loop.mode == TASK_MODE   # 1.0 s in distribution since the leap's state


def test_a_bad_state_is_refused_gets_no_command_and_breaks_the_transition() -> None:
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.feed(FLIPPED, 1.0)
    bad = FLIPPED.copy()
    bad[4] = math.nan
    result = driver.loop.step(driver.state(bad), driver.sent.append)
    assert result.rejected is not None and "finite" in result.rejected and len(driver.sent) == 1
    driver.feed(FLIPPED, 1.0)
    assert len(driver.online.replay) == 0   # nothing across the refused state


@pytest.mark.parametrize("sync_updates", [True, False])
def test_a_non_finite_action_is_never_sent_the_trained_policy_acts_and_retraining_ends(sync_updates: bool) -> None:
    driver = Driver(sync_updates=sync_updates)
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.feed(FLIPPED, 1.0)
    def spoil() -> None:   # the acting weights gone bad: every action NaN (clipping keeps it)
        with torch.no_grad():
            for parameter in driver.online.acting_policy.parameters():
                parameter.fill_(math.nan)

    spoil()
    obs = TASK.observation(FLIPPED, np.zeros(9))
    torch.manual_seed(3)   # the loop's draws: the bad policy's sample, then the fallback's masks
    driver.online.act(obs, deterministic=False)
    trained = driver.online.agent.act_trained(obs)
    torch.manual_seed(3)
    driver.feed(FLIPPED, 1.0)
    assert driver.loop.counts["nonfinite_actions"] == 1 and len(driver.sent) == 2
    np.testing.assert_allclose(driver.sent[-1], np.clip(trained, -1.0, 1.0))
    assert any("the trained policy acts instead" in warning for warning in driver.warnings), driver.warnings
    driver.feed(FLIPPED, 1.0)
    assert driver.loop.mode == TASK_MODE and "learner error: the policy's action came out non-finite" in \
        driver.switches[-1][2]
    # Task mode with weights still bad: the trained policy goes on acting, a command every state.
    spoil()
    driver.feed(FLIPPED, 1.0)
    assert len(driver.sent) == 4 and all(np.isfinite(action).all() for action in driver.sent)
    assert driver.loop.counts["nonfinite_actions"] >= 2


def test_random_steps_act_uniformly_from_the_seed_then_the_policy() -> None:
    driver = Driver(random_steps=3)
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(FLIPPED, [1.0] * 5)
    expected = np.random.default_rng(7).uniform(-np.ones(SPEC.action_size), np.ones(SPEC.action_size), (3, 6))
    # Real time (no sync_updates): a command goes out before the transition that ended in its
    # state is stored; the random phase counts that one already: exactly 3 random actions.
    assert np.allclose(np.stack(driver.sent[:3]), expected)
    assert len(driver.online.replay) == 4
    assert not np.allclose(driver.sent[3], np.random.default_rng(7).uniform(-1, 1, (4, 6))[3])
    lockstep = Driver(random_steps=3, sync_updates=True)
    lockstep.loop.set_mode(RETRAINING_MODE, "test")
    lockstep.run(FLIPPED, [1.0] * 5)
    assert np.allclose(np.stack(lockstep.sent[:3]), expected)
    assert not np.allclose(lockstep.sent[3], np.random.default_rng(7).uniform(-1, 1, (4, 6))[3])


def test_the_episode_log_records_the_cut_episode_and_the_switch_back(tmp_path) -> None:
    driver = Driver(tmp_path)
    driver.run(UPRIGHT, [0.1] * 4)
    driver.run(FLIPPED, [0.9] * 3)         # detected at the 7th state: the task episode is cut
    driver.run(FLIPPED, [0.9] * 2)
    driver.run(UPRIGHT, [0.3] * 12)        # up, and back in task 10 states later
    assert driver.loop.mode == TASK_MODE
    driver.run(FLIPPED, [0.3] * 2)         # down again, and d^u does not say so: task mode goes on
    assert driver.loop.mode == TASK_MODE
    driver.loop.settings.max_episode_steps = driver.loop.episode_steps + 1
    assert driver.feed(UPRIGHT, 0.1).episode_over
    cut, back = read_episode_log(driver.log_path)
    assert (cut.start_mode, cut.end_mode, cut.end, cut.steps) == (TASK_MODE, TASK_MODE, "switched", 6)
    assert cut.first_in_distribution_step == 0 and cut.total_steps == 6
    assert cut.left_distribution_step == 4   # the first flipped state
    assert (back.start_mode, back.end_mode, back.end) == (RETRAINING_MODE, TASK_MODE, "truncated")
    assert back.first_in_distribution_step == 3 and back.switch_to_task_step == 13
    # 15: the step in flight at the switch back counts in the episode (its action was retraining's)
    assert back.left_distribution_step == 15 == back.steps - 2 and back.stayed_in_after_switch is False
    assert back.total_steps == 6 + back.steps and back.stamp_s == pytest.approx(driver.stamp_ns * 1e-9)


def test_stale_input_drops_the_episode_with_a_row_and_no_transition_across_the_gap(tmp_path) -> None:
    driver = Driver(tmp_path)
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(FLIPPED, [1.0] * 4)
    driver.loop.drop_episode()
    driver.loop.drop_episode()   # nothing in progress: no second row
    driver.run(FLIPPED, [1.0] * 2)
    assert len(driver.online.replay) == 3 + 1 and driver.loop.episode_steps == 1
    (dropped,) = read_episode_log(driver.log_path)
    assert (dropped.end, dropped.steps, dropped.total_steps) == ("dropped", 3, 3)


def test_a_node_that_stops_mid_episode_logs_the_steps_it_ran(tmp_path) -> None:
    """policy_node at shutdown: the cut episode gets a row of its own, so a run continued
    later counts its steps (they were run, and learned from)."""
    driver = Driver(tmp_path)
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(FLIPPED, [1.0] * 5)
    driver.loop.drop_episode("stopped")
    (stopped,) = read_episode_log(driver.log_path)
    assert (stopped.start_mode, stopped.end, stopped.steps, stopped.total_steps) == (RETRAINING_MODE, "stopped", 4, 4)
    assert stopped.episode_return == 0.0 and not stopped.whole_task_mode


def test_a_whole_task_mode_episode_below_the_floor_goes_back_to_retraining() -> None:
    driver = Driver(max_episode_steps=4, task_return_floor=1e6)
    driver.run(UPRIGHT, [0.1] * 4)
    result = driver.feed(UPRIGHT, 0.1)   # the time limit: standing still returns far below the floor
    assert result.episode_over and driver.loop.mode == RETRAINING_MODE
    assert "below task_return_floor" in driver.switches[-1][2]
    # Off (0), or an episode that was partly retraining, or retraining disabled: no switch.
    for settings in ({"task_return_floor": 0.0}, {"task_return_floor": 1e6, "retraining_enabled": False}):
        other = Driver(max_episode_steps=4, **settings)
        other.run(UPRIGHT, [0.1] * 5)
        assert other.loop.mode == TASK_MODE, settings
    partly = Driver(max_episode_steps=4, task_return_floor=1e6, in_distribution_exit_s=0.05)
    partly.loop.set_mode(RETRAINING_MODE, "test")
    partly.run(UPRIGHT, [0.1, 0.1, 0.1])   # back in task mode within the episode
    assert partly.loop.mode == TASK_MODE
    partly.run(UPRIGHT, [0.1, 0.1])
    assert partly.loop.mode == TASK_MODE


def test_back_to_task_waits_for_the_minimum_retraining_steps() -> None:
    driver = Driver(min_retraining_steps=20)
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(UPRIGHT, [0.1] * 20)   # in-distribution for 0.95 s, but only 19 steps retrained
    assert driver.loop.mode == RETRAINING_MODE
    driver.feed(UPRIGHT, 0.1)          # the 20th step
    assert driver.loop.mode == TASK_MODE


def test_a_rule_threshold_below_the_own_criterion_epsilon_is_a_warning() -> None:
    """d^u between the two would switch to retraining and count as in distribution for the
    switch back: back and forth (the fallen Hopper's d^u of about 0.2 sits there)."""
    low = DetectionSettings(0.2, 3, 1, 0.05)
    warned = Driver(detection=low).warnings
    assert len(warned) == 1 and "uncertainty_threshold 0.2 is below own_criterion_epsilon 0.4" in warned[0]
    assert Driver(detection=low, criterion="explicit").warnings == []   # the task's predicate decides the way back
    assert Driver(detection=DetectionSettings(0.4, 3, 1, 0.05)).warnings == []
    driver = Driver()
    driver.loop.set_detection(low)                                      # at run time: the rule ...
    assert len(driver.warnings) == 1 and driver.loop.detector.settings == low
    driver.loop.apply_changes({"criterion": "explicit"})
    driver.loop.apply_changes({"own_criterion_epsilon": 0.5})
    assert len(driver.warnings) == 1                                    # explicit: no conflict
    driver.loop.apply_changes({"criterion": "own"})                     # ... or the criterion
    assert len(driver.warnings) == 2 and "below own_criterion_epsilon 0.5" in driver.warnings[1]


def test_the_status_reports_the_whole_rule_as_the_monitor_does() -> None:
    status = Driver(detection=DetectionSettings(0.55, 4, 2, 0.07)).loop.status()
    rule = {key: status[key] for key in ("threshold", "hysteresis", "confirm_states", "smoothing_states")}
    assert rule == {"threshold": 0.55, "hysteresis": 0.07, "confirm_states": 4, "smoothing_states": 2}


def test_a_learner_failure_reported_after_the_learner_recovered_counts_for_nothing() -> None:
    """The learner thread reports a failure just after setting it; a switch to task and back
    (which recovers the learner) may come in between: the late report must not end retraining."""
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    assert driver.online.error is None
    driver.loop.learner_failure = "non-finite losses after update 7"   # late, already recovered from
    driver.feed(FLIPPED, 1.0)
    assert driver.loop.mode == RETRAINING_MODE

def test_the_step_in_flight_at_the_switch_back_to_task_counts_in_the_episode() -> None:
    driver = Driver(criterion="explicit")   # back to task after 0.5 s in distribution
    driver.loop.set_mode(RETRAINING_MODE, "test")
    fed = 0
    while driver.loop.mode == RETRAINING_MODE:
        driver.feed(UPRIGHT, 0.1)
        fed += 1
    stored = len(driver.online.replay)
    driver.run(UPRIGHT, [0.1] * 5)
    assert driver.loop.episode_steps == fed + 5 - 1          # every state after the first ends a step
    assert len(driver.online.replay) == stored                # the task-mode steps are not stored


def test_an_operator_switch_to_task_keeps_the_step_in_flight_in_the_episode() -> None:
    driver = Driver()
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(FLIPPED, [0.9] * 4)
    driver.loop.set_mode(TASK_MODE, "service")
    driver.loop.disarm("service")
    driver.run(FLIPPED, [0.9] * 3)
    assert driver.loop.episode_steps == 6


def test_leaving_the_distribution_across_a_jump_ends_the_episode_and_stores_nothing(tmp_path) -> None:
    driver = Driver(tmp_path)
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.feed(FLIPPED, 0.9)
    driver.run(UPRIGHT, [0.1, 0.1])   # came back
    stored = len(driver.online.replay)
    driver.distance.script.append(0.9)
    # The same stamp with other numbers: a jump, out of distribution.
    result = driver.loop.step(RobotState(FLIPPED.copy(), np.zeros(9), driver.stamp_ns), driver.sent.append)
    assert result.episode_over and result.terminated
    assert len(driver.online.replay) == stored
    (episode,) = read_episode_log(driver.log_path)
    assert episode.end == "terminated" and episode.first_in_distribution_step == 1
    assert episode.left_distribution_step == 2 == episode.steps   # the episode log says where it left


def test_a_jump_into_the_distribution_counts_as_having_been_in(tmp_path) -> None:
    driver = Driver(tmp_path)
    driver.loop.set_mode(RETRAINING_MODE, "test")
    driver.run(FLIPPED, [0.9, 0.9])
    driver.distance.script.append(0.1)
    driver.loop.step(RobotState(UPRIGHT.copy(), np.zeros(9), driver.stamp_ns), driver.sent.append)   # jump in
    result = driver.feed(FLIPPED, 0.9)
    assert result.episode_over and result.terminated
    (episode,) = read_episode_log(driver.log_path)
    assert episode.first_in_distribution_step == 1 and episode.left_distribution_step == 2


def test_a_non_finite_d_u_is_warned_of_and_counted() -> None:
    driver = Driver()
    driver.run(UPRIGHT, [0.1, math.nan, 0.1])
    assert driver.warnings == ["d^u came out non-finite: taken as 1, the worst case"]
    assert driver.loop.status()["nonfinite_distances"] == 1 and len(driver.sent) == 3
