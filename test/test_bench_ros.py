"""``sero bench ros``: a short run of both phases gives every key with sane values (not the
targets: those belong to the benchmark), and the control-period bookkeeping on hand-made
timestamps."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from ros_helpers import free_domain_id
import sero_ros.tools.bench_ros as bench_ros_module
from sero_ros.nodes.parameters import LEARNER_NODE, by_name, with_learner
from sero_ros.tools.bench_ros import (BenchError, BenchRosOptions, bench_ros, control_periods, learner_cpus, targets_met,
                                      learner_params, stack_arguments)
from sero_ros.tools.processes import Stack
from sero_ros.cli import build_parser
from sero_ros.offline import RunOptions, train

DT_NS = 50_000_000  # HalfCheetah: 20 Hz
KEYS = ("ros_steps_per_s", "inprocess_steps_per_s", "ratio", "control_latency_p50_ms",
        "control_latency_p99_ms", "missed_periods", "learner", "control_rate_hz", "weights_bytes",
        "weights_publish_ms")


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bench-ros-tiny")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # on a busy 2-core machine torch's default of 2 is ~20x slower here
    try:
        return train(RunOptions(task="half_cheetah", steps=300, out_dir=out, eval_every=10**9, eval_episodes=1,
                                save_every=10**9, replay_capacity=1000, random_steps=300, batch_size=64,
                                progress=False))
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def remote_result(tiny_checkpoint: Path, tmp_path_factory) -> dict:
    """One run with the learner remote, which measures the local stack beside it."""
    return bench_ros(BenchRosOptions(checkpoint=tiny_checkpoint, seconds=2.0, batch_size=64, learning_starts=64,
                                     warmup_s=0.5, log_dir=tmp_path_factory.mktemp("bench-ros-logs"),
                                     domain_id=free_domain_id(), learner="remote"))


@pytest.fixture(scope="module", params=["remote", "local"])
def result(remote_result: dict, request) -> dict:
    """Each stack's figures with the run's settings (the local stack's are under 'local')."""
    if request.param == "remote":
        return remote_result
    return {**{k: v for k, v in remote_result.items() if k != "local"}, **remote_result["local"]}


def test_the_json_has_every_key(result: dict) -> None:
    for key in KEYS:
        assert key in result, key
    if result["learner"] == "local":   # no weights over the wire
        assert result["weights_bytes"] is None and result["weights_publish_ms"] is None
    else:   # HalfCheetah's policy is about 295 kB; each publication takes a measurable time
        assert result["weights_bytes"] > 100_000 and 0 < result["weights_publish_ms"] < 1000
    for key in ("ros_updates_per_step", "inprocess_updates_per_step", "ros_updates_per_s",
                "inprocess_updates_per_s", "control_periods", "latency_seconds", "lockstep_ros_seconds",
                "lockstep_inprocess_seconds", "torch_threads", "task", "checkpoint", "log_dir"):
        assert key in result, key


def test_rates_are_positive_and_the_ratio_is_theirs(result: dict) -> None:
    assert result["ros_steps_per_s"] > 0
    assert result["inprocess_steps_per_s"] > 0
    ratio = result["ros_steps_per_s"] / result["inprocess_steps_per_s"]
    assert result["ratio"] == pytest.approx(ratio, rel=0.01)
    assert len(result["ratio_per_round"]) == result["lockstep_rounds"] >= 2
    assert result["lockstep_ros_seconds"] > 0 and result["lockstep_inprocess_seconds"] > 0
    by_node = result["ros_cpu_ms_per_step_by_node"]
    assert set(by_node) == {"sim_bridge", "ood_monitor_node", "policy_node"} | (
        {"learner_node"} if result["learner"] == "remote" else set())
    assert sum(by_node.values()) == pytest.approx(result["ros_cpu_ms_per_step"], rel=0.02)


def test_both_sides_learned_like_for_like(result: dict) -> None:
    assert result["ros_updates_per_s"] > 0 and result["inprocess_updates_per_s"] > 0
    # sync_updates (the default): the ROS learner does the setting, 1 per step (window edges
    # between two /diagnostics messages may catch an update of the step before)
    assert result["sync_updates"] is True and result["updates_per_step_setting"] == 1.0
    # (one per round either side: a short run on a busy machine has few steps to spread it over)
    rounds = len(result["ratio_per_round"])
    ros_transitions = max(sum(d["ros_transitions"] for d in result["lockstep_rounds_detail"]), 1)
    assert result["ros_updates_per_step"] == pytest.approx(1.0, abs=max(0.1, 2 * rounds / ros_transitions))
    # matched (the default): the in-process loop does what the ROS learner achieved, up to the
    # update still in flight when a round ends, one per round either side
    edge = 2 * rounds / result["inprocess_steps"]
    assert result["inprocess_updates_per_step"] == pytest.approx(result["ros_updates_per_step"],
                                                                 abs=max(0.02, edge))
    assert result["updates_per_step_matched"] is True


def test_latency_percentiles_and_missed_periods(result: dict) -> None:
    p50, p99 = result["control_latency_p50_ms"], result["control_latency_p99_ms"]
    assert 0 < p50 <= p99 < 1000
    assert result["control_latency_samples"] > 0
    assert isinstance(result["missed_periods"], int)
    assert 0 <= result["missed_periods"] <= result["control_periods"]
    assert result["control_periods"] > 0
    assert result["control_rate_hz"] == pytest.approx(20.0)
    assert result["latency_sim_steps"] > 0 and result["latency_learner_updates"] > 0


def test_every_node_stopped_cleanly(result: dict) -> None:
    assert set(result["lockstep_exit_codes"].values()) == {0}, result["lockstep_exit_codes"]
    assert set(result["latency_exit_codes"].values()) == {0}, result["latency_exit_codes"]
    assert (Path(result["log_dir"]) / "latency_timing.csv").is_file()


# --- control periods on hand-made timestamps -------------------------------------------------------
def _states(count: int, start_ns: int = 10**12) -> list[tuple[int, int]]:
    return [(start_ns + k * DT_NS, k * DT_NS) for k in range(count)]


def test_one_command_per_period_gives_its_latency() -> None:
    states = _states(11)
    commands = [t + 3_000_000 for t, _ in states]
    periods = control_periods(states, commands, DT_NS)
    assert periods["control_periods"] == 10 and periods["missed_periods"] == 0
    assert periods["extra_commands"] == 0 and periods["unobserved_states"] == 0
    assert periods["latencies_ms"] == pytest.approx([3.0] * 10)


def test_a_period_without_a_command_is_missed_and_a_late_answer_is_no_sample() -> None:
    states = _states(6)
    commands = [t + 2_000_000 for t, _ in states]
    commands[2] = states[3][0] + 1_000_000   # the answer to state 2 comes after state 3
    periods = control_periods(states, commands, DT_NS)
    assert periods["missed_periods"] == 1          # period 2: nothing published in it
    assert periods["extra_commands"] == 1          # period 3: the late answer and its own
    assert len(periods["latencies_ms"]) == 3       # periods 0, 1, 4


def test_tagged_answers_time_every_state_the_late_ones_too() -> None:
    """Paired by the stamp a command answers, a late answer is a sample (the slowest one, which
    pairing by period lost), and a steady lag over a period is timed against its own state."""
    states = _states(6)
    late_ms = DT_NS / 1e6 + 9.0                                # state 1's answer after state 2
    latencies_ms = [2.0, late_ms, 2.0, 2.0, 2.0, 2.0]
    answers = {stamp: t + round(ms * 1_000_000) for (t, stamp), ms in zip(states, latencies_ms)}
    periods = control_periods(states, sorted(answers.values()), DT_NS, answers=answers)
    assert periods["missed_periods"] == 1 and periods["extra_commands"] == 1   # as before, by period
    assert periods["latencies_ms"] == pytest.approx(latencies_ms[:5])
    lagging = {stamp: t + DT_NS + 2_000_000 for t, stamp in states}             # a period and 2 ms late
    periods = control_periods(states, sorted(lagging.values()), DT_NS, answers=lagging)
    assert periods["latencies_ms"] == pytest.approx([DT_NS / 1e6 + 2.0] * 5)


def test_a_stack_whose_learner_failed_or_whose_nodes_did_not_exit_cleanly_meets_no_target_of_it() -> None:
    """Control goes on when the learner fails: its latency figures are then no learning stack's."""
    good = {"control_latency_p99_ms": 5.0, "missed_periods": 0, "latency_learner_error": "",
            "latency_learner_updates": 500, "latency_exit_codes": {"policy_node": 0, "sim_bridge": 0}}
    assert all(targets_met(good).values())
    assert not targets_met({**good, "latency_learner_error": "LearnerFailure: critic_loss=inf"})["learning_ran"]
    assert not targets_met({**good, "latency_learner_updates": 0})["learning_ran"]
    assert not targets_met({**good, "latency_exit_codes": {"policy_node": 1, "sim_bridge": 0}})["nodes_exited_cleanly"]


def test_a_state_the_bench_did_not_see_leaves_its_period_unjudged() -> None:
    states = _states(6)
    del states[3]
    commands = [t + 2_000_000 for t, _ in states]
    periods = control_periods(states, commands, DT_NS)
    assert periods["unobserved_states"] == 1
    assert periods["control_periods"] == 3 and periods["missed_periods"] == 0   # 4 pairs, 1 across the gap


def test_no_states_no_periods() -> None:
    periods = control_periods([], [], DT_NS)
    assert periods["control_periods"] == 0 and periods["latencies_ms"] == []


# --- the rest of the surface ----------------------------------------------------------------------
def test_without_a_shipped_checkpoint_a_tiny_one_is_trained(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(bench_ros_module, "shipped_checkpoint", lambda task: Path("/nonexistent/absent.safetensors"))
    monkeypatch.setattr(bench_ros_module, "TINY_TRAINING_STEPS", 300)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)   # as bench_ros does before it trains
    try:
        path, source = bench_ros_module.bench_checkpoint(BenchRosOptions(), tmp_path, lambda message: None)
    finally:
        torch.set_num_threads(threads)
    assert path.is_file() and path.is_relative_to(tmp_path)
    assert "trained for the bench" in source


def test_cli_arguments() -> None:
    args = build_parser().parse_args(["bench", "ros", "--seconds", "3", "--phase", "latency", "--json"])
    assert (args.bench, args.seconds, args.phase, args.json) == ("ros", 3.0, "latency", True)
    assert args.task == "half_cheetah" and args.checkpoint is None and args.inprocess_updates == "matched"
    assert args.learner == "local"
    assert build_parser().parse_args(["bench", "ros", "--learner", "remote"]).learner == "remote"


def test_a_remote_learner_gets_the_policy_nodes_learner_settings(tmp_path: Path) -> None:
    options = BenchRosOptions()
    policy = {**learner_params(options, tmp_path / "c.safetensors"), "learning_starts": 64, "sync_updates": True,
              "seed": 3, "save_path": tmp_path / "policy.safetensors", "stale_timeout_s": 600.0}
    assert with_learner("local", policy, save_path=tmp_path / "learner.safetensors") == (policy, None)
    remote, learner = with_learner("remote", policy, save_path=tmp_path / "learner.safetensors")
    assert remote == {**policy, "learner": "remote"}
    shared = set(by_name(LEARNER_NODE)) & set(policy)
    assert {"batch_size", "updates_per_step", "publish_every_updates", "sync_updates", "learning_starts",
            "aux_coef", "upc_coef", "checkpoint", "seed", "learner_nice"} <= shared
    assert learner == {**{name: policy[name] for name in shared}, "save_path": tmp_path / "learner.safetensors"}
    arguments = stack_arguments("half_cheetah", {}, {}, remote, learner)
    assert list(arguments) == ["sim_bridge", "ood_monitor_node", "learner_node", "policy_node"]
    assert "stale_timeout_s" not in " ".join(arguments["learner_node"])   # only names its table has


def test_a_stack_refuses_a_node_it_does_not_know(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no stack node 'planner_node'"):
        Stack({"planner_node": []}, 0, tmp_path)


def test_bad_options_fail_before_anything_starts(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        bench_ros(BenchRosOptions(seconds=0, log_dir=tmp_path))
    with pytest.raises(ValueError):
        bench_ros(BenchRosOptions(inprocess_updates="more", log_dir=tmp_path))
    with pytest.raises(ValueError, match="learner"):
        bench_ros(BenchRosOptions(learner="elsewhere", log_dir=tmp_path))
    with pytest.raises(ValueError, match="pin_learner"):
        bench_ros(BenchRosOptions(pin_learner=True, log_dir=tmp_path))   # nothing to pin: the learner is local


def test_pinning_puts_learner_node_alone_on_the_last_cpu(monkeypatch) -> None:
    arguments = {"sim_bridge": [], "ood_monitor_node": [], "learner_node": [], "policy_node": []}
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 2, 5})
    cpus = learner_cpus(arguments)
    assert cpus.pop("learner_node") == {5}
    assert set(cpus.values()) == {frozenset({0, 2})} and set(cpus) == set(arguments) - {"learner_node"}
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})
    with pytest.raises(BenchError, match="at least 2 CPUs"):
        learner_cpus(arguments)
