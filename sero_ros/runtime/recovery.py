"""The per-state logic of online recovery, ROS-free: a robot state in, a command out.

``RecoveryLoop`` owns the mode machine (task / retraining, the decision rule's switch, the
exit by the criterion, re-arming), the study's episode rules, the transition assembly with
the d^u of exactly its states, and the learner calls. policy_node is its ROS shell
(messages, services, the reset handshake, diagnostics); docs/DESIGN.md, "policy_node",
says what the modes do.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from sero_ros.core.detection import DetectionSettings, OodDetector
from sero_ros.runtime.episode_log import EpisodeLog, EpisodeRecord
from sero_ros.tasks.base import OodEpisode, Task

if TYPE_CHECKING:   # the loop is handed them; sim_bridge's imports of this module stay without torch
    from sero_ros.core.online import LoopLearner
    from sero_ros.core.uncertainty import UncertaintyEstimator

TASK_MODE, RETRAINING_MODE = "task", "retraining"
MODES = (TASK_MODE, RETRAINING_MODE)
REARM_STATES = 10
"""Consecutive states with d^u below the threshold that re-arm the automatic switch."""
REPEATED_STAMPS_WARN = 3
"""States in a row with the stamp of the state before (and other numbers) that are warned of:
one is a robot moved without time passing, a run of them a clock that stopped."""
STAMP_LEAP_PERIODS = 20
"""A stamp further ahead of the state before than this many of the task's control periods is a
jump (HalfCheetah: 1 s): no physical transition, and no time in distribution."""
RUN_TIME_SETTINGS = ("own_criterion_epsilon", "criterion", "retraining_enabled", "in_distribution_exit_s",
                     "min_retraining_steps", "task_return_floor")
"""LoopSettings fields that may change between states (policy_node's run-time parameters)."""
_LEARNER_FIELDS = {"aux_coef": "aux_coef", "upc_coef": "upc_coef", "criterion": "criterion",
                   "own_criterion_epsilon": "uncertainty_threshold"}
"""Run-time settings of the learner: the loop's name -> LearnerConfig's (epsilon is the learner's threshold)."""


@dataclass(frozen=True)
class RobotState:
    """One state of the robot in the task's MuJoCo order."""

    qpos: np.ndarray
    qvel: np.ndarray
    stamp_ns: int
    """The message's header stamp; for an unstamped message (``stamped`` false) its receive time."""
    received_ns: int = 0
    """Wall-clock (system time) ns when the message arrived; 0 when the middleware does not say."""
    stamped: bool = True
    """False: the message's stamp was zero, ROS's "not set" (a driver that does not stamp)."""

    def same_as(self, other: RobotState | None) -> bool:
        """The same stamp and the same numbers: a republication of ``other``. Never true for
        unstamped states: each has its own receive time, so a robot standing still (identical
        numbers) is a new state every time."""
        return (other is not None and self.stamp_ns == other.stamp_ns
                and np.array_equal(self.qpos, other.qpos) and np.array_equal(self.qvel, other.qvel))


@dataclass
class LoopSettings:
    """What the loop decides with; the fields marked run-time may change between states."""

    own_criterion_epsilon: float
    """Run-time. The own criterion: in-distribution while d^u < epsilon."""
    criterion: str = "own"
    """Run-time. ``own`` or ``explicit`` (the task's predicate): when retraining may end."""
    retraining_enabled: bool = True
    """Run-time. The decision rule's flag switches to retraining by itself."""
    in_distribution_exit_s: float = 10.0
    """Run-time. Back to task after this long (state stamps) in-distribution; 0: never."""
    min_retraining_steps: int = 0
    """Run-time. Back to task only after at least this many steps since the switch to
    retraining (time to learn: getting up is quicker than relearning the task); 0: any time."""
    task_return_floor: float = 0.0
    """Run-time. A whole task-mode episode of full length that returns less goes back to
    retraining (in-distribution is not yet doing the task); 0: off."""
    episodic: bool = True
    """A simulator resets episodes; False (a real robot): nothing terminates."""
    max_episode_steps: int = 1000
    random_steps: int = 0
    """Retraining's first transitions (counted in the replay buffer) act uniformly at random."""
    sync_updates: bool = False
    """Lock-step simulation: a retraining state waits until the learner took the updates owed."""


@dataclass
class _Pending:
    """A command sent, waiting for the state it leads to."""

    state: RobotState
    obs: np.ndarray
    action: np.ndarray
    in_distribution: bool
    uncertainty: float
    mode: str


@dataclass(frozen=True)
class StepResult:
    episode_over: bool = False
    """The episode ended at this state (no command was sent): the caller resets the simulator."""
    terminated: bool = False
    rejected: str | None = None
    """Why the state was refused (no command, nothing stored); None: taken."""


def _ignore(message: str) -> None:
    pass


def method_name(criterion: str) -> str:
    """The learner's method for a loop's ``criterion``: the own criterion is SeRO+OC."""
    return "sero-oc" if criterion == "own" else "sero"


def _learner_changes(changes: dict[str, object]) -> dict[str, object]:
    """The learner's part of run-time changes, by LearnerConfig's names."""
    return {_LEARNER_FIELDS[name]: value for name, value in changes.items() if name in _LEARNER_FIELDS}


def check_learner_changes(online: LoopLearner, changes: dict[str, object]) -> None:
    """ValueError or TypeError when ``changes`` (run-time parameter name -> value) would make
    ``online``'s configuration invalid; changes nothing."""
    replace(online.config, **_learner_changes(changes))


def apply_learner_changes(online: LoopLearner, changes: dict[str, object]) -> None:
    """Give ``online`` the ``updates_per_step`` and learner settings (``aux_coef``, ``upc_coef``,
    ``criterion``, ``own_criterion_epsilon``) among ``changes``; it takes them between two updates."""
    if "updates_per_step" in changes:
        online.updates_per_step = changes["updates_per_step"]
    if learner := _learner_changes(changes):
        online.set_config(**learner)


class RecoveryLoop:
    """The online loop of one robot. ``step`` takes each new state; ``send`` gets its action
    (as soon as it is known: in real time before this state's d^u is computed)."""

    def __init__(self, task: Task, online: LoopLearner, estimator: UncertaintyEstimator,
                 detector: OodDetector, settings: LoopSettings, *, action_low: np.ndarray,
                 action_high: np.ndarray, seed: int = 0, episode_log: EpisodeLog | None = None,
                 on_switch: Callable[[str, str, str], None] | None = None,
                 info: Callable[[str], None] = _ignore, warn: Callable[[str], None] = _ignore):
        self.task = task
        self.online = online
        self.estimator = estimator
        self.detector = detector
        self.settings = settings
        self._action_low, self._action_high = action_low, action_high
        self._random_actions = np.random.default_rng(seed)
        self._episode_log = episode_log
        self._on_switch = on_switch or (lambda previous, mode, reason: None)
        self._info, self._warn = info, warn
        self._warn_if_exit_outlasts_an_episode()
        self._warn_if_the_rule_fights_the_criterion()

        self.mode = TASK_MODE
        self.last_state: RobotState | None = None
        self.uncertainty = math.nan
        self.auto_armed = True
        self._below_count = 0
        self._in_since_ns: int | None = None
        self.learner_failure: str | None = None
        self._acting_failure: str | None = None   # the policy's action came out non-finite
        self._pending: _Pending | None = None
        self._new_episode = True
        self.episode_steps = 0
        self.episode_return = 0.0
        self.last_episode_return = math.nan
        self._ood_episode = OodEpisode(been_in_distribution=False)
        self._episode_start_mode = TASK_MODE
        self._first_in_distribution: tuple[int, float] | None = None   # (step, unix time)
        self._switch_to_task: tuple[int, float] | None = None          # (step, unix time)
        self._left_distribution_step = -1   # first step out again after being in; -1: none
        self._episode_index = 0
        self.total_steps = 0
        self._retraining_steps = 0   # since the last switch to retraining
        self.counts = dict(transitions=0, episodes=0, terminations=0, truncations=0, switches=0,
                           store_errors=0, held_states=0, stamps_back=0, stamps_repeated=0, stamps_leapt=0,
                           nonfinite_actions=0)
        self._repeated_in_a_row = 0   # states in a row with the stamp of the one before

    # --- modes ---------------------------------------------------------------------------
    def set_mode(self, mode: str, reason: str) -> None:
        """Switch to ``mode`` (TASK_MODE or RETRAINING_MODE; nothing when already there): learning
        starts or stops, and ``on_switch`` is told with ``reason``."""
        if mode == self.mode:
            return
        self.detector.reset()
        if not self._new_episode:
            if mode == RETRAINING_MODE:
                self._log_episode("switched")   # the task-mode episode ends; a retraining one starts
            elif self._switch_to_task is None:
                self._switch_to_task = (self.episode_steps, time.time())
        previous, self.mode = self.mode, mode
        self._in_since_ns = None
        self.counts["switches"] += 1
        if mode == RETRAINING_MODE:
            self._retraining_steps = 0
            self.learner_failure = self._acting_failure = None
            self.auto_armed = True
            self.online.set_enabled(True)
            self._new_episode = True  # a retraining episode starts at the next state
        else:
            self.online.set_enabled(False)
            self.online.publish_now()   # act with the latest learned weights
        self._on_switch(previous, mode, reason)

    def disarm(self, why: str) -> None:
        """No automatic switch to retraining until d^u has been below the threshold again: an
        operator's 'task' (or a learner failure) is not undone by the very next OOD state."""
        threshold = self.detector.settings.threshold
        if self.auto_armed and self.uncertainty > threshold:
            self._info(f"{why}: automatic retraining resumes once d^u < {threshold:g}")
        self.auto_armed = False
        self._below_count = 0

    def check_learner(self) -> None:
        """A failed learner (``learner_failure`` set from its thread) or a policy that acted
        non-finite ends retraining here. A learner failure counts only while the learner still
        says so: its report may come late, after a switch back to retraining recovered it."""
        # Read, never cleared here: a new failure may be reported meanwhile from the learner's thread.
        failure = self._acting_failure or (self.learner_failure if self.online.error is not None else None)
        if failure is not None and self.mode == RETRAINING_MODE:
            self.set_mode(TASK_MODE, f"learner error: {failure}")
            self.disarm("the learner failed")

    def drop_episode(self, end: str = "dropped") -> None:
        """The state stream broke off (stale input, deactivation: ``dropped``) or the node
        stops (``stopped``): no transition across the gap, the episode in progress is logged
        with its steps so far, and the next state starts a new episode."""
        if not self._new_episode:
            self._log_episode(end)
        self._pending = None
        self._new_episode = True
        self.last_state = None
        # Nothing counts across the gap: not time in distribution, nor states in a row.
        self._in_since_ns = None
        self.detector.reset()
        self._below_count = 0

    # --- run-time changes ------------------------------------------------------------------
    def check_changes(self, changes: dict[str, object]) -> None:
        """ValueError or TypeError when ``changes`` (setting name -> value) would make the
        learner's configuration invalid; changes nothing."""
        check_learner_changes(self.online, changes)

    def apply_changes(self, changes: dict[str, object]) -> None:
        """Apply run-time changes (names of RUN_TIME_SETTINGS, ``updates_per_step``, ``aux_coef``,
        ``upc_coef``); the learner takes its part between two updates."""
        for name, value in changes.items():
            if name in RUN_TIME_SETTINGS:
                setattr(self.settings, name, value)
        if "in_distribution_exit_s" in changes:
            self._warn_if_exit_outlasts_an_episode()
        if {"own_criterion_epsilon", "criterion"} & changes.keys():
            self._warn_if_the_rule_fights_the_criterion()
        apply_learner_changes(self.online, changes)

    def set_detection(self, settings: DetectionSettings) -> None:
        """New decision-rule settings (a run-time parameter change); the detector starts over."""
        self.detector.configure(settings)
        self._warn_if_the_rule_fights_the_criterion()

    def _warn_if_the_rule_fights_the_criterion(self) -> None:
        """Under the own criterion, a rule threshold below epsilon sends states with d^u between
        the two to retraining, while the same states count as in distribution for the switch
        back (and for the reward): the policy would go back and forth. Said, not refused: the
        user may mean it for a while."""
        threshold, epsilon = self.detector.settings.threshold, self.settings.own_criterion_epsilon
        if self.settings.criterion == "own" and threshold < epsilon:
            self._warn(f"uncertainty_threshold {threshold:g} is below own_criterion_epsilon {epsilon:g}: "
                       f"states with d^u between them switch to retraining and count as in distribution for the "
                       f"switch back, so the policy would go back and forth; raise the threshold to at least "
                       f"{epsilon:g} or use criterion explicit")

    def _warn_if_exit_outlasts_an_episode(self) -> None:
        """An exit time no episode lasts means retraining never ends by itself (the time in
        distribution starts again with each episode): a misconfiguration, said once."""
        settings = self.settings
        episode_s = settings.max_episode_steps * self.task.spec.dt
        if settings.episodic and 0 < episode_s <= settings.in_distribution_exit_s:
            self._warn(f"in_distribution_exit_s {settings.in_distribution_exit_s:g} s is not shorter than an "
                       f"episode ({settings.max_episode_steps} steps of {self.task.spec.dt:g} s = {episode_s:g} s): "
                       "retraining will never go back to task mode by itself")

    def status(self) -> dict[str, object]:
        """The loop's figures for diagnostics: mode, learner, d^u and the rule, the episode, counts."""
        config, rule = self.online.config, self.detector.settings
        return {
            "mode": self.mode, "task": self.task.spec.name, "method": method_name(self.settings.criterion),
            **self.online.stats().as_values(),
            "uncertainty_distance": round(self.uncertainty, 6), "threshold": rule.threshold,
            "hysteresis": rule.hysteresis, "confirm_states": rule.confirm_states,
            "smoothing_states": rule.smoothing_states,
            "epsilon": self.settings.own_criterion_epsilon, "nonfinite_distances": self.estimator.nonfinite_distances,
            "retraining_enabled": self.settings.retraining_enabled, "auto_armed": self.auto_armed,
            "criterion": self.settings.criterion, "aux_coef": config.aux_coef, "upc_coef": config.upc_coef,
            "total_steps": self.total_steps, "episode_steps": self.episode_steps,
            "episode_return": round(self.episode_return, 3),
            "last_episode_return": round(self.last_episode_return, 3), **self.counts,
        }

    # --- states --------------------------------------------------------------------------
    def step(self, state: RobotState, send: Callable[[np.ndarray], None]) -> StepResult:
        """Take one new state (not a republication: ``state.same_as(last_state)`` is the
        caller's to answer)."""
        last = self.last_state
        if self.settings.sync_updates and self.mode == RETRAINING_MODE and self.online.behind():
            # Lock-step sim: the sim waits for this state's command, so this state waits until
            # the learner has taken the updates owed (the GIL is released meanwhile); at most
            # core.online.HOLD_LIMIT_S.
            self.counts["held_states"] += 1
            self.online.wait_until_caught_up()
        try:
            obs = self.task.checked_observation(state.qpos, state.qvel)
        except ValueError as error:
            self._pending = None   # no transition across a state that was never taken
            return StepResult(rejected=str(error))
        jump = self._is_jump(state, last)
        self.last_state = state

        in_distribution = self.task.is_in_distribution(state.qpos, state.qvel)
        self.check_learner()

        terminated = truncated = False
        completed = None   # the step that ended in this state, when it is to be stored
        if self._new_episode:
            self._start_episode(in_distribution)
        elif jump:
            self._pending = None   # s -> this state is no physical transition
            # The OOD task's rule still sees the state (no step, so no reward): out again after
            # having been in ends a retraining episode, with nothing stored (no transition leads here).
            _, leaves_again = self._ood_episode.step(0.0, in_distribution)
            self._note_distribution(in_distribution, leaves_again)
            terminated = self.settings.episodic and self.mode == RETRAINING_MODE and leaves_again
        elif self._pending is not None:
            terminated, truncated, completed = self._complete_step(state, in_distribution)

        if self.settings.episodic and (terminated or truncated):
            # No command for an episode's last state, so d^u has no deadline here.
            distance = self._distance(obs)
            episode_over = not self._update_mode(state, in_distribution, distance)
            if episode_over:
                self._end_episode(terminated)
            else:   # a retraining episode begins at this state instead: answered like any other
                self._act(state, obs, in_distribution, distance, send)
            self._store(completed, obs, terminated, distance)
            return StepResult(episode_over=episode_over, terminated=terminated)
        if self.settings.sync_updates:
            # Lock-step: the sim waits for the command, the learner for this transition, and
            # the learner sets the pace. So the transition goes first.
            distance = self._distance(obs)
            self._store(completed, obs, terminated, distance)
            self._act(state, obs, in_distribution, distance, send)
        else:
            # Real time: the command goes out first; this state's d^u, which takes about as
            # long as everything else, follows. The learner's update of the transition then
            # overlaps the wait for the next state.
            self._act(state, obs, in_distribution, math.nan, send, storing=completed is not None)
            distance = self._pending.uncertainty = self._distance(obs)
            self._store(completed, obs, terminated, distance)
        # The command went out in the mode the states before chose: a switch this d^u
        # triggers applies from the next state (after the rule's confirm states anyway).
        acted = self._pending
        if self._update_mode(state, in_distribution, distance):
            self._pending = acted   # the retraining episode starts here, with a task-mode step
        return StepResult()

    def _distance(self, obs: np.ndarray) -> float:
        distance = self.estimator.state_distance(obs, on_nonfinite=self._warn)
        self.uncertainty = distance
        return distance

    def _act(self, state: RobotState, obs: np.ndarray, in_distribution: bool, distance: float,
             send: Callable[[np.ndarray], None], storing: bool = False) -> None:
        """Send the command for ``state``; its step waits in ``_pending`` (``distance``: its
        d^u, NaN until known). ``storing``: the transition that ended in ``state`` is stored
        after the command (real time), so the random phase counts it already."""
        if self.mode == RETRAINING_MODE and self.online.buffer_size + storing < self.settings.random_steps:
            action = self._random_actions.uniform(self._action_low, self._action_high)
        else:
            action = self.online.act(obs, deterministic=self.mode == TASK_MODE).astype(np.float64)
            if not np.isfinite(action).all():
                # Weights gone bad (clipping keeps NaN): the trained policy, pi_org, acts
                # instead, so the robot is never left without a command, and retraining ends
                # at the next state.
                self.counts["nonfinite_actions"] += 1
                why = f"the policy's action came out non-finite ({action.tolist()}): the trained policy acts instead"
                self._warn(why)
                if self.mode == RETRAINING_MODE:
                    self._acting_failure = why
                action = self.online.agent.act_trained(obs).astype(np.float64)
            np.clip(action, self._action_low, self._action_high, out=action)
        self._pending = _Pending(state, obs, action, in_distribution, distance, self.mode)
        send(action)

    def _update_mode(self, state: RobotState, in_distribution: bool, distance: float) -> bool:
        """Automatic switches; True when a retraining episode starts at this state."""
        if self.mode == TASK_MODE:
            threshold = self.detector.settings.threshold
            if distance < threshold:
                self._below_count += 1
                if self._below_count >= REARM_STATES and not self.auto_armed:
                    self.auto_armed = True
                    # A flag raised while disarmed may still be up (it falls only below the
                    # threshold minus the hysteresis): only OOD states from now on may switch.
                    self.detector.reset()
            else:
                self._below_count = 0
            if self.detector.update(distance) and self.auto_armed:
                why = (f"d^u {distance:.3f} (smoothed {self.detector.smoothed:.3f}) above {threshold:g} for "
                       f"{self.detector.settings.confirm_states} states, at the state stamped "
                       f"{state.stamp_ns * 1e-9:.3f} s")
                if self.settings.retraining_enabled:
                    self.set_mode(RETRAINING_MODE, why)
                    self._start_episode(in_distribution)  # the retraining episode starts here
                    return True
                self._warn(f"{why}, retraining_enabled is false")
            return False
        settings = self.settings
        inside = distance < settings.own_criterion_epsilon if settings.criterion == "own" else in_distribution
        if not inside:
            self._in_since_ns = None
            return False
        if self._in_since_ns is None:
            self._in_since_ns = state.stamp_ns
        elif settings.in_distribution_exit_s > 0 and self._retraining_steps >= settings.min_retraining_steps and (
                (state.stamp_ns - self._in_since_ns) * 1e-9 >= settings.in_distribution_exit_s):
            self.set_mode(TASK_MODE, f"in-distribution ({settings.criterion} criterion) for "
                                     f"{(state.stamp_ns - self._in_since_ns) * 1e-9:.1f} s")
        return False

    def _is_jump(self, state: RobotState, last: RobotState | None) -> bool:
        """Whether ``last`` -> ``state`` is no physical transition, counted and warned of: the
        same stamp with other numbers (the robot moved without time passing; a run of them is
        a stopped clock), a stamp that goes back (a clock reset, a replayed bag) or one that
        leaps ahead more than STAMP_LEAP_PERIODS control periods (a pause: the timers would
        count it as time in distribution). After a jump in time the timers start again."""
        if last is None:
            self._repeated_in_a_row = 0
            return False
        gap_ns = state.stamp_ns - last.stamp_ns
        self._repeated_in_a_row = self._repeated_in_a_row + 1 if gap_ns == 0 else 0
        if gap_ns == 0:
            self.counts["stamps_repeated"] += 1
            if self._repeated_in_a_row >= REPEATED_STAMPS_WARN:
                self._warn(f"state stamps stopped advancing ({self._repeated_in_a_row} states in a row "
                           f"stamped {state.stamp_ns * 1e-9:.3f} s, each moved): no transition is stored and "
                           "the in-distribution timer stands still; is the robot's clock frozen?")
            return True
        if gap_ns < 0:
            self.counts["stamps_back"] += 1
            self._in_since_ns = None
            self._warn(f"state stamp went back {-gap_ns * 1e-9:.3f} s (a clock reset or a replayed bag?): "
                       "taken as a jump, no transition across it, timers restarted")
            return True
        periods = gap_ns * 1e-9 / self.task.spec.dt
        if periods > STAMP_LEAP_PERIODS:
            self.counts["stamps_leapt"] += 1
            self._in_since_ns = None
            self._warn(f"state stamp leapt {gap_ns * 1e-9:.3f} s ahead ({periods:.0f} control periods; states "
                       "lost or the clock stepped?): taken as a jump, no transition across it, timers restarted")
            return True
        return False

    # --- episodes and transitions --------------------------------------------------------
    def _start_episode(self, in_distribution: bool) -> None:
        # A new episode starts from a reset: the states before it are another situation's, and
        # the rule starts afresh (as sero calibrate measures it, episode by episode).
        self.detector.reset()
        self._new_episode = False
        self._pending = None
        self.episode_steps = 0
        self.episode_return = 0.0
        self._ood_episode = OodEpisode(been_in_distribution=in_distribution)
        self._episode_start_mode = self.mode
        self._first_in_distribution = (0, time.time()) if in_distribution else None
        self._switch_to_task = None
        self._left_distribution_step = -1

    def _complete_step(self, state: RobotState, in_distribution: bool
                       ) -> tuple[bool, bool, tuple[_Pending, float] | None]:
        """Episode bookkeeping of the step that ended in ``state``; the step and its task
        reward when its transition is to be stored (taken and completed in retraining)."""
        pending, self._pending = self._pending, None
        # Retraining is the OOD task: its r^e pays the alive bonus on every step.
        task_reward = self.task.task_reward(pending.state.qpos, state.qpos, state.qvel, pending.action,
                                            ood_task=self.mode == RETRAINING_MODE)
        self.episode_steps += 1
        self.total_steps += 1
        self._retraining_steps += self.mode == RETRAINING_MODE
        # The OOD task's rules score the episode in both modes; only retraining terminates by them
        # (in task mode a robot that falls is not reset away: noticing it is the loop's job).
        score, leaves_again = self._ood_episode.step(task_reward, in_distribution)
        self.episode_return += score
        self._note_distribution(in_distribution, leaves_again)
        episodic = self.settings.episodic
        terminated = episodic and self.mode == RETRAINING_MODE and leaves_again
        truncated = episodic and not terminated and self.episode_steps >= self.settings.max_episode_steps
        stored = pending.mode == RETRAINING_MODE and self.mode == RETRAINING_MODE
        return terminated, truncated, (pending, task_reward) if stored else None

    def _note_distribution(self, in_distribution: bool, leaves_again: bool) -> None:
        """The episode log's milestones: the first in-distribution state, the first exit after it."""
        if leaves_again and self._left_distribution_step < 0:
            self._left_distribution_step = self.episode_steps
        if in_distribution and self._first_in_distribution is None:
            self._first_in_distribution = (self.episode_steps, time.time())

    def _store(self, completed: tuple[_Pending, float] | None, next_obs: np.ndarray, terminated: bool,
               next_distance: float) -> None:
        """Store the transition of ``completed`` ending in ``next_obs`` (nothing for None)."""
        if completed is None:
            return
        pending, task_reward = completed
        try:
            self.online.add_transition(pending.obs, pending.action, next_obs, task_reward, terminated,
                                       pending.in_distribution, pending.uncertainty, next_distance)
            self.counts["transitions"] += 1
        except ValueError as error:
            self.counts["store_errors"] += 1
            self._warn(f"transition not stored: {error}")

    def _end_episode(self, terminated: bool) -> None:
        self.counts["episodes"] += 1
        self.counts["terminations" if terminated else "truncations"] += 1
        self.last_episode_return = self.episode_return
        self._info(f"episode {self.counts['episodes']} ({self.mode}) "
                   f"{'terminated' if terminated else 'truncated'} after {self.episode_steps} steps, "
                   f"return {self.episode_return:.1f}")
        self._log_episode("terminated" if terminated else "truncated")
        self._pending = None
        self._new_episode = True
        floor = self.settings.task_return_floor
        whole = self._episode_start_mode == TASK_MODE and self.mode == TASK_MODE and self._switch_to_task is None
        if (floor > 0 and whole and not terminated and self.episode_steps >= self.settings.max_episode_steps
                and self.episode_return < floor and self.settings.retraining_enabled and self.auto_armed):
            self.set_mode(RETRAINING_MODE, f"a whole task-mode episode returned {self.episode_return:.1f}, below "
                                           f"task_return_floor {floor:g}")

    def _log_episode(self, end: str) -> None:
        self._episode_index += 1
        if self._episode_log is None:
            return
        first_step, first_wall = self._first_in_distribution or (-1, math.nan)
        switch_step, switch_wall = self._switch_to_task or (-1, math.nan)
        stamp_s = self.last_state.stamp_ns * 1e-9 if self.last_state is not None else math.nan
        record = EpisodeRecord(
            episode=self._episode_index, start_mode=self._episode_start_mode, end_mode=self.mode, end=end,
            steps=self.episode_steps, episode_return=self.episode_return, total_steps=self.total_steps,
            stamp_s=stamp_s, wall_time=time.time(), first_in_distribution_step=first_step,
            first_in_distribution_wall_time=first_wall, switch_to_task_step=switch_step,
            switch_to_task_wall_time=switch_wall, updates=self.online.updates,
            left_distribution_step=self._left_distribution_step)
        try:
            self._episode_log.append(record)
        except OSError as error:
            self._warn(f"episode_log: row not written: {error!r}")
