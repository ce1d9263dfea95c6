"""``sero bench soak``: the real-time stack left running for minutes with retraining on.

A benchmark, not a test: it reports what happens to memory, control and message delivery
over a long run; nothing in it passes or fails.

The stack is ``sero bench ros`` phase (b)'s, started with its helpers (one definition of
each): sim_bridge_node (``lockstep: false``, ``rate_hz`` = 1/dt of the task, OOD spawn),
ood_monitor_node and policy_node as processes on a quiet ROS domain of their own.
policy_node runs the shipped checkpoint (or ``--checkpoint``) in ``retraining`` mode from
its first state and never leaves it (``initial_mode: retraining``,
``in_distribution_exit_s: 0``), learning all the time (``sync_updates: false``: real
time, the learner never holds a command). Unlike phase (b) it runs episodically, as the
study's retraining phase: an episode ends on the task's termination or after
``max_episode_steps`` (1000 in params/*.yaml) and policy_node calls /sim/reset (OOD spawn),
so the soak also goes through a reset handshake about every 50 s (HalfCheetah).

The measured window starts once policy_node reports online updates and a warm-up has
passed; it runs ``minutes`` and is delimited by two of the sim's /diagnostics messages.
Once a minute a progress line goes to stderr (elapsed, RSS, updates, episodes, missed
periods so far). At the end the nodes are stopped with SIGINT (policy first) and waited
for (``exit_codes``); Ctrl-C or SIGTERM ends the window early: the figures so far are
still measured and reported (``interrupted: true``), and the nodes stopped the same way.

JSON keys:
- ``rss_mb_start`` / ``rss_mb_end`` / ``rss_mb_peak`` / ``rss_mb_growth``, each a dict
  per node: resident memory (VmRSS of /proc/PID/status, MiB) after the warm-up, at the end
  of the window, the largest sample (one every PEAK_SAMPLE_S) and end - start.
  ``rss_mb_samples``: a sample every minute (every tenth of the window if shorter), so
  growth is visible; ``rss_mb_hwm``: VmHWM at the end, the lifetime peak including
  start-up; ``bench_rss_mb_end``: this process.
- ``missed_periods``: control periods of the window (state k's publication to state k+1's,
  DDS source timestamps; ``bench_ros.control_periods``) in which policy_node published no
  command. ``missed_periods_at_resets``: those within a reset handshake (from a
  /diagnostics message before an episode ended to the one after its reset was answered,
  widened by one period each side): by design, policy_node answers no terminal state and
  ignores the states that come before the reset's. ``missed_periods_steady``: the rest,
  the ones that matter. ``control_periods``, ``extra_commands``, ``unobserved_states``
  as in ``sero bench ros``.
- ``sim_steps`` vs ``sim_steps_expected`` (window x rate): ``sim_steps_behind`` steps the
  sim's wall-clock timer did not make (an overrun timer skips its missed calls).
- ``dropped_states``: states the sim published (steps + resets + pushes, its counters)
  minus states policy_node received (``states`` + ``bad_states``), over the window;
  ``dropped_states_monitor`` the same for ood_monitor_node; ``dropped_commands``: commands
  policy_node published minus commands the sim received (``dropped_commands_uncertainty``:
  how far the interpolation below can put it off). Two nodes' counters are read at
  different instants, so one of them is interpolated between its /diagnostics messages
  (every DIAGNOSTICS_S) to the other's stamp: about +-1 while the sim keeps its rate;
  ``dropped_states_uncertainty`` bounds that error for policy_node's figure from how the sim
  stepped around the two stamps (at most one state a period, plus resets and pushes; it
  grows when the sim's timer skipped calls, ``sim_steps_behind``, near them), plus one state
  in flight at each stamp (published, not yet taken from the node's queue).
  ``dropped_states_by_sequence``: policy_node's own count of the states its subscription
  dropped (gaps in the publisher's sequence numbers, its ``dropped_states``) over the same
  messages, a check on ``dropped_states``; ``dropped_states_at_s``: where in the window
  they went, ``[seconds, count]`` per /diagnostics interval that saw some (one stall of the
  node, or drops at every reset).
- ``updates`` (policy_node's online updates in the window), ``updates_per_s``,
  ``update_to_data`` (updates per stored transition, the learner's own figure at the end),
  ``updates_total``; ``episodes`` (ended in the window), ``episode_returns`` (each one's
  task return as policy_node logged it), ``resets``.
- ``control_latency_p50_ms`` / ``_p99_ms`` / ``_max_ms``: sim publishes a state ->
  policy_node publishes its command, DDS source timestamps, over the window.
- ``cpu_cores``: CPU each node used over the window (cores); ``load_average_1m_start`` /
  ``_end``: the machine's; ``exit_codes``.
"""
from __future__ import annotations

import bisect
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sero_ros.tools.bench_ros import (BENCH_ERRORS, POLICY_STATUS, SIM_STATUS, BenchError, BenchGraph,
                                      BenchRosOptions, bench_checkpoint, control_periods, learner_params,
                                      percentiles, phase_stack, print_result, quiet_domain, rounded,
                                      stack_arguments, timed_window, wait_for_learning)
from sero_ros.tools.processes import use_fast_discovery
from sero_ros.nodes.parameters import POLICY_NODE, by_name
from sero_ros.nodes.ros_conversions import RESET_SERVICE, SIM_NODE
from sero_ros.resources import STACK_NODES
from sero_ros.stop_signals import interrupt_on_stop_signals
from sero_ros.tasks import get_task

MONITOR_STATUS = "ood_monitor_node: uncertainty"
DIAGNOSTICS_S = 0.2
"""/diagnostics period of the three nodes in the soak: the resolution of the counters."""
PEAK_SAMPLE_S = 5.0
PROGRESS_S = 60.0
ANSWER_GRACE_NS = 1_000_000_000
"""Progress lines judge only periods that began this long ago (their command may be in flight)."""

_KEYS = {
    SIM_STATUS: ("steps", "resets", "ood_pushes", "commands_received", "commands_rejected"),
    POLICY_STATUS: ("states", "bad_states", "dropped_states", "commands", "online_updates", "episodes",
                    "resets", "transitions", "update_to_data", "buffer_size", "last_episode_return"),
    MONITOR_STATUS: ("states", "bad_states", "published"),
}
"""The /diagnostics values the soak keeps (as numbers), per status; the rest is dropped on
arrival, so 30 minutes of messages cost little memory."""


_POLICY = by_name(POLICY_NODE)


@dataclass
class SoakOptions:
    task: str = "half_cheetah"
    minutes: float = 30.0
    checkpoint: Path | None = None
    """Default: the shipped checkpoints/<task>.safetensors (a tiny one is trained if absent)."""
    torch_threads: int = 1
    updates_per_step: float = 1.0
    batch_size: int = _POLICY["batch_size"].default
    learning_starts: int = _POLICY["learning_starts"].default
    mc_samples: int = _POLICY["mc_samples"].default
    replay_capacity: int = _POLICY["replay_capacity"].default
    """As params/*.yaml: a soak should see the buffer grow as a user's node would."""
    max_episode_steps: int | None = None
    """None: the params file's (1000)."""
    seed: int = 0
    log_dir: Path | None = None
    domain_id: int | None = None
    warmup_s: float = 5.0
    startup_timeout_s: float = 120.0
    progress: Callable[[str], None] | None = None

    def as_bench_options(self) -> BenchRosOptions:
        """The same settings as ``sero bench ros`` takes them (its launch helpers read these)."""
        return BenchRosOptions(task=self.task, checkpoint=self.checkpoint, torch_threads=self.torch_threads,
                               updates_per_step=self.updates_per_step, batch_size=self.batch_size,
                               learning_starts=self.learning_starts, mc_samples=self.mc_samples,
                               replay_capacity=self.replay_capacity, seed=self.seed, log_dir=self.log_dir,
                               domain_id=self.domain_id, warmup_s=self.warmup_s,
                               startup_timeout_s=self.startup_timeout_s)


def resident_mb(pid: int, field: str = "VmRSS") -> float:
    """``field`` of /proc/PID/status (VmRSS: resident now, VmHWM: its peak) in MiB; nan when
    the process is gone."""
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0   # kB
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


# --- the nodes' counters over time ---------------------------------------------------------------
class _Counters:
    """Compact time series of the nodes' /diagnostics counters (``_KEYS``), fed from the
    bench graph's queue, which it empties."""

    def __init__(self) -> None:
        self.series: dict[str, list[tuple[int, dict[str, float]]]] = {name: [] for name in _KEYS}

    def take(self, graph: BenchGraph) -> None:
        for name, messages in graph.status.items():
            keys = _KEYS.get(name)
            if keys is not None:
                for stamp, values in messages:
                    self.series[name].append((stamp, {key: _float(values.get(key)) for key in keys}))
            messages.clear()
        for series in self.series.values():
            series.sort(key=lambda item: item[0])

    def first_after(self, name: str, stamp_ns: int) -> tuple[int, dict[str, float]]:
        series = self.series[name]
        index = bisect.bisect_left([t for t, _ in series], stamp_ns)
        if index >= len(series):
            raise BenchError(f"no /diagnostics from '{name}' after the window")
        return series[index]

    def at(self, name: str, value: Callable[[dict[str, float]], float], stamp_ns: int) -> float:
        """``value`` of ``name``'s counters at ``stamp_ns``, interpolated linearly between the
        messages either side (nan outside them)."""
        series = self.series[name]
        index = bisect.bisect_left([t for t, _ in series], stamp_ns)
        if index < len(series) and series[index][0] == stamp_ns:
            return value(series[index][1])
        if index == 0 or index >= len(series):
            return math.nan
        (t0, v0), (t1, v1) = series[index - 1], series[index]
        return value(v0) + (value(v1) - value(v0)) * (stamp_ns - t0) / (t1 - t0)

    def increment_around(self, name: str, key: str, stamp_ns: int) -> float:
        """How much ``key`` of ``name`` grew over the interval of its messages around
        ``stamp_ns``: the most its interpolated value (``at``) can be off there, for a count
        that only grows (0 at a message's own stamp)."""
        series = self.series[name]
        index = bisect.bisect_left([t for t, _ in series], stamp_ns)
        if index == 0 or index >= len(series) or series[index][0] == stamp_ns:
            return 0.0
        return series[index][1][key] - series[index - 1][1][key]

    def published_uncertainty(self, stamp_ns: int, dt_ns: int) -> float:
        """How far the sim's true count of published states at ``stamp_ns`` can lie from the
        interpolated one (``at``): its timer publishes at most one state a period (a late
        timer skips calls, it never catches up), plus one per reset and push. About 1 while
        the sim keeps its rate; up to the count of the interval when the sim stalled in it."""
        series = self.series[SIM_STATUS]
        index = bisect.bisect_left([t for t, _ in series], stamp_ns)
        if index == 0 or index >= len(series) or series[index][0] == stamp_ns:
            return 1.0
        (t0, v0), (t1, v1) = series[index - 1], series[index]
        jumps = (v1["resets"] - v0["resets"]) + (v1["ood_pushes"] - v0["ood_pushes"])
        count = _published(v1) - _published(v0)
        interpolated = count * (stamp_ns - t0) / (t1 - t0)
        highest = min(count, (stamp_ns - t0) / dt_ns + 1 + jumps)
        lowest = max(0.0, count - (t1 - stamp_ns) / dt_ns - 1 - jumps)
        return max(1.0, highest - interpolated, interpolated - lowest)

    def reset_intervals(self, margin_ns: int) -> list[tuple[int, int]]:
        """Time spans of policy_node's reset handshakes: from the message before an episode
        ended (``episodes`` moved) to the first one by which every reset was answered
        (``resets`` caught up; a handshake under load can span several messages), with
        ``margin_ns`` more each side, overlapping spans merged."""
        spans: list[tuple[int, int]] = []
        series = self.series[POLICY_STATUS]
        opened: int | None = None   # the message before an episode ended whose reset is not answered yet
        for (t0, v0), (t1, v1) in zip(series, series[1:]):
            if v1["episodes"] == v0["episodes"] and v1["resets"] == v0["resets"] and opened is None:
                continue
            if opened is None:
                opened = t0
            if v1["resets"] >= v1["episodes"]:   # every episode's reset answered: the handshake is over
                start, end = opened - margin_ns, t1 + margin_ns
                if spans and start <= spans[-1][1]:
                    spans[-1] = (spans[-1][0], max(end, spans[-1][1]))
                else:
                    spans.append((start, end))
                opened = None
        return spans

    def increments(self, name: str, key: str, start_ns: int, end_ns: int) -> list[tuple[int, float]]:
        """(stamp, increase) of ``key`` for each of ``name``'s messages stamped in
        (``start_ns``, ``end_ns``] where it went up since the message before."""
        series = self.series[name]
        return [(t1, v1[key] - v0[key]) for (_, v0), (t1, v1) in zip(series, series[1:])
                if start_ns < t1 <= end_ns and v1[key] > v0[key]]

    def episode_returns(self, start_ns: int, end_ns: int) -> list[float]:
        """The return of each episode counted between policy_node's messages stamped
        ``start_ns`` and ``end_ns`` (the ones ``episodes`` is the difference of; one per
        ``episodes`` step; when two end between messages only the second's return is known,
        given for both)."""
        returns = []
        series = self.series[POLICY_STATUS]
        for (_, v0), (t1, v1) in zip(series, series[1:]):
            if start_ns < t1 <= end_ns and v1["episodes"] > v0["episodes"]:
                returns += [rounded(v1["last_episode_return"], 1)] * int(v1["episodes"] - v0["episodes"])
        return returns


def _float(text: str | None) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def _published(values: dict[str, float]) -> float:
    """States the sim has published: one per step, reset and push (plus its first one)."""
    return values["steps"] + values["resets"] + values["ood_pushes"]


def _received(values: dict[str, float]) -> float:
    """States a node has received (good and bad ones)."""
    return values["states"] + values["bad_states"]


def _in_spans(stamp: int, spans: list[tuple[int, int]]) -> bool:
    index = bisect.bisect_right([start for start, _ in spans], stamp) - 1
    return index >= 0 and stamp <= spans[index][1]


# --- the soak --------------------------------------------------------------------------------------
def bench_soak(options: SoakOptions) -> dict:
    """The soak (module docstring); the JSON-ready result."""
    import torch

    if not options.minutes > 0:
        raise ValueError(f"minutes must be > 0, got {options.minutes}")
    get_task(options.task)  # an unknown task fails here, before anything starts
    log_dir = Path(options.log_dir or tempfile.mkdtemp(prefix="sero_bench_soak_")).resolve()
    log_dir.mkdir(parents=True, exist_ok=True)
    say = options.progress or (lambda message: None)
    threads = torch.get_num_threads()
    torch.set_num_threads(options.torch_threads)   # for a tiny checkpoint trained here
    graph = None
    try:
        started = time.monotonic()
        checkpoint, source = bench_checkpoint(options.as_bench_options(), log_dir, say)
        use_fast_discovery(log_dir)
        domain_id, graph = quiet_domain(options.domain_id)
        result = {"minutes": options.minutes, "task": options.task, "checkpoint": str(checkpoint),
                  "checkpoint_source": source, "ros_domain_id": domain_id, "torch_threads": options.torch_threads,
                  "batch_size": options.batch_size, "replay_capacity": options.replay_capacity,
                  "cpu_count": os.cpu_count(), "load_average_1m_start": round(os.getloadavg()[0], 2)}
        result.update(_soak(options, checkpoint, graph, log_dir, say))
        result["load_average_1m_end"] = round(os.getloadavg()[0], 2)
        result["wall_s"] = round(time.monotonic() - started, 1)
        result["log_dir"] = str(log_dir)
        return result
    finally:
        if graph is not None:
            graph.close()
        torch.set_num_threads(threads)


def _soak(options: SoakOptions, checkpoint: Path, graph: BenchGraph, log_dir: Path,
          say: Callable[[str], None]) -> dict:
    spec = get_task(options.task).spec
    rate_hz, dt_ns = 1.0 / spec.dt, round(spec.dt * 1e9)
    episode = {} if options.max_episode_steps is None else {"max_episode_steps": options.max_episode_steps}
    arguments = stack_arguments(
        options.task,
        sim={"spawn": "ood", "lockstep": False, "rate_hz": rate_hz, "seed": options.seed + 1,
             "diagnostics_period_s": DIAGNOSTICS_S},
        monitor={"checkpoint": checkpoint, "torch_threads": options.torch_threads,
                 "mc_samples": options.mc_samples, "diagnostics_period_s": DIAGNOSTICS_S},
        policy={**learner_params(options.as_bench_options(), checkpoint),
                "learning_starts": options.learning_starts,
                "sync_updates": False,    # real time: the learner never holds a command
                "seed": options.seed + 1, "reset_service": RESET_SERVICE, "sim_node": SIM_NODE,
                **episode, "save_path": log_dir / "soak_policy.safetensors", "resume": False,
                "save_on_shutdown": False, "save_every_updates": 0, "diagnostics_period_s": DIAGNOSTICS_S})
    window_s = options.minutes * 60.0
    sample_every = min(PROGRESS_S, window_s / 10)
    names = [name for name, _ in STACK_NODES]
    counters = _Counters()
    interrupted = False
    say(f"{options.task} at {rate_hz:g} Hz, retraining on, {options.minutes:g} min; nodes starting "
        f"(logs in {log_dir})")
    graph.forget()
    stack = phase_stack("soak", arguments, graph.domain_id, log_dir)
    pids = {name: node.pid for name, node in stack.nodes.items()}

    def rss() -> dict[str, float]:
        return {name: rounded(resident_mb(pids[name]), 1) for name in names}

    try:
        wait_for_learning(graph, stack, options.startup_timeout_s)
        graph.spin_for(options.warmup_s)
        graph.watch_timing()
        graph.spin_for(0.5)   # the new subscriptions match; not counted
        counters.take(graph)
        sim0 = graph.next_status(SIM_STATUS, stack.check)
        counters.take(graph)
        wall0, cpu0 = time.monotonic(), stack.cpu_seconds()
        rss_start = rss()
        samples = [{"elapsed_s": 0.0, **rss_start}]
        peak = dict(rss_start)
        say(f"measuring {options.minutes:g} min; RSS MiB at start: {_rss_text(rss_start)}")
        next_peak, next_sample, next_progress = PEAK_SAMPLE_S, sample_every, PROGRESS_S
        try:
            while (elapsed := time.monotonic() - wall0) < window_s:
                graph.spin_for(min(1.0, window_s - elapsed))
                stack.check()
                counters.take(graph)
                elapsed = time.monotonic() - wall0
                if elapsed >= next_peak:
                    next_peak += PEAK_SAMPLE_S
                    now = rss()
                    peak = {name: max(peak[name], now[name]) for name in names}
                    if elapsed >= next_sample and elapsed < window_s - 1.0:
                        next_sample += sample_every
                        samples.append({"elapsed_s": round(elapsed, 1), **now})
                if elapsed >= next_progress:
                    next_progress += PROGRESS_S
                    say(_progress(elapsed, window_s, rss(), counters, graph, sim0[0], dt_ns))
        except KeyboardInterrupt:
            interrupted = True
            say("interrupted: measuring the window so far, then stopping the nodes")
        sim1 = graph.next_status(SIM_STATUS, stack.check)
        wall = time.monotonic() - wall0
        cpu1, rss_end = stack.cpu_seconds(), rss()
        hwm = {name: rounded(resident_mb(pids[name], "VmHWM"), 1) for name in names}
        peak = {name: max(peak[name], rss_end[name]) for name in names}
        samples.append({"elapsed_s": round(wall, 1), **rss_end})
        states, commands = timed_window(graph, stack, sim0[0], sim1[0])   # also more diagnostics
        counters.take(graph)
        late = graph.late_deliveries
    finally:
        say("stopping the nodes")
        codes = stack.stop()

    start, end = sim0[0], sim1[0]
    seconds = (end - start) * 1e-9
    missed_at: list[int] = []
    periods = control_periods(states, commands, dt_ns, missed_at, answers=graph.answers)
    latency = percentiles(periods.pop("latencies_ms"))
    spans = counters.reset_intervals(dt_ns)
    at_resets = sum(_in_spans(t, spans) for t in missed_at)
    policy0, policy1 = counters.first_after(POLICY_STATUS, start), counters.first_after(POLICY_STATUS, end)
    monitor0, monitor1 = counters.first_after(MONITOR_STATUS, start), counters.first_after(MONITOR_STATUS, end)
    sim_values0, sim_values1 = counters.first_after(SIM_STATUS, start)[1], counters.first_after(SIM_STATUS, end)[1]

    def dropped_states(first, last) -> int | None:
        """Sim's published states at the receiver's two stamps minus the receiver's count."""
        published = (counters.at(SIM_STATUS, _published, last[0]) - counters.at(SIM_STATUS, _published, first[0]))
        return _int(published - (_received(last[1]) - _received(first[1])))

    commands_sent = (counters.at(POLICY_STATUS, lambda v: v["commands"], end)
                     - counters.at(POLICY_STATUS, lambda v: v["commands"], start))
    updates = policy1[1]["online_updates"] - policy0[1]["online_updates"]
    update_seconds = (policy1[0] - policy0[0]) * 1e-9
    sim_steps = sim_values1["steps"] - sim_values0["steps"]
    result = {
        "interrupted": interrupted,
        "control_rate_hz": round(rate_hz, 3),
        "window_s": round(seconds, 2), "window_wall_s": round(wall, 2),
        "rss_mb_start": rss_start, "rss_mb_end": rss_end, "rss_mb_peak": peak,
        "rss_mb_growth": {name: rounded(rss_end[name] - rss_start[name], 1) for name in names},
        "rss_mb_hwm": hwm, "rss_mb_samples": samples,
        "bench_rss_mb_end": rounded(resident_mb(os.getpid()), 1),
        "missed_periods": int(periods.pop("missed_periods")),
        "missed_periods_at_resets": at_resets,
        "missed_periods_steady": len(missed_at) - at_resets,
        **{key: int(value) for key, value in periods.items()},
        "bench_late_deliveries": late,
        "sim_steps": int(sim_steps), "sim_steps_expected": _int(seconds * rate_hz),
        "sim_steps_behind": _int(seconds * rate_hz - sim_steps),
        "dropped_states": dropped_states(policy0, policy1),
        # + one state in flight at each of policy_node's two reports (published, still in its
        # subscription's queue while its executor ran the report: neither dropped nor received).
        "dropped_states_uncertainty": math.ceil(counters.published_uncertainty(policy0[0], dt_ns)
                                                + counters.published_uncertainty(policy1[0], dt_ns)) + 2,
        "dropped_states_by_sequence": int(policy1[1]["dropped_states"] - policy0[1]["dropped_states"]),
        "dropped_states_at_s": [[round((stamp - start) * 1e-9, 1), int(count)] for stamp, count
                                in counters.increments(POLICY_STATUS, "dropped_states", policy0[0], policy1[0])],
        "dropped_states_monitor": dropped_states(monitor0, monitor1),
        "dropped_commands": _int(commands_sent - (sim_values1["commands_received"]
                                                  - sim_values0["commands_received"])),
        # policy_node's count is interpolated to the sim's two stamps: off by up to what it
        # sent in the interval of its reports around each (a burst after a stall, say).
        "dropped_commands_uncertainty": _int(counters.increment_around(POLICY_STATUS, "commands", start)
                                             + counters.increment_around(POLICY_STATUS, "commands", end)),
        "commands_rejected": int(sim_values1["commands_rejected"] - sim_values0["commands_rejected"]),
        "policy_bad_states": int(policy1[1]["bad_states"] - policy0[1]["bad_states"]),
        "updates": int(updates),
        "updates_per_s": rounded(updates / update_seconds if update_seconds > 0 else math.nan, 2),
        "update_to_data": rounded(policy1[1]["update_to_data"]),
        "updates_total": int(policy1[1]["online_updates"]),
        "transitions": int(policy1[1]["transitions"] - policy0[1]["transitions"]),
        "buffer_size_end": int(policy1[1]["buffer_size"]),
        "episodes": int(policy1[1]["episodes"] - policy0[1]["episodes"]),
        "episode_returns": counters.episode_returns(policy0[0], policy1[0]),
        "resets": int(policy1[1]["resets"] - policy0[1]["resets"]),
        "control_latency_p50_ms": latency["p50"], "control_latency_p99_ms": latency["p99"],
        "control_latency_max_ms": latency["max"],
        "control_latency_definition": "sim publishes state -> policy_node publishes its command "
                                      "(DDS source timestamps), measurement window only",
        "cpu_cores": {name: rounded((cpu1[name] - cpu0[name]) / wall) for name in names},
        "exit_codes": codes,
    }
    return result


def _int(value: float) -> int | None:
    return int(round(value)) if math.isfinite(value) else None


def _rss_text(rss: dict[str, float]) -> str:
    return ", ".join(f"{name} {value:.1f}" for name, value in rss.items())


def _progress(elapsed: float, window_s: float, rss: dict[str, float], counters: _Counters, graph: BenchGraph,
              start_ns: int, dt_ns: int) -> str:
    latest = counters.series[POLICY_STATUS][-1][1] if counters.series[POLICY_STATUS] else {}
    horizon = time.time_ns() - ANSWER_GRACE_NS
    states = sorted(s for s in graph.states if start_ns <= s[0] <= horizon)
    missed_at: list[int] = []
    periods = control_periods(states, graph.commands, dt_ns, missed_at, answers=graph.answers)
    at_resets = sum(_in_spans(t, counters.reset_intervals(dt_ns)) for t in missed_at)
    return (f"{elapsed / 60:.1f}/{window_s / 60:g} min: RSS MiB {_rss_text(rss)}; "
            f"updates {latest.get('online_updates', math.nan):.0f}, episodes {latest.get('episodes', math.nan):.0f}, "
            f"missed periods {periods['missed_periods']} of {periods['control_periods']} "
            f"({at_resets} at resets), policy_node dropped {latest.get('dropped_states', math.nan):.0f} states")


# --- the command -------------------------------------------------------------------------------------
def run_cli(args) -> int:
    """``sero bench soak`` (arguments from sero_ros.cli)."""
    def say(message: str) -> None:
        print(f"sero bench soak: {message}", file=sys.stderr, flush=True)

    options = SoakOptions(task=args.task, minutes=args.minutes, checkpoint=args.checkpoint,
                          torch_threads=args.threads, log_dir=args.log_dir, domain_id=args.domain_id,
                          progress=say)
    try:
        # `kill PID` or a closed terminal ends it like Ctrl-C (the nodes run in sessions of their
        # own): they are stopped, not orphaned.
        with interrupt_on_stop_signals():
            result = bench_soak(options)
    except BENCH_ERRORS as error:
        print(f"sero bench soak: error: {error}", file=sys.stderr)
        return 1
    print_result(result, args.json)
    return 130 if result["interrupted"] else 0
