"""``sero calibrate``: measure d^u on a robot's shipped policy and choose the decision rule.

Records the per-state d^u of Normal episodes (hours of simulated running, the standard
spawn noise), of pushes into the OOD spawn state in the middle of Normal episodes (what
/sim/push_ood does) and of falls (a knock of random actions in mid-run until the task's
predicate fails, the robot still down PUSH_WINDOW_S later), with the policy acting
deterministically as in task mode. The rule's settings are chosen on one recording and
measured on another (other seeds), so the reported false switches are not the ones the
choice was made on.
"""
from __future__ import annotations

import itertools
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sero_ros.core.agent import Agent, load_for_task
from sero_ros.core.detection import DetectionSettings
from sero_ros.stop_signals import interrupt_on_stop_signals
from sero_ros.tasks import get_task
from sim_bridge.envs import make_env, spawn

PUSH_WINDOW_S = 2.0
"""How long after a push the rule has to fire for the push to count as detected."""
PUSH_AFTER_S = (1.0, 5.0)
"""A push comes after this much Normal running (uniform), so the robot is in its stride."""
KNOCK_MAX_S = 3.0
"""A knock is random actions for at most this long; a robot still up after it is no fall."""
KNOCKS_PER_FALL = 20
"""Knocks tried per fall asked for before giving up (a robot that random actions cannot topple)."""
FALL_CHECK_SEED = 200_000
"""Offset of the seed of the knocks tried before the recordings (``check_falls``): episodes of
their own, apart from the recordings' (``seed``, ``seed + 100000``)."""
DELAY_TARGET_S = 0.25
"""Median detection delay the issue asks for (sim seconds)."""
TARGET_HOURS = 1.0
"""Normal running the targets are stated over: 0 false switches in at least this many sim hours."""
GRID = dict(threshold=(0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95),
            confirm_states=(1, 2, 3, 4, 6, 8, 12, 16),
            smoothing_states=(1, 2, 4, 8, 16))
HYSTERESIS = 0.05
FORMER_DEFAULT = DetectionSettings(threshold=0.4, confirm_states=3, smoothing_states=1, hysteresis=0.05)
"""The rule the nodes shipped with before calibration (docs/results/calibrate_*.json, ``former_default``):
pinned, so the comparison stays with that rule whatever DetectionSettings() becomes."""


class CalibrationError(Exception):
    """A recording that cannot be made as asked."""


@dataclass
class Recording:
    """d^u along the episodes of one recording."""

    dt: float
    normal: list[np.ndarray] = field(default_factory=list)
    """d^u of every in-distribution state of each Normal episode, in order."""
    pushes: list[tuple[np.ndarray, int]] = field(default_factory=list)
    """d^u of a push episode's states, and the index of the first state after the push."""
    ood: list[float] = field(default_factory=list)
    """d^u of the out-of-distribution states after the pushes."""
    falls: list[tuple[np.ndarray, int, int]] = field(default_factory=list)
    """d^u of a fall episode's states, the index of the knock's first state and of the first
    state out of distribution."""
    fallen: list[float] = field(default_factory=list)
    """d^u of the out-of-distribution states after the falls."""

    @property
    def normal_hours(self) -> float:
        """Sim hours of Normal running: the Normal episodes, and the running before each push
        and knock (its false switches count too)."""
        states = sum(len(episode) for episode in self.normal)
        states += sum(pushed_at for _, pushed_at in self.pushes) + sum(knocked_at for _, knocked_at, _ in self.falls)
        return states * self.dt / 3600.0


def record(agent: Agent, task_name: str, hours: float, pushes: int, seed: int,
           progress: bool = True, falls: int = 0) -> Recording:
    """Normal running for ``hours`` of sim time, ``pushes`` pushes and ``falls`` falls, from
    episodes seeded ``seed``, ``seed + 1``, ...; d^u with its own dropout generator, seeded likewise."""
    task = get_task(task_name)
    estimator = agent.uncertainty_estimator(torch.Generator().manual_seed(seed))
    torch.manual_seed(seed)   # the policy's dropout when acting
    env = make_env(task_name, "normal")
    recording = Recording(dt=task.spec.dt)
    rng = np.random.default_rng(seed)
    target_steps = int(hours * 3600.0 / task.spec.dt)
    bar = tqdm(total=target_steps + pushes + falls, disable=not progress, desc=f"calibrate {task_name}", unit="state",
               mininterval=1.0 if sys.stderr.isatty() else 30.0, file=sys.stderr)
    episode_seed = seed
    steps = 0
    while steps < target_steps:
        obs, _ = env.reset(seed=episode_seed)
        episode_seed += 1
        distances = [estimator.state_distance(obs)]
        done = False
        while not done and steps + len(distances) < target_steps:
            obs, _, terminated, truncated, info = env.step(agent.act(obs, deterministic=True))
            done = terminated or truncated
            if info["in_distribution"]:
                distances.append(estimator.state_distance(obs))
        recording.normal.append(np.asarray(distances))
        steps += len(distances)
        bar.update(len(distances))
    push_steps = (int(PUSH_AFTER_S[0] / task.spec.dt), int(PUSH_AFTER_S[1] / task.spec.dt))
    window = int(round(PUSH_WINDOW_S / task.spec.dt))

    def run_a_while() -> tuple[np.ndarray, list[float]]:
        """A new Normal episode run 1-5 s (the robot in its stride): its last obs and d^u so far."""
        nonlocal episode_seed
        obs, _ = env.reset(seed=episode_seed)
        episode_seed += 1
        distances = [estimator.state_distance(obs)]
        for _ in range(int(rng.integers(*push_steps))):
            obs, _, terminated, truncated, _ = env.step(agent.act(obs, deterministic=True))
            if terminated or truncated:
                break
            distances.append(estimator.state_distance(obs))
        return obs, distances

    for _ in range(pushes):
        obs, distances = run_a_while()
        pushed_at = len(distances)
        spawn(env.task, env.sim, "ood", rng)
        obs = env.task.observation(env.sim.qpos, env.sim.qvel)
        for _ in range(window):
            value = estimator.state_distance(obs)
            distances.append(value)
            if not env.task.is_in_distribution(env.sim.qpos, env.sim.qvel):
                recording.ood.append(value)
            obs, *_ = env.step(agent.act(obs, deterministic=True))
        recording.pushes.append((np.asarray(distances), pushed_at))
        bar.update(1)
    knocks = 0
    while len(recording.falls) < falls:
        if knocks == KNOCKS_PER_FALL * falls:
            raise CalibrationError(f"calibrate {task_name}: only {len(recording.falls)} of {falls} falls in "
                                   f"{knocks} knocks of {KNOCK_MAX_S:g} s of random actions; this robot rarely "
                                   "falls from them: ask for fewer (--falls) or none (--falls 0)")
        knocks += 1
        obs, distances = run_a_while()
        knocked_at, fell_at = len(distances), None
        for _ in range(int(KNOCK_MAX_S / task.spec.dt)):
            obs, *_ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
            distances.append(estimator.state_distance(obs))
            if not env.task.is_in_distribution(env.sim.qpos, env.sim.qvel):
                fell_at = len(distances) - 1
                break
        if fell_at is None:
            continue   # still up after the knock
        down = []
        for _ in range(window):
            obs, *_ = env.step(agent.act(obs, deterministic=True))
            distances.append(estimator.state_distance(obs))
            if not env.task.is_in_distribution(env.sim.qpos, env.sim.qvel):
                down.append(distances[-1])
        if env.task.is_in_distribution(env.sim.qpos, env.sim.qvel):
            continue   # a stumble: back up by itself
        recording.falls.append((np.asarray(distances), knocked_at, fell_at))
        recording.fallen += down
        bar.update(1)
    bar.close()
    return recording


def auroc(negatives: np.ndarray, positives: np.ndarray) -> float:
    """Area under the ROC curve of a score telling positives (OOD) from negatives (Normal):
    the chance that a random positive scores above a random negative, ties counting half."""
    negatives, positives = np.asarray(negatives, float), np.asarray(positives, float)
    if not len(negatives) or not len(positives):
        return float("nan")
    scores = np.concatenate([negatives, positives])
    order = scores.argsort(kind="mergesort")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    # average ranks over ties
    starts = np.flatnonzero(np.r_[True, sorted_scores[1:] != sorted_scores[:-1]])
    ends = np.r_[starts[1:], len(scores)]
    for start, end in zip(starts, ends):
        ranks[order[start:end]] = (start + end + 1) / 2.0
    positive_ranks = ranks[len(negatives):].sum()
    return float((positive_ranks - len(positives) * (len(positives) + 1) / 2) / (len(positives) * len(negatives)))


def smoothed_distances(distances: np.ndarray, window: int) -> np.ndarray:
    """The rule's running mean of d^u over the last ``window`` states (fewer at the start)."""
    distances = np.asarray(distances, dtype=np.float64)
    sums = np.cumsum(distances)
    smoothed = sums.copy()
    smoothed[window:] -= sums[:-window]
    return smoothed / np.minimum(np.arange(1, len(distances) + 1), window)


def meets_targets(result: dict) -> bool:
    """The issue's targets for a ``measure`` result: no false switch, every push detected,
    median delay within ``DELAY_TARGET_S``."""
    return (result["false_switches"] == 0 and result["missed"] == 0
            and result["detection_delay_median_s"] <= DELAY_TARGET_S)


def rule_statistic(settings: DetectionSettings, distances: np.ndarray) -> np.ndarray:
    """Per state, the value the smoothed d^u has stayed above for the last ``confirm_states``
    states (-inf before that many states): a fresh detector's flag rises at the first state
    where this exceeds the threshold (tested against it)."""
    smoothed = smoothed_distances(distances, settings.smoothing_states)
    confirm = settings.confirm_states
    statistic = np.full(len(smoothed), -np.inf)
    if len(smoothed) >= confirm:
        statistic[confirm - 1:] = np.lib.stride_tricks.sliding_window_view(smoothed, confirm).min(axis=1)
    return statistic


def _peak(values: np.ndarray) -> float:
    return float(values.max()) if len(values) else -np.inf


def normal_peak(settings: DetectionSettings, recording: Recording) -> float:
    """The rule's statistic at its highest in Normal running (Normal episodes, and push and
    fall episodes before the push or knock): a threshold at or above it gives no false switch
    on ``recording``."""
    peaks = [_peak(rule_statistic(settings, episode)) for episode in recording.normal]
    peaks += [_peak(rule_statistic(settings, distances)[:pushed_at]) for distances, pushed_at in recording.pushes]
    peaks += [_peak(rule_statistic(settings, distances)[:knocked_at]) for distances, knocked_at, _ in recording.falls]
    return max(peaks, default=-np.inf)


def weakest_push(settings: DetectionSettings, recording: Recording) -> float:
    """The lowest, over the pushes, of the rule's statistic at its highest after the push: a
    threshold below it catches every push of ``recording`` (in time or not)."""
    return min((_peak(rule_statistic(settings, distances)[pushed_at:]) for distances, pushed_at in recording.pushes),
               default=np.inf)


def flag_intervals(settings: DetectionSettings, distances: np.ndarray) -> list[tuple[int, int]]:
    """(rise, fall) of each time the rule's flag is up, for a fresh detector: the flag rises
    at state ``rise`` and is down again from state ``fall`` on (the length when it stays up).
    What ``OodDetector`` gives state by state (tested against it), fast enough for hours of
    states and a grid of settings."""
    smoothed = smoothed_distances(distances, settings.smoothing_states)
    above = smoothed > settings.threshold
    low = smoothed < settings.threshold - settings.hysteresis
    edges = np.flatnonzero(np.diff(np.r_[0, above.astype(np.int8), 0]))
    intervals: list[tuple[int, int]] = []
    for start, end in zip(edges[::2], edges[1::2]):
        if intervals and start < intervals[-1][1]:
            start = intervals[-1][1]   # only the part of this run after the flag fell counts
        if end - start < settings.confirm_states:
            continue
        rise = int(start + settings.confirm_states - 1)
        falls = np.flatnonzero(low[rise + 1:])
        intervals.append((rise, int(rise + 1 + falls[0]) if falls.size else len(distances)))
    return intervals


def measure(settings: DetectionSettings, recording: Recording) -> dict:
    """What the rule with ``settings`` does on ``recording``: false switches (rises of the
    flag during Normal running, before a push included) and, per push, whether and how
    soon it fired after it (a flag already up at the push counts as missed)."""
    false_switches = sum(len(flag_intervals(settings, episode)) for episode in recording.normal)
    delays, missed = [], 0
    for distances, pushed_at in recording.pushes:
        intervals = flag_intervals(settings, distances)
        before = [(rise, fall) for rise, fall in intervals if rise < pushed_at]
        false_switches += len(before)
        up_at_push = any(fall > pushed_at for _, fall in before)
        after = [rise for rise, _ in intervals if rise >= pushed_at]
        if after and not up_at_push:
            delays.append((after[0] - pushed_at) * recording.dt)
        else:
            missed += 1
    falls_detected = 0
    window = int(round(PUSH_WINDOW_S / recording.dt))
    for distances, knocked_at, fell_at in recording.falls:
        intervals = flag_intervals(settings, distances)
        false_switches += sum(rise < knocked_at for rise, _ in intervals)
        # the flag up at some point from the knock to the window's end after the fall
        falls_detected += any(rise <= fell_at + window and fall > knocked_at for rise, fall in intervals)
    hours = recording.normal_hours
    return {"false_switches": false_switches,
            "false_switches_per_hour": false_switches / hours if hours else float("nan"),
            "pushes": len(recording.pushes), "pushes_detected": len(delays), "missed": missed,
            "detection_delay_median_s": float(np.median(delays)) if delays else float("nan"),
            "detection_delay_max_s": float(np.max(delays)) if delays else float("nan"),
            "falls": len(recording.falls), "falls_detected": falls_detected,
            "normal_peak": normal_peak(settings, recording), "weakest_push": weakest_push(settings, recording)}


def margin(settings: DetectionSettings, result: dict) -> float:
    """How far the threshold lies from both sides of a ``measure`` result: below it, the
    rule's Normal peak; above it, its weakest push."""
    return min(settings.threshold - result["normal_peak"], result["weakest_push"] - settings.threshold)


def choose(recording: Recording, min_threshold: float = 0.0) -> tuple[DetectionSettings, dict]:
    """Settings of ``GRID`` with a threshold of at least ``min_threshold`` for ``recording``.
    Among those with no false switch, every push detected and a median delay within
    ``DELAY_TARGET_S``: the widest ``margin`` - the threshold midway between the rule's
    Normal peak and its weakest push, for the rule whose two lie furthest apart - then the
    most falls noticed, then the shortest delay. Failing that: the fewest false switches,
    then missed pushes, then the most falls, then the shortest delay.
    A rule chosen with no room to spare does not hold on the next hour: the highest
    threshold without a false switch picked Ant 0.4 on single states, which no Normal state
    of the selection hour passed and the held-out hour's did, 3 times; ranking falls
    first picked Hopper a rule with no false switch on its recording and 3 on the next
    (docs/RESULTS.md, "Detection")."""
    results = []
    for threshold, confirm, smoothing in itertools.product(*GRID.values()):
        if threshold < min_threshold:
            continue
        settings = DetectionSettings(threshold, confirm, smoothing, min(HYSTERESIS, threshold))
        results.append((settings, measure(settings, recording)))
    if not results:
        raise CalibrationError(f"no threshold of the grid {GRID['threshold']} is at least {min_threshold:g}")
    feasible = [(s, r) for s, r in results if meets_targets(r)]
    if feasible:
        return max(feasible, key=lambda sr: (round(margin(*sr), 9), sr[1]["falls_detected"],
                                             -sr[1]["detection_delay_median_s"]))
    # No push detected: no delay (NaN, which no comparison orders): the last, as the slowest.
    return min(results, key=lambda sr: (sr[1]["false_switches"], sr[1]["missed"], -sr[1]["falls_detected"],
                                        np.nan_to_num(sr[1]["detection_delay_median_s"], nan=np.inf),
                                        -sr[0].threshold))


def check_falls(agent: Agent, task_name: str, seed: int) -> None:
    """CalibrationError unless a knock topples the robot within ``KNOCKS_PER_FALL`` knocks:
    checked before the hours of recording, which a robot that random actions cannot topple
    would otherwise throw away at the first recording's end. The knocks are ``record``'s, on
    episodes of their own (``FALL_CHECK_SEED``), so the recordings are what they were without."""
    try:
        record(agent, task_name, 0.0, 0, seed + FALL_CHECK_SEED, progress=False, falls=1)
    except CalibrationError:
        raise CalibrationError(f"calibrate {task_name}: no fall in {KNOCKS_PER_FALL} knocks of {KNOCK_MAX_S:g} s of "
                               "random actions, tried before the recording; this robot rarely falls from them: ask "
                               "for none (--falls 0)") from None


def calibrate(checkpoint: Path, task_name: str, hours: float, pushes: int, seed: int,
              progress: bool = True, say=print, *, falls: int, criterion: str = "own") -> dict:
    """``_calibrate`` (see there), stopped by SIGTERM as by Ctrl-C."""
    with interrupt_on_stop_signals():
        return _calibrate(checkpoint, task_name, hours, pushes, seed, progress, say, falls=falls, criterion=criterion)


def _calibrate(checkpoint: Path, task_name: str, hours: float, pushes: int, seed: int,
               progress: bool = True, say=print, *, falls: int, criterion: str = "own") -> dict:
    """Choose the rule on one recording (seed ``seed``) and measure it on another (seed
    ``seed + 100000``); the JSON of ``sero calibrate --json``. With the own ``criterion``
    (policy_node's default) the threshold is at least the task's epsilon: a lower one would
    switch to retraining on states the criterion counts as in distribution for the switch back."""
    task = get_task(task_name)
    min_threshold = task.spec.own_criterion_epsilon if criterion == "own" else 0.0
    agent, header = load_for_task(checkpoint, task_name)
    if falls:
        check_falls(agent, task_name, seed)
    say(f"calibrate {task_name}: choosing on {hours:g} h of Normal running, {pushes} pushes and {falls} falls "
        f"(seed {seed})")
    selection = record(agent, task_name, hours, pushes, seed, progress, falls)
    settings, chosen_on = choose(selection, min_threshold)
    say(f"calibrate {task_name}: chose {settings}; measuring on {hours:g} h more (seed {seed + 100_000})")
    held_out = record(agent, task_name, hours, pushes, seed + 100_000, progress, falls)
    result = measure(settings, held_out)
    normal = np.concatenate(held_out.normal)
    return {
        "task": task_name, "checkpoint": checkpoint.name, "training_steps": header.training_steps,
        "auroc": auroc(normal, np.asarray(held_out.ood)),
        "false_switches_per_hour": result["false_switches_per_hour"],
        "false_switches": result["false_switches"], "normal_hours": held_out.normal_hours,
        "pushes": result["pushes"], "pushes_detected": result["pushes_detected"],
        "detection_delay_median_s": result["detection_delay_median_s"],
        "detection_delay_max_s": result["detection_delay_max_s"],
        "falls": result["falls"], "falls_detected": result["falls_detected"],
        "settings": settings.as_dict(),
        "targets_met": meets_targets(result) and held_out.normal_hours >= TARGET_HOURS,
        # Where the rule's Normal peak and weakest push fell on these states (chosen on: "selection").
        "normal_peak": result["normal_peak"], "weakest_push": result["weakest_push"],
        "criterion": criterion, "min_threshold": min_threshold,
        "normal_distance": {"median": float(np.median(normal)), "p99": float(np.percentile(normal, 99)),
                            "p9999": float(np.percentile(normal, 99.99)), "max": float(normal.max())},
        "ood_distance": {"median": float(np.median(held_out.ood)) if held_out.ood else float("nan"),
                         "share_above_threshold": float(np.mean(np.asarray(held_out.ood) > settings.threshold))
                         if held_out.ood else float("nan")},
        "fallen_distance": {"median": float(np.median(held_out.fallen)) if held_out.fallen else float("nan"),
                            "auroc": auroc(normal, np.asarray(held_out.fallen))},
        "selection": {"normal_hours": selection.normal_hours, "seed": seed, **chosen_on},
        # What the former default rule (0.4, 3 states in a row, no smoothing) does on the same states.
        "former_default": {"settings": FORMER_DEFAULT.as_dict(), **measure(FORMER_DEFAULT, held_out)},
        "seed": seed + 100_000,
    }
