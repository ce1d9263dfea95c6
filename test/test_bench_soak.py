"""``sero bench soak``: a 12-second soak gives every key with plausible numbers (not the
benchmark's figures), policy_node stopped for STALL_S in it shows up as dropped states counted
the same two ways, and the counter bookkeeping on hand-made /diagnostics series."""
from __future__ import annotations

import math
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from ros_helpers import free_domain_id
import sero_ros.tools.bench_soak as soak_module
from sero_ros.tools.bench_ros import POLICY_STATUS, SIM_STATUS
from sero_ros.tools.bench_soak import SoakOptions, bench_soak, resident_mb
from sero_ros.cli import build_parser

NODES = {"sim_bridge", "ood_monitor_node", "policy_node"}
KEYS = ("minutes", "task", "rss_mb_start", "rss_mb_end", "rss_mb_peak", "rss_mb_samples", "missed_periods",
        "missed_periods_at_resets", "missed_periods_steady", "control_periods", "sim_steps", "sim_steps_expected",
        "dropped_states", "dropped_states_uncertainty", "dropped_states_by_sequence", "dropped_states_at_s",
        "dropped_states_monitor",
        "dropped_commands", "dropped_commands_uncertainty", "updates", "updates_per_s", "episodes",
        "control_latency_p50_ms",
        "control_latency_p99_ms", "exit_codes", "interrupted")
MINUTES = 0.2


# Linux 6.x keeps a process's RSS in per-CPU counters and reads them approximately: each
# CPU may hold back up to max(32, 2 x CPUs) pages of each of the three that make RSS (anon,
# file, shmem), 0.75 MiB on 2 cores. So a VmRSS sample may exceed the VmHWM read later by up
# to that (342.8 vs 343.0 MiB was seen in CI).
CPUS = os.cpu_count() or 1
RSS_COUNTER_SLACK_MB = 3 * max(32, 2 * CPUS) * CPUS * 4096 / 2**20


STALL_S = 1.5
"""policy_node is stopped (SIGSTOP) this long once in the window: 30 states at 20 Hz (fewer
where the sim's wall-clock timer lagged: the test counts the sim's own), of which the reliable
KEEP_LAST-10 link can deliver only the last 10 afterwards, so states do drop."""


def _pid_with(text: str) -> int:
    """The process whose command line contains ``text``."""
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and text in (entry / "cmdline").read_bytes().decode(errors="replace"):
                return int(entry.name)
        except OSError:
            continue   # gone meanwhile
    raise LookupError(text)


def _stall(pid: int, span_ns: list[int]) -> None:
    os.kill(pid, signal.SIGSTOP)
    span_ns.append(time.time_ns())   # the nodes' diagnostics stamps are the system clock
    time.sleep(STALL_S)
    span_ns.append(time.time_ns())
    os.kill(pid, signal.SIGCONT)


class _RecordedCounters(soak_module._Counters):
    """The soak's counters, kept for the test: the sim's steps during the stall."""
    made: list[soak_module._Counters] = []

    def __init__(self) -> None:
        super().__init__()
        self.made.append(self)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[dict, list[str]]:
    lines: list[str] = []
    log_dir = tmp_path_factory.mktemp("soak")
    stalls: list[threading.Thread] = []
    stall_ns: list[int] = []

    def progress(line: str) -> None:
        lines.append(line)
        if " min: RSS MiB " in line and not stalls:   # the first progress line: 5 s into the window
            policy = _pid_with(str(log_dir / "soak_policy.safetensors"))
            stalls.append(threading.Thread(target=_stall, args=(policy, stall_ns)))
            stalls[0].start()

    _RecordedCounters.made.clear()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(soak_module, "PROGRESS_S", 5.0)   # "once a minute", in a 12 s run
        patch.setattr(soak_module, "_Counters", _RecordedCounters)
        result = bench_soak(SoakOptions(minutes=MINUTES, batch_size=64, learning_starts=64, warmup_s=1.0,
                                        max_episode_steps=60, log_dir=log_dir, domain_id=free_domain_id(),
                                        progress=progress))
    assert len(stalls) == 1
    stalls[0].join()
    (counters,) = _RecordedCounters.made
    # The states the sim published while policy_node was stopped, at the least: its counters
    # interpolated to the two instants, less how far the interpolation can be off at each.
    published = [counters.at(SIM_STATUS, soak_module._published, t) for t in stall_ns]
    slack = sum(counters.published_uncertainty(t, round(1e9 / result["control_rate_hz"])) for t in stall_ns)
    assert all(math.isfinite(value) for value in published), (stall_ns, published)
    result["test_stalled_states"] = max(0, math.floor(published[1] - published[0] - slack))
    return result, lines


def test_the_json_has_every_key(run) -> None:
    result, _ = run
    for key in KEYS:
        assert key in result, key
    assert result["minutes"] == MINUTES and result["task"] == "half_cheetah"
    assert result["interrupted"] is False
    assert result["window_s"] == pytest.approx(MINUTES * 60, abs=1.0)


def test_resident_memory_of_every_node(run) -> None:
    result, _ = run
    for key in ("rss_mb_start", "rss_mb_end", "rss_mb_peak", "rss_mb_hwm"):
        assert set(result[key]) == NODES, key
        for name, value in result[key].items():
            assert 20 < value < 4000, (key, name, value)   # a Python process with rclpy and torch
    for name in NODES:
        assert result["rss_mb_peak"][name] >= max(result["rss_mb_start"][name], result["rss_mb_end"][name])
        assert result["rss_mb_hwm"][name] >= result["rss_mb_peak"][name] - RSS_COUNTER_SLACK_MB
    samples = result["rss_mb_samples"]
    assert len(samples) >= 3 and samples[0]["elapsed_s"] == 0.0
    assert [s["elapsed_s"] for s in samples] == sorted(s["elapsed_s"] for s in samples)
    assert 20 < resident_mb(os.getpid()) < 4000
    assert math.isnan(resident_mb(2**22 + 12345))   # no such process


def test_it_learned_through_episodes(run) -> None:
    result, _ = run
    assert result["updates"] > 0 and result["updates_per_s"] > 0
    assert result["updates_total"] >= result["updates"]
    assert result["episodes"] >= 2 and result["resets"] >= 1     # 60-step episodes: one every 3 s
    assert len(result["episode_returns"]) == result["episodes"]


def test_control_periods_and_the_sim_clock(run) -> None:
    result, _ = run
    expected = MINUTES * 60 * 20
    assert result["sim_steps_expected"] == pytest.approx(expected, rel=0.05)
    # How many steps a wall-clock timer makes on a loaded machine is the benchmark's figure
    # (CI: 73 of 240 behind); what must hold is the bookkeeping, and that the timer, late or
    # not, never steps faster than its rate (it skips missed calls, it does not catch up).
    assert result["sim_steps"] + result["sim_steps_behind"] == result["sim_steps_expected"]
    assert 0 < result["sim_steps"] <= result["sim_steps_expected"] + 2
    # A period per pair of consecutive states the bench saw (every state, reset or not, one dt
    # on): about the sim's steps; a state the bench missed costs at most 2 periods.
    assert result["control_periods"] <= result["sim_steps"] + result["resets"] + 5
    assert result["control_periods"] + 2 * result["unobserved_states"] >= result["sim_steps"] - 5, result
    assert 0 <= result["missed_periods"] <= result["control_periods"]
    assert result["missed_periods"] == result["missed_periods_at_resets"] + result["missed_periods_steady"]
    assert 0 < result["control_latency_p50_ms"] <= result["control_latency_p99_ms"] < 1000


def test_dropped_states_are_counted_once_and_agree_with_the_nodes_own_count(run) -> None:
    result, _ = run
    # How many go in normal running is a figure of the benchmark, not of this test: in CI the
    # other worker's tests share the 2 cores (on AMD EPYC policy_node once stalled about 1 s
    # unforced: 25 of 237 went). What must hold is the bookkeeping, here with the forced stall.
    # Below zero only by the +-1 of reading two nodes at different instants: a state counted
    # twice (say, the one policy_node buffers during a reset handshake) would go negative by
    # the resets.
    for key in ("dropped_states", "dropped_states_monitor", "dropped_commands"):
        assert isinstance(result[key], int), key
        assert -2 <= result[key] <= result["sim_steps"] or (
            # policy_node's commands come in bursts after the stall: where one straddles a stamp
            # the linear interpolation of its count is off by up to that interval's increment
            # (CI: -4). A command counted twice would go below that.
            key == "dropped_commands" and -result["dropped_commands_uncertainty"] - 2 <= result[key]), (
            key, result[key], result["dropped_commands_uncertainty"])
    # The sim's counters minus the node's, against the gaps the node saw in the publisher's
    # sequence numbers: two independent counts of the same losses.
    own = result["dropped_states_by_sequence"]
    stalled_states = result["test_stalled_states"]   # 30 at the sim's rate
    assert stalled_states - 10 - 3 <= own <= result["sim_steps"], (own, stalled_states)
    # Within the interpolation's error and a state in flight at each end: 4 while the sim keeps
    # its rate; more where its timer stalled near the stamps (seen in CI: the sim 73 steps
    # behind in 12 s, 29 against 61; and 3 apart, under the load of the other worker, with only
    # the interpolation's 2 allowed).
    assert result["dropped_states_uncertainty"] >= 4
    assert abs(result["dropped_states"] - own) <= result["dropped_states_uncertainty"], (
        result["dropped_states"], own, result["dropped_states_uncertainty"], result["sim_steps_behind"])
    at = result["dropped_states_at_s"]
    assert sum(count for _, count in at) == own and all(0 < seconds <= result["window_s"] + 1 for seconds, _ in at)
    # One stretch, after the stall began (the first progress line, 5 s in), not spread out
    # (none where the sim, far behind, published no more states in the stall than the link keeps).
    assert stalled_states <= 13 or any(seconds >= 4.0 and count >= stalled_states - 13
                                       for seconds, count in at), (at, stalled_states)


def test_progress_lines_and_a_clean_stop(run) -> None:
    result, lines = run
    progress = [line for line in lines if " min: RSS MiB " in line]
    assert progress, lines
    assert "updates" in progress[0] and "missed periods" in progress[0]
    assert result["exit_codes"] == {name: 0 for name in NODES}, result["exit_codes"]


# --- bookkeeping on hand-made series -----------------------------------------------------------------
def _counters() -> soak_module._Counters:
    counters = soak_module._Counters()
    second = 10**9
    for k in range(7):   # the sim: 20 steps/s, one reset at k = 3
        counters.series[SIM_STATUS].append((k * second, {"steps": 20.0 * k, "resets": float(k >= 3),
                                                         "ood_pushes": 0.0, "commands_received": 20.0 * k}))
    for k in range(6):   # policy_node's messages half a second later; the reset's state counts once
        counters.series[POLICY_STATUS].append((k * second + second // 2, {
            "states": 20.0 * k + 10 + (k >= 3), "bad_states": 0.0, "resets": float(k >= 3),
            "episodes": float(k >= 3), "commands": 20.0 * k + 10}))
    return counters


def test_counters_interpolate_between_messages() -> None:
    counters = _counters()
    assert counters.at(SIM_STATUS, soak_module._published, 10**9 // 2) == pytest.approx(10.0)
    assert counters.at(SIM_STATUS, soak_module._published, 3 * 10**9) == pytest.approx(61.0)
    assert math.isnan(counters.at(SIM_STATUS, soak_module._published, 10 * 10**9))  # after the last
    first, last = counters.series[POLICY_STATUS][0], counters.series[POLICY_STATUS][-1]
    published = (counters.at(SIM_STATUS, soak_module._published, last[0])
                 - counters.at(SIM_STATUS, soak_module._published, first[0]))
    received = soak_module._received(last[1]) - soak_module._received(first[1])
    assert published - received == pytest.approx(0.0)   # the reset's state is one state


def test_the_interpolated_count_is_off_by_one_at_the_sims_rate_and_by_more_where_it_stalled() -> None:
    counters = _counters()   # 20 states a second, dt 50 ms
    dt_ns = 50_000_000
    assert counters.published_uncertainty(10**9 // 2, dt_ns) == pytest.approx(1.0)
    assert counters.published_uncertainty(10**9, dt_ns) == 1.0   # at a message: read, not interpolated
    # 6 s to 7 s: only 4 states (the timer stalled): interpolated 2 at 6.5 s, truly 0 to 4.
    counters.series[SIM_STATUS].append((7 * 10**9, {"steps": 124.0, "resets": 1.0, "ood_pushes": 0.0,
                                                    "commands_received": 124.0}))
    assert counters.at(SIM_STATUS, soak_module._published, 6 * 10**9 + 10**9 // 2) == pytest.approx(123.0)
    assert counters.published_uncertainty(6 * 10**9 + 10**9 // 2, dt_ns) == pytest.approx(2.0)
    # A reset in the interval (2 s to 3 s: 20 steps and the reset's state) may add a state
    # beyond the timer's one a period: at 2.5 s interpolated 10.5, truly 9 to 12.
    assert counters.published_uncertainty(2 * 10**9 + 10**9 // 2, dt_ns) == pytest.approx(1.5)


def test_reset_intervals_cover_the_handshake() -> None:
    counters = _counters()
    spans = counters.reset_intervals(margin_ns=50_000_000)
    assert spans == [(2 * 10**9 + 10**9 // 2 - 50_000_000, 3 * 10**9 + 10**9 // 2 + 50_000_000)]
    assert soak_module._in_spans(3 * 10**9, spans) and not soak_module._in_spans(10**9, spans)


def test_a_reset_handshake_over_several_messages_is_one_span() -> None:
    """The episode ends between the messages at 0 and 200 ms, its reset is answered between
    400 and 600 ms: the whole handshake is the span, the message in between included."""
    counters = soak_module._Counters()
    ms = 1_000_000
    for t, episodes, resets in ((0, 0, 0), (200, 1, 0), (400, 1, 0), (600, 1, 1), (800, 1, 1)):
        counters.series[POLICY_STATUS].append((t * ms, {"episodes": float(episodes), "resets": float(resets)}))
    spans = counters.reset_intervals(margin_ns=50 * ms)
    assert spans == [(-50 * ms, 650 * ms)]
    assert soak_module._in_spans(300 * ms, spans) and not soak_module._in_spans(700 * ms, spans)


def test_cli_arguments() -> None:
    args = build_parser().parse_args(["bench", "soak", "--minutes", "0.3", "--json"])
    assert (args.bench, args.minutes, args.json, args.task, args.threads) == ("soak", 0.3, True, "half_cheetah", 1)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "soak", "--minutes", "0"])


def test_bad_options_fail_before_anything_starts(tmp_path) -> None:
    with pytest.raises(ValueError):
        bench_soak(SoakOptions(minutes=0, log_dir=tmp_path))
    with pytest.raises(ValueError):
        bench_soak(SoakOptions(task="no_such_robot", log_dir=tmp_path))


def test_each_episode_counted_has_its_return_at_the_windows_edges() -> None:
    """``episodes`` is the difference of policy_node's first messages at or after the window's
    start and end; the returns are read from the same messages, so an episode ending just
    after the window's end (seen in CI: 4 episodes, 3 returns) or just before its start is
    on both lists or on neither."""
    counters = soak_module._Counters()
    counters.series[POLICY_STATUS] = [(stamp, {"episodes": float(episodes), "last_episode_return": ret})
                                      for stamp, episodes, ret in [(90, 0, 0.0), (110, 1, 5.0), (150, 2, 6.0),
                                                                   (190, 2, 6.0), (210, 3, 7.0)]]
    start = counters.first_after(POLICY_STATUS, 100)    # the window: 100 .. 200
    end = counters.first_after(POLICY_STATUS, 200)
    assert end[1]["episodes"] - start[1]["episodes"] == 2
    assert counters.episode_returns(start[0], end[0]) == [6.0, 7.0]
