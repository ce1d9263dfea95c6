"""``sero bench ros``: the ROS stack measured against the in-process loop, in one run.

Two phases, each on a fresh three-process stack (sim_bridge_node, ood_monitor_node,
policy_node in ``retraining`` mode with learning on), started like ``sero demo`` on a ROS
domain of its own, stopped with SIGINT (policy first) and waited for. ``--learner remote``
(``learner``): the stack has a fourth process, learner_node, started before policy_node
(``learner: remote``) and stopped after it, with the learner settings the bench gives
policy_node otherwise (``learner_params`` and the phase's own: ``with_learner``), and each
phase also runs on the local stack, one after the other (the remote first).

The JSON: the run's settings (``task``, ``control_rate_hz`` = 1/dt of the task, the rate of
phase (b), ...), ``learner`` (``local`` or ``remote``) and the figures below of that stack;
a remote run adds ``local``: the local stack's figures of the same run under the same keys
(``local.ratio``, ``local.control_latency_p99_ms``, ...), its own in-process rounds and
``targets_met`` included. (c) The cost of sending weights, from learner_node's /diagnostics
at the end of phase (b) (of (a) when (b) did not run: ``weights_phase``): ``weights_bytes``
(one payload), ``weights_publish_ms`` / ``weights_publish_p99_ms`` (p50 / p99 of encoding
and publishing one, over its last <= 2000), ``weights_publications``; all null for the
local learner, whose weight swap is a reference in the process.

(a) Lock-step throughput (``sim_bridge lockstep: true``). Environment steps per second
    through the stack's processes, side by side with the in-process loop: the gym env of the
    same task variant (OOD, the retraining phase) and the same Agent / OnlineLearner doing
    the same work per step as policy_node (stochastic action of the acting copy, d^u of the
    new state with the same N, one stored transition, updates, a weight swap every
    ``publish_every`` updates), from the same checkpoint. The two sides alternate in rounds
    (``ros, in-process, ros, in-process, ...``) of equal length, so a change in the
    machine's load hits both: during an in-process round the policy process is frozen
    (SIGSTOP; the lock-step loop then waits with it, and the sim and the monitor are idle),
    then continued (SIGCONT). The sim runs with ``republish_period_s`` longer than a round:
    a republication of the state the frozen policy had answered would make the thawed
    policy resend its command, two commands in flight; the bench starts the loop itself
    with /sim/reset. Only whole rounds count, each measured between two of the
    simulator's /diagnostics messages (their stamps and step counters), warm-up excluded.

    Like for like: policy_node's learner thread never slows control unless told to, so by
    itself it may do fewer updates per stored transition than asked. The bench therefore
    runs it with ``sync_updates: true`` (a new state waits until the learner has caught up:
    exactly ``updates_per_step``, the study's retraining phase over ROS, with each update
    overlapping the next step's round trip), the in-process loop does the same with its own
    learner thread, and it runs each round at the update-to-data ratio the ROS learner has
    achieved so far (``--inprocess-updates matched``, the default). The JSON gives both
    achieved ratios (``ros_updates_per_step``, ``inprocess_updates_per_step``) and says in
    ``updates_per_step_matched`` whether they agree (and in ``note`` when the ROS side did
    fewer than asked). ``--no-sync-updates`` measures the free-running learner;
    ``--inprocess-updates setting`` makes the in-process loop do exactly the setting.
    ``ratio`` = ``ros_steps_per_s / inprocess_steps_per_s`` (``ratio_target``: 0.8 local,
    0.95 remote; reported, not asserted), per round in ``ratio_per_round``. CPU:
    ``ros_cpu_cores`` / ``inprocess_cpu_cores`` is the CPU each side got while it ran (on a
    busy machine the side with more runnable threads tends to get more),
    ``*_cpu_ms_per_step`` the CPU work per step, less sensitive to the load, and
    ``ros_cpu_ms_per_step_by_node`` where the stack's goes (learner_node's included).
    ``lockstep_stalled_s``: time in the ROS rounds in which the sim did not step at all (a
    message the middleware had to repair, a node descheduled): a stall, not slowness.

    learner remote: both policy_node and learner_node run with ``sync_updates`` (a state
    waits for learner_node's acknowledgement that the update owed has begun), the ROS
    side's updates are those learner_node reports back, and the in-process loop stays the
    local learner thread. learner_node is not frozen in the in-process rounds: it gets no
    transitions then, so it idles; what it sends the frozen policy meanwhile (progress) is
    lost and repaired at its writer's next heartbeat, 0.1 s in the tools' Fast DDS profile
    (processes.use_fast_discovery; at the default 3 s: a 1-3 s stall after every thaw).

(b) Real-time control (``lockstep: false``, ``rate_hz`` = 1/dt of the task, 20 Hz for
    HalfCheetah, 125 Hz for Hopper) with the learner running (the learning node, policy_node
    or learner_node, resumes the learner state and replay buffer that phase (a) saved, so
    updates run from the first state; a remote policy_node resumes its acting weights;
    non-episodic, ``reset_service: ''``, so no reset handshake interrupts control).

    - ``control_latency_p50_ms`` / ``_p99_ms`` / ``_max_ms``: over the measurement window
      only, from the sim's publication of a state to policy_node's publication of its
      command, both DDS source timestamps (taken by the publishers, so the bench's own
      scheduling does not enter). That is the node's "state received -> command published"
      plus the state's transport: an upper bound of it. A state is paired with the one
      command published in its period (below); periods with none are missed, periods with
      more are ambiguous (``extra_commands``) and give no sample. Target p99 <= 5 ms.
      ``policy_reported_latency_*`` is the node's own measure (``latency_*`` on its
      /diagnostics: reception -> publication, over its last <= 2000 states, so it also
      holds the node's start-up and warm-up).
    - ``missed_periods``: the sim publishes one state per control period; period k is the
      interval [t_k, t_k+1) between the source timestamps of the k-th and the (k+1)-th
      state the sim published in the window. A period is *missed* when policy_node
      published no command in it: the sim's next step then applies a command computed for
      an older state (held), or none. Counted over the window's ``control_periods``; a
      period across a state the bench did not see (a stamp step of more than one dt,
      ``unobserved_states``) is not judged. ``latency_sim_steps`` and
      ``latency_policy_commands`` (the nodes' counters between /diagnostics messages, so
      their windows may differ by a diagnostics period, a few states) cross-check it.
      Target 0. The raw timestamps are kept in ``latency_timing.csv`` (the remote stack's
      in ``latency_remote_timing.csv``) in the log directory.

Everything a node writes goes to the log directory (``--log-dir``, default a new temporary
one, kept and named in the output), named by phase (``lockstep_``, ``latency_``; with a
``_remote`` suffix for the remote stack). Without a shipped checkpoint for the task, a tiny
policy is trained for the bench into the log directory (``checkpoint_source`` says so).
"""
from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sero_ros.nodes.parameters import POLICY_NODE, by_name, node_arguments, with_learner
from sero_ros.resources import LEARNER_PLACES, params_file, shipped_checkpoint
from sero_ros.tasks import get_task
from sero_ros.tools.graph import GraphProbe, quiet_domain_probe
from sero_ros.tools.processes import NodeExited, Stack, use_fast_discovery

SIM_STATUS, POLICY_STATUS, LEARNER_STATUS = "sim_bridge: simulation", "policy_node: control", "learner_node: learner"
RATIO_TARGETS = {"local": 0.8, "remote": 0.95}
"""Phase (a)'s target ratio by where policy_node's learner runs (reported, never asserted)."""
P99_TARGET_MS, MISSED_TARGET = 5.0, 0
LOCAL_KEY = "local"
"""With ``learner: remote``: the key of the local stack's figures, measured in the same run."""
MAX_ROUND_S = 8.0
"""Longest round of phase (a): the frozen policy process must stay well inside DDS's
participant lease (Fast DDS: 20 s by default) of the processes that watch it."""
DRAIN_S = 3.5
"""After phase (b)'s window: time for samples the middleware repairs late to reach the bench."""
REPUBLISH_S = 30.0
LATE_DELIVERY_NS = 500_000_000
TINY_TRAINING_STEPS = 600


class BenchError(RuntimeError):
    """The bench could not measure (nothing moved): the message says why."""


BENCH_ERRORS = (BenchError, NodeExited, TimeoutError)
"""What ends a bench with a message instead of a traceback: it could not measure, a node
stopped by itself (NodeExited names it and its log), or an answer never came."""


_POLICY = by_name(POLICY_NODE)


@dataclass
class BenchRosOptions:
    task: str = "half_cheetah"
    checkpoint: Path | None = None
    """Default: the shipped checkpoints/<task>.safetensors (a tiny one is trained if absent)."""
    seconds: float = 30.0
    """Measured seconds per phase; phase (a) gives each side this long in total."""
    torch_threads: int = 1
    updates_per_step: float = 1.0
    inprocess_updates: str = "matched"
    """matched: the in-process loop does the updates per step the ROS learner achieved;
    setting: exactly ``updates_per_step``."""
    sync_updates: bool = True
    """Phase (a): policy_node holds each new state until its learner has caught up
    (``sync_updates``), so the ROS side does exactly ``updates_per_step``. False: the
    learner runs free and falls behind when it cannot keep up."""
    # policy_node's defaults (its parameter table), but a smaller buffer: a bench runs minutes.
    batch_size: int = _POLICY["batch_size"].default
    learning_starts: int = _POLICY["learning_starts"].default
    mc_samples: int = _POLICY["mc_samples"].default
    replay_capacity: int = 100_000
    publish_every: int = _POLICY["publish_every_updates"].default
    seed: int = 0
    phases: tuple[str, ...] = ("lockstep", "latency")
    learner: str = "local"
    """Where policy_node's learner runs: local (its thread) or remote (a learner_node process;
    the run then measures the local stack too, side by side: module docstring)."""
    pin_learner: bool = False
    """learner remote: learner_node alone on the last CPU, the stack's other nodes on the rest
    (the learner as if on a machine of its own); the in-process loop and the local stack stay
    unpinned."""
    log_dir: Path | None = None
    domain_id: int | None = None
    warmup_s: float = 2.0
    startup_timeout_s: float = 120.0
    progress: Callable[[str], None] | None = None


# --- the bench's own view of the graph ------------------------------------------------------
class BenchGraph(GraphProbe):
    """The bench's rclpy node on the stack's domain: /diagnostics (and, in phase (b), the
    source timestamps of every state and command)."""

    def __init__(self, domain_id: int):
        super().__init__(domain_id, f"sero_bench_ros_{os.getpid()}")
        from diagnostic_msgs.msg import DiagnosticArray

        from sero_ros.nodes.ros_conversions import DIAGNOSTICS_TOPIC

        self.status: dict[str, list[tuple[int, dict[str, str]]]] = {}
        """status name -> [(header stamp ns, values)] in arrival order."""
        self._since_ns = 0
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, 50)
        self.states: list[tuple[int, int]] = []      # (source timestamp ns, state stamp ns)
        self.commands: list[int] = []                # source timestamp ns
        self.answers: dict[int, int] = {}            # stamp of the state a command answers -> the first one's
        self.late_deliveries = 0
        """States and commands that reached the bench more than LATE_DELIVERY_NS after they were sent."""
        self._timing_subscriptions: list = []

    def _on_diagnostics(self, msg) -> None:
        from sero_ros.nodes.ros_conversions import diagnostic_values, stamp_nanoseconds

        stamp = stamp_nanoseconds(msg.header.stamp)
        if stamp < self._since_ns:
            return   # from an earlier stack, still queued here
        for status in msg.status:
            self.status.setdefault(status.name, []).append((stamp, diagnostic_values(status)))

    def forget(self) -> None:
        """From now on only diagnostics stamped from now on (the nodes' clocks are the system
        clock): messages of a stack stopped earlier may still wait in this node's queue."""
        self.status.clear()
        self._since_ns = time.time_ns()

    def watch_timing(self) -> None:
        """Record the source timestamp of every /joint_states and command message."""
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from sero_ros.nodes.ros_conversions import COMMAND_TOPIC, JOINT_STATES_TOPIC, answered_stamp, stamp_nanoseconds

        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=500, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)

        def late(info) -> int:
            source = int(info["source_timestamp"])
            self.late_deliveries += int(info["received_timestamp"]) - source > LATE_DELIVERY_NS
            return source

        def on_state(msg, info) -> None:
            self.states.append((late(info), stamp_nanoseconds(msg.header.stamp)))

        def on_command(msg, info) -> None:
            published = late(info)
            self.commands.append(published)
            try:
                answers = answered_stamp(msg)
            except ValueError:
                answers = None   # a malformed tag: the sim refuses it, the bench pairs it by period
            if answers is not None:
                self.answers.setdefault(answers, published)

        self._timing_subscriptions = [
            self.node.create_subscription(JointState, JOINT_STATES_TOPIC, on_state, qos),
            self.node.create_subscription(Float64MultiArray, COMMAND_TOPIC, on_command, qos)]

    def unwatch_timing(self) -> None:
        for subscription in self._timing_subscriptions:
            self.node.destroy_subscription(subscription)
        self._timing_subscriptions = []
        self.states, self.commands, self.answers, self.late_deliveries = [], [], {}, 0

    def count(self, name: str) -> int:
        return len(self.status.get(name, ()))

    def latest(self, name: str) -> tuple[int, dict[str, str]] | None:
        messages = self.status.get(name)
        return messages[-1] if messages else None

    def next_status(self, name: str, check: Callable[[], None],
                    timeout: float = 10.0) -> tuple[int, dict[str, str]]:
        """The first message of ``name`` that arrives from now on."""
        seen = self.count(name)
        self.spin_until(lambda: self.count(name) > seen, timeout, f"/diagnostics from '{name}'", check)
        return self.status[name][seen]


def wait_for_learning(graph: BenchGraph, stack: Stack, timeout: float) -> None:
    """Until policy_node's online updates grow (this stack's: see ``BenchGraph.forget``). A
    count above 0 is not enough: a resumed policy_node reports its save's count at once, and
    with a remote learner that may be before learner_node has started."""
    first: list[float] = []

    def learning() -> bool:
        latest = graph.latest(POLICY_STATUS)
        if latest is None:
            return False
        updates = status_number(latest[1], "online_updates", 0)
        if not first:
            first.append(updates)
        return updates > first[0]

    graph.spin_until(learning, timeout, "learning in policy_node (online_updates growing)", stack.check)


def status_number(values: dict[str, str], key: str, default: float = math.nan) -> float:
    try:
        return float(values[key])
    except (KeyError, ValueError):
        return default


def learner_params(options: BenchRosOptions, checkpoint: Path) -> dict:
    """policy_node's parameters that fix the work per step, as the in-process loop has them
    (given explicitly, whatever the params file says). ``learner_nice``: policy_node's default,
    given so that a learner_node on the same machine (``with_learner``) yields to control as
    policy_node's learner thread does (learner_node's own default is 0: a machine of its own)."""
    spec = get_task(options.task).spec
    return {"checkpoint": checkpoint, "initial_mode": "retraining", "retraining_enabled": True,
            "in_distribution_exit_s": 0.0, "criterion": "own", "divergence": "sampled",
            "aux_coef": float(spec.aux_coef), "upc_coef": float(spec.upc_coef),
            "own_criterion_epsilon": spec.own_criterion_epsilon, "mc_samples": options.mc_samples,
            "updates_per_step": float(options.updates_per_step), "batch_size": options.batch_size,
            "replay_capacity": options.replay_capacity, "publish_every_updates": options.publish_every,
            "learner_nice": _POLICY["learner_nice"].default,
            # No periodic save (the params file's): the in-process loop has none, and with
            # sync_updates a save holds the lock-step loop.
            "save_every_updates": 0,
            "torch_threads": options.torch_threads, "diagnostics_period_s": 0.2}


def stack_arguments(task: str, sim: dict, monitor: dict, policy: dict,
                    learner: dict | None = None) -> dict[str, list[str]]:
    """Each node's ``--ros-args`` (the task's params file, then ``values``); learner_node only
    when ``learner`` is given (``with_learner``)."""
    params = params_file(task)
    common = ["--params-file", str(params)] if params.is_file() else []
    nodes = {"sim_bridge": sim, "ood_monitor_node": monitor, "learner_node": learner, "policy_node": policy}
    return {name: common + node_arguments(name, {"task": task, **values})
            for name, values in nodes.items() if values is not None}


def weights_cost(learner_status: dict[str, str] | None, phase: str) -> dict:
    """(c) from learner_node's last /diagnostics of ``phase``: bytes and milliseconds (encode +
    publish, p50 and p99 over its last <= 2000) per weights publication. None without a
    learner_node: the local learner swaps a reference, nothing is serialised or sent."""
    if learner_status is None:
        return {"weights_bytes": None, "weights_publish_ms": None, "weights_publish_p99_ms": None,
                "weights_publications": None, "weights_phase": None}
    return {"weights_bytes": int(status_number(learner_status, "weights_bytes", 0)),
            "weights_publish_ms": rounded(status_number(learner_status, "weights_publish_ms_p50_ms")),
            "weights_publish_p99_ms": rounded(status_number(learner_status, "weights_publish_ms_p99_ms")),
            "weights_publications": int(status_number(learner_status, "weights_published", 0)),
            "weights_phase": phase}


def resumable(saved: Path | None, fresh: Path) -> dict:
    """A node's save_path and resume in phase (b): phase (a)'s save when there is one, else
    ``fresh`` (a path of its own, nothing resumed)."""
    if saved is not None and saved.is_file():
        return {"save_path": saved, "resume": True}
    return {"save_path": fresh, "resume": False}


# --- the in-process loop -----------------------------------------------------------------------
ROUND_CATCH_UP_S = 10.0
"""How long an in-process round waits at its end for the updates owed for its steps."""


class _InProcessLoop:
    """policy_node's work per state without ROS: the same RecoveryLoop (runtime.recovery) in
    retraining with ``sync_updates``, its Agent and OnlineLearner with the learner thread, and
    the simulator (sim_bridge.simulation) stepped in this process on each command."""

    def __init__(self, options: BenchRosOptions, checkpoint: Path):
        from sero_ros.nodes.parameters import defaults, detection_settings
        from sero_ros.runtime.assembly import build_recovery
        from sim_bridge.simulation import Simulation

        self.task = get_task(options.task)
        # Built as policy_node builds it, from the same values: its defaults and what the
        # bench gives the node (learner_params); with sync_updates its learner thread runs
        # at the same priority, and a new state waits until the learner took the updates owed.
        values = {**defaults(POLICY_NODE, self.task.spec), **learner_params(options, checkpoint),
                  "task": options.task, "learning_starts": options.learning_starts, "sync_updates": True,
                  "seed": options.seed}
        self.loop, _ = build_recovery(values, detection_settings(values))
        self.online, self.replay = self.loop.online, self.loop.online.replay
        self.sim = Simulation(self.task.spec)
        self.online.start()
        self._spawn_rng = np.random.default_rng(options.seed)
        self._spawn()
        self._commands: list[np.ndarray] = []

    def _spawn(self) -> None:
        from sim_bridge.envs import spawn

        spawn(self.task, self.sim, "ood", self._spawn_rng)

    def _step(self) -> None:
        """One state through the loop (its d^u, its transition, held for the learner as the node
        is), then the simulator's step on the command, or the reset that ends an episode."""
        from sero_ros.runtime.recovery import RobotState

        # Sim time runs on through a reset: the reset's state has the stamp of the episode's last
        # one, which the loop takes as a jump (no transition), as it must.
        state = RobotState(self.sim.qpos, self.sim.qvel, round(self.sim.time * 1e9))
        self._commands.clear()
        if self.loop.step(state, self._commands.append).episode_over:
            self._spawn()
        else:
            self.sim.step(self._commands[0])

    def warm_up(self, seconds: float, updates_per_step: float, timeout_s: float) -> None:
        """Fill the buffer to ``learning_starts`` (no updates, as the node's first states),
        then run ``seconds`` with updates; nothing of it is measured."""
        self.online.updates_per_step = updates_per_step
        deadline = time.monotonic() + timeout_s
        while len(self.replay) < self.online.learning_starts and time.monotonic() < deadline:
            self._step()
        started = time.perf_counter()
        while time.perf_counter() - started < seconds:
            self._step()

    def run(self, seconds: float, updates_per_step: float) -> dict[str, float]:
        """Steps for ``seconds`` at ``updates_per_step`` (the ROS side's ratio so far when
        matched); the round ends once the learner has taken the updates owed (the one in
        flight counts in the next round)."""
        self.online.updates_per_step = updates_per_step
        before, transitions = self.online.stats(), self.loop.counts["transitions"]
        cpu, started = time.process_time(), time.perf_counter()
        steps = 0
        while time.perf_counter() - started < seconds:
            self._step()
            steps += 1
        # Not the loop's 1 s hold limit: on a starved machine the round's last updates came
        # after it and, done during the ROS round, counted in neither (seen: 0.949 per step).
        # Idle, not only caught up: the last update taken is still running then, and finished
        # by the next round's start it counted in neither (one per round: 0.966-0.983 per step
        # against the ROS side's 0.987-1.011 in 2-round runs, AMD EPYC).
        self.online.wait_until_idle(ROUND_CATCH_UP_S)
        after = self.online.stats()
        return {"seconds": time.perf_counter() - started, "cpu_s": time.process_time() - cpu,
                "steps": steps, "updates": after.online_updates - before.online_updates,
                "transitions": self.loop.counts["transitions"] - transitions}

    def close(self) -> None:
        self.online.stop()


# --- helpers ---------------------------------------------------------------------------------------
def quiet_domain(requested: int | None) -> tuple[int, BenchGraph]:
    """The bench's graph on ``requested``, else on a domain where nobody else is heard."""
    if requested is not None:
        graph = BenchGraph(requested)
    else:
        try:
            graph = quiet_domain_probe(BenchGraph, f"sero_bench_ros:{os.getpid()}")
        except RuntimeError as error:
            raise BenchError(str(error)) from None
    return graph.domain_id, graph


def phase_label(phase: str, learner: str) -> str:
    """A phase's name in the log directory (node logs, saves): ``lockstep``, ``lockstep_remote``, ..."""
    return phase if learner == "local" else f"{phase}_{learner}"


def learner_cpus(arguments: dict[str, list[str]]) -> dict[str, frozenset[int]]:
    """``--pin-learner``: learner_node on the last CPU this process may use, every other node of
    ``arguments`` on the others."""
    available = sorted(os.sched_getaffinity(0))
    if len(available) < 2:
        raise BenchError(f"--pin-learner needs at least 2 CPUs, this process may use {available}")
    control, learner = frozenset(available[:-1]), frozenset(available[-1:])
    return {name: learner if name == "learner_node" else control for name in arguments}


def phase_stack(label: str, arguments: dict[str, list[str]], domain_id: int, log_dir: Path,
                pin_learner: bool = False) -> Stack:
    """The stack of one phase; its ROS logs in the bench's log directory too."""
    cpus = learner_cpus(arguments) if pin_learner and "learner_node" in arguments else None
    return Stack(arguments, domain_id, log_dir, prefix=f"{label}_",
                 environment={"ROS_LOG_DIR": str(log_dir / "ros_log")}, cpus=cpus)


def bench_checkpoint(options: BenchRosOptions, log_dir: Path, say: Callable[[str], None]) -> tuple[Path, str]:
    if options.checkpoint is not None:
        if not Path(options.checkpoint).is_file():
            raise FileNotFoundError(f"checkpoint not found: {options.checkpoint}")
        return Path(options.checkpoint).resolve(), "given"
    shipped = shipped_checkpoint(options.task)
    if shipped.is_file():
        return shipped.resolve(), "shipped"
    from sero_ros.offline import RunOptions, train

    say(f"no shipped checkpoint {shipped}: training a tiny one ({TINY_TRAINING_STEPS} steps) for the bench")
    out = log_dir / "tiny_checkpoint"
    path = train(RunOptions(task=options.task, steps=TINY_TRAINING_STEPS, out_dir=out, seed=options.seed,
                            eval_every=10**9, eval_episodes=1, save_every=10**9, replay_capacity=10_000,
                            random_steps=TINY_TRAINING_STEPS, progress=False))
    return path.resolve(), (f"trained for the bench: {TINY_TRAINING_STEPS} SAC steps on random actions "
                            f"(no shipped checkpoint at {shipped}); same network sizes, untrained behaviour")


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "max": round(float(max(values)), 3)}


def rounded(value: float, digits: int = 3) -> float | None:
    return None if value is None or not math.isfinite(value) else round(value, digits)


def control_periods(states: list[tuple[int, int]], commands: list[int], dt_ns: int,
                    missed_at: list[int] | None = None, answers: dict[int, int] | None = None) -> dict:
    """Missed control periods and state-to-command times from source timestamps.

    ``states``: (publication time, stamp) of every state the sim published in the window, in
    order; ``commands``: publication times of the policy's commands. Period k runs from the
    k-th state's publication to the (k+1)-th's; it is missed when no command was published in
    it. ``latencies_ms``: publication of a state to that of the command that answers it, by
    the stamp the command carries (``answers``: stamp -> publication time), late ones
    included; without tags, the one command in its period (periods with two or more,
    ``extra_commands``, are then ambiguous and give none). A stamp step other than one ``dt``
    means the bench did not see a state: the period across the gap is not judged
    (``unobserved_states`` counts the missing states). ``missed_at``, when given, gets the
    start (publication time of its state) of every missed period appended.
    """
    commands = sorted(commands)
    index = np.searchsorted(np.asarray(commands, dtype=np.int64),
                            np.asarray([t for t, _ in states], dtype=np.int64), side="left")
    periods = missed = extra = unobserved = 0
    latencies: list[float] = []
    tolerance = max(dt_ns // 1000, 1000)
    for k in range(len(states) - 1):
        (start, stamp), (_, next_stamp) = states[k], states[k + 1]
        gap = next_stamp - stamp
        if abs(gap - dt_ns) > tolerance:
            if gap > dt_ns:
                unobserved += max(round(gap / dt_ns) - 1, 0)
            continue
        periods += 1
        first, last = int(index[k]), int(index[k + 1])
        published = last - first
        if published == 0:
            missed += 1
            if missed_at is not None:
                missed_at.append(start)
        elif published > 1:    # a late answer and this state's
            extra += published - 1
        if answers:
            if stamp in answers and answers[stamp] >= start:
                latencies.append((answers[stamp] - start) * 1e-6)
        elif published == 1:   # untagged: it answers this state, the node answers in order
            latencies.append((commands[first] - start) * 1e-6)
    return {"control_periods": periods, "missed_periods": missed, "extra_commands": extra,
            "unobserved_states": unobserved, "latencies_ms": latencies}


def _kick_lockstep(graph: BenchGraph, stack: Stack, timeout: float) -> None:
    """Start the lock-step loop: /sim/reset (a fresh state) once a second until policy_node
    has received one. The sim's first state went out before the policy was there, and with
    ``republish_period_s: REPUBLISH_S`` it would not come again for that long. A reset is
    only sent while the policy's latest diagnostics (0.2 s old at most) show no state, so
    no command of it can be in flight (a reset under a command in flight would leave two)."""
    from std_srvs.srv import Trigger

    from sero_ros.nodes.ros_conversions import RESET_SERVICE

    client = graph.node.create_client(Trigger, RESET_SERVICE)
    deadline = time.monotonic() + timeout
    try:
        while True:
            latest = graph.latest(POLICY_STATUS)
            if latest is not None and status_number(latest[1], "states", 0) > 0:
                return
            stack.check()
            if time.monotonic() > deadline:
                raise BenchError(f"policy_node got no state within {timeout:g} s")
            if latest is not None and time.time_ns() - latest[0] < 250_000_000 and client.service_is_ready():
                client.call_async(Trigger.Request())
                graph.spin_for(1.0)
            else:
                graph.spin_for(0.05)
    finally:
        graph.node.destroy_client(client)


def _stalled_seconds(messages: list[tuple[int, dict[str, str]]]) -> float:
    """Time between consecutive simulator /diagnostics messages in which it did not step."""
    stalled = 0
    for (t0, before), (t1, after) in zip(messages, messages[1:]):
        if status_number(after, "steps") <= status_number(before, "steps"):
            stalled += t1 - t0
    return stalled * 1e-9


# --- phase (a) ---------------------------------------------------------------------------------------
def _lockstep_phase(options: BenchRosOptions, learner: str, checkpoint: Path, graph: BenchGraph, log_dir: Path,
                    say: Callable[[str], None]) -> tuple[dict, dict[str, Path]]:
    """Phase (a) with policy_node's learner ``learner``; the result and the saves of the nodes
    that learned (by node name), for phase (b) to resume."""
    label = phase_label("lockstep", learner)
    saves = {"policy_node": log_dir / f"{label}_policy.safetensors"}
    if learner == "remote":
        saves["learner_node"] = log_dir / f"{label}_learner.safetensors"
    policy, learner_values = with_learner(
        learner,
        {**learner_params(options, checkpoint), "learning_starts": options.learning_starts,
         "sync_updates": options.sync_updates, "seed": options.seed, "save_path": saves["policy_node"],
         "save_on_shutdown": True, "save_replay": True,
         # A frozen round is neither stale input, nor a lost reset, nor a silent learner:
         # without these the node would send a zero command (a second command in flight in the
         # lock-step loop) or a second reset on thawing, or stop waiting for its learner.
         "stale_timeout_s": 600.0, "reset_timeout_s": 600.0, "learner_timeout_s": 600.0},
        save_path=saves.get("learner_node"))
    arguments = stack_arguments(
        options.task,
        # Republishing (of a state the frozen policy answered long ago) would make the thawed
        # policy resend its command: two commands in flight, one applied to the wrong state.
        # A round is far shorter; the bench starts the loop itself (_kick_lockstep).
        sim={"spawn": "ood", "lockstep": True, "seed": options.seed, "diagnostics_period_s": 0.2,
             "republish_period_s": REPUBLISH_S},
        monitor={"checkpoint": checkpoint, "torch_threads": options.torch_threads,
                 "mc_samples": options.mc_samples},
        policy=policy, learner=learner_values)
    say(f"phase (a), learner {learner}: lock-step stack starting")
    loop = _InProcessLoop(options, checkpoint)
    graph.forget()   # only this stack's diagnostics count
    stack = phase_stack(label, arguments, graph.domain_id, log_dir, options.pin_learner)
    try:
        if learner_values is not None:   # its learner up before the first state, so none waits for it
            graph.next_status(LEARNER_STATUS, stack.check, options.startup_timeout_s)
        _kick_lockstep(graph, stack, options.startup_timeout_s)
        wait_for_learning(graph, stack, options.startup_timeout_s)
        graph.spin_for(options.warmup_s)
        stack.check()
        stack.pause("policy_node")
        loop.warm_up(options.warmup_s, options.updates_per_step, options.startup_timeout_s)

        rounds = max(2, math.ceil(options.seconds / MAX_ROUND_S))
        round_s = options.seconds / rounds
        say(f"phase (a), learner {learner}: {rounds} rounds of {round_s:.1f} s per side")
        details = []
        ros_updates = ros_transitions = 0.0
        for _ in range(rounds):
            stack.resume("policy_node")
            graph.spin_for(0.5)                                      # settle, not counted
            sim0 = graph.next_status(SIM_STATUS, stack.check)
            policy0 = graph.next_status(POLICY_STATUS, stack.check)
            cpu0 = stack.cpu_seconds()
            graph.spin_for(round_s)
            sim1 = graph.next_status(SIM_STATUS, stack.check)
            policy1 = graph.next_status(POLICY_STATUS, stack.check)
            cpu1 = stack.cpu_seconds()
            stack.pause("policy_node")
            seconds = (sim1[0] - sim0[0]) * 1e-9
            steps = status_number(sim1[1], "steps") - status_number(sim0[1], "steps")
            stalled = _stalled_seconds([m for m in graph.status[SIM_STATUS] if sim0[0] <= m[0] <= sim1[0]])
            transitions = status_number(policy1[1], "transitions") - status_number(policy0[1], "transitions")
            updates = status_number(policy1[1], "online_updates") - status_number(policy0[1], "online_updates")
            if steps <= 0:
                raise BenchError(f"the lock-step loop did not move in a {seconds:.1f} s round "
                                 f"(logs in {log_dir})")
            ros_updates, ros_transitions = ros_updates + updates, ros_transitions + transitions
            ros_utd = ros_updates / ros_transitions if ros_transitions > 0 else 0.0
            inprocess_setting = ros_utd if options.inprocess_updates == "matched" else options.updates_per_step
            local = loop.run(round_s, inprocess_setting)
            details.append({"ros_seconds": seconds, "ros_steps": steps, "ros_transitions": transitions,
                            "ros_updates": updates, "ros_stalled_s": stalled,
                            "ros_cpu_s": sum(cpu1.values()) - sum(cpu0.values()),
                            **{f"ros_cpu_s_{name}": cpu1[name] - cpu0[name] for name in cpu0},
                            **{f"inprocess_{key}": value for key, value in local.items()},
                            "inprocess_updates_per_step_setting": inprocess_setting})
        stack.resume("policy_node")
        final = graph.latest(POLICY_STATUS)[1]
        sim_final = graph.latest(SIM_STATUS)[1]
        learner_final = graph.latest(LEARNER_STATUS) if learner_values is not None else None
    finally:
        codes = stack.stop()
        loop.close()

    total = lambda key: sum(d[key] for d in details)  # noqa: E731
    ros_rate = total("ros_steps") / total("ros_seconds")
    local_rate = total("inprocess_steps") / total("inprocess_seconds")
    ros_utd = total("ros_updates") / max(total("ros_transitions"), 1)
    local_utd = total("inprocess_updates") / max(total("inprocess_transitions"), 1)
    result = {
        "ros_steps_per_s": round(ros_rate, 2),
        "inprocess_steps_per_s": round(local_rate, 2),
        "ratio": round(ros_rate / local_rate, 3),
        "ratio_target": RATIO_TARGETS[learner],
        "updates_per_step_setting": options.updates_per_step,
        "sync_updates": options.sync_updates,
        "inprocess_updates": options.inprocess_updates,
        "ros_updates_per_step": round(ros_utd, 3),
        "inprocess_updates_per_step": round(local_utd, 3),
        # Within 5 %, or within the window edges: an update in flight when a round ends counts
        # in the next, one per round either side (a short run on a busy machine has few steps).
        "updates_per_step_matched": abs(ros_utd - local_utd) <= max(0.05 * max(ros_utd, local_utd, 0.1),
                                                                    2 * len(details) / total("inprocess_steps")),
        "ros_updates_per_s": round(total("ros_updates") / total("ros_seconds"), 2),
        "inprocess_updates_per_s": round(total("inprocess_updates") / total("inprocess_seconds"), 2),
        "ros_cpu_cores": rounded(total("ros_cpu_s") / total("ros_seconds")),
        "inprocess_cpu_cores": rounded(total("inprocess_cpu_s") / total("inprocess_seconds")),
        "ros_cpu_ms_per_step": rounded(total("ros_cpu_s") / total("ros_steps") * 1e3),
        "inprocess_cpu_ms_per_step": rounded(total("inprocess_cpu_s") / total("inprocess_steps") * 1e3),
        "ros_cpu_ms_per_step_by_node": {name: rounded(total(f"ros_cpu_s_{name}") / total("ros_steps") * 1e3)
                                        for name in arguments},
        "cpu_per_step_ratio": rounded(total("inprocess_cpu_s") / total("inprocess_steps")
                                     / (total("ros_cpu_s") / total("ros_steps"))),
        # policy_node's compute_*: its callback start to the command's publication, here
        # including the sync_updates hold (waiting for the update of the transition before).
        "lockstep_policy_answer_p50_ms": rounded(status_number(final, "compute_p50_ms")),
        "lockstep_policy_answer_p99_ms": rounded(status_number(final, "compute_p99_ms")),
        "ratio_per_round": [round(d["ros_steps"] / d["ros_seconds"]
                                  / (d["inprocess_steps"] / d["inprocess_seconds"]), 3) for d in details],
        "lockstep_stalled_s": rounded(total("ros_stalled_s"), 2),
        "lockstep_rounds": len(details),
        "lockstep_ros_seconds": round(total("ros_seconds"), 2),
        "lockstep_inprocess_seconds": round(total("inprocess_seconds"), 2),
        "ros_steps": int(total("ros_steps")), "inprocess_steps": int(total("inprocess_steps")),
        "ros_resent_commands": int(status_number(final, "resent", 0)),
        "sim_commands_ignored": int(status_number(sim_final, "commands_ignored", 0)),
        "ros_episodes": int(status_number(final, "episodes", 0)),
        "lockstep_rounds_detail": [{k: rounded(v) for k, v in d.items()} for d in details],
        "lockstep_exit_codes": codes,
        **weights_cost(learner_final[1] if learner_final is not None else None, "lockstep"),
    }
    if ros_utd < 0.95 * options.updates_per_step:
        result["note"] = (
            f"policy_node's learner ({learner}) did {ros_utd:.3f} updates per step of the "
            f"{options.updates_per_step:g} asked"
            + ("" if options.sync_updates else " (sync_updates off: it never slows the lock-step loop)")
            + "; "
            + (f"the in-process loop was run at the same {local_utd:.3f} (like for like)"
               if options.inprocess_updates == "matched" else
               f"the in-process loop did {local_utd:.3f}: NOT like for like"))
    return result, saves


def timed_window(graph: BenchGraph, stack: Stack, start_ns: int,
                 end_ns: int) -> tuple[list[tuple[int, int]], list[int]]:
    """The states the sim published in [start_ns, end_ns] (source timestamps, sorted) and the
    commands published from start_ns to 1 s after end_ns, once late samples are in: a sample
    the middleware lost reaches a reliable reader only when its writer's next heartbeat
    (Fast DDS: every 3 s by default, 0.1 s in the tools' profile: processes.use_fast_discovery)
    asks for a repair, and the samples after it wait for it."""
    graph.spin_for(DRAIN_S)
    stack.check()
    states = sorted(s for s in graph.states if start_ns <= s[0] <= end_ns)
    commands = [c for c in graph.commands if start_ns <= c <= end_ns + 10**9]
    return states, commands


def _write_timing(path: Path, states: list[tuple[int, int]], commands: list[int]) -> None:
    """The raw source timestamps of phase (b), one event a line, for a closer look."""
    events = [(t, "state", stamp) for t, stamp in states] + [(t, "command", "") for t in commands]
    with path.open("w") as out:
        out.write("source_timestamp_ns,event,state_stamp_ns\n")
        for t, kind, stamp in sorted(events):
            out.write(f"{t},{kind},{stamp}\n")


# --- phase (b) ---------------------------------------------------------------------------------------
def _latency_phase(options: BenchRosOptions, learner: str, checkpoint: Path, saved: dict[str, Path],
                   graph: BenchGraph, log_dir: Path, say: Callable[[str], None]) -> dict:
    """Phase (b) with policy_node's learner ``learner``, each node resuming its ``saved`` state
    of phase (a) when there is one."""
    spec = get_task(options.task).spec
    rate_hz = 1.0 / spec.dt
    label = phase_label("latency", learner)
    own = {node: resumable(saved.get(node), log_dir / f"{label}_{node.removesuffix('_node')}.safetensors")
           for node in ("policy_node", "learner_node")}
    resume = own["policy_node" if learner == "local" else "learner_node"]["resume"]   # the learning node's
    policy, learner_values = with_learner(
        learner,
        {**learner_params(options, checkpoint),
         "learning_starts": options.learning_starts if resume else options.batch_size,
         "sync_updates": False,   # real time: the learner never holds a command
         "seed": options.seed + 1, **own["policy_node"], "save_on_shutdown": False, "reset_service": ""},
        **own["learner_node"])
    arguments = stack_arguments(
        options.task,
        sim={"spawn": "ood", "lockstep": False, "rate_hz": rate_hz, "seed": options.seed + 1,
             "diagnostics_period_s": 0.2},
        monitor={"checkpoint": checkpoint, "torch_threads": options.torch_threads,
                 "mc_samples": options.mc_samples},
        policy=policy, learner=learner_values)
    say(f"phase (b), learner {learner}: real-time stack at {rate_hz:g} Hz starting"
        + (" (resuming the learner of phase (a))" if resume else ""))
    graph.forget()   # only this stack's diagnostics count
    stack = phase_stack(label, arguments, graph.domain_id, log_dir, options.pin_learner)
    try:
        wait_for_learning(graph, stack, options.startup_timeout_s)
        graph.spin_for(options.warmup_s)
        graph.watch_timing()
        graph.spin_for(0.5)   # the new subscriptions match; not counted
        sim0 = graph.next_status(SIM_STATUS, stack.check)
        policy0 = graph.next_status(POLICY_STATUS, stack.check)
        say(f"phase (b), learner {learner}: measuring {options.seconds:g} s")
        wall = time.monotonic()
        graph.spin_for(options.seconds)
        sim1 = graph.next_status(SIM_STATUS, stack.check)
        policy1 = graph.next_status(POLICY_STATUS, stack.check)
        wall = time.monotonic() - wall
        learner_final = graph.latest(LEARNER_STATUS) if learner_values is not None else None
        states, commands = timed_window(graph, stack, sim0[0], sim1[0])
        late, answers = graph.late_deliveries, dict(graph.answers)
        graph.unwatch_timing()
        _write_timing(log_dir / f"{label}_timing.csv", states, commands)
    finally:
        codes = stack.stop()

    window_s = (sim1[0] - sim0[0]) * 1e-9
    periods = control_periods(states, commands, round(spec.dt * 1e9), answers=answers)
    latencies = periods.pop("latencies_ms")
    window = percentiles(latencies)
    values = policy1[1]
    reported = {k: rounded(status_number(values, f"latency_{k}_ms")) for k in ("p50", "p99", "max")}
    updates = status_number(values, "online_updates") - status_number(policy0[1], "online_updates")
    return {
        "control_latency_p50_ms": window["p50"],
        "control_latency_p99_ms": window["p99"],
        "control_latency_max_ms": window["max"],
        "control_latency_samples": len(latencies),
        "control_latency_definition": "sim publishes state -> policy_node publishes the command that "
                                      "answers it (by its stamp tag; DDS source timestamps), late ones "
                                      "included, measurement window only",
        "control_latency_p99_target_ms": P99_TARGET_MS,
        "policy_reported_latency_p50_ms": reported["p50"],
        "policy_reported_latency_p99_ms": reported["p99"],
        "policy_reported_latency_max_ms": reported["max"],
        "policy_compute_p50_ms": rounded(status_number(values, "compute_p50_ms")),
        "policy_compute_p99_ms": rounded(status_number(values, "compute_p99_ms")),
        "missed_periods": int(periods["missed_periods"]),
        "missed_periods_target": MISSED_TARGET,
        **{k: int(v) for k, v in periods.items() if k != "missed_periods"},
        "bench_late_deliveries": late,
        "latency_seconds": round(window_s, 2),
        "latency_wall_s": round(wall, 2),
        "latency_sim_steps": int(status_number(sim1[1], "steps") - status_number(sim0[1], "steps")),
        "latency_policy_commands": int(status_number(values, "commands") - status_number(policy0[1], "commands")),
        "latency_sim_step_rate_hz": rounded(status_number(sim1[1], "step_rate_hz")),
        "latency_learner_updates": int(updates),
        "latency_learner_updates_per_s": rounded(updates / window_s if window_s > 0 else math.nan),
        "latency_learner_resumed": resume,
        "latency_exit_codes": codes,
        # A learner that failed: control went on, learning did not (its figures are no stack's).
        "latency_learner_error": values.get("last_error", "") or (
            learner_final[1].get("last_error", "") if learner_final is not None else ""),
        **weights_cost(learner_final[1] if learner_final is not None else None, "latency"),
    }


# --- the bench -----------------------------------------------------------------------------------------
def bench_ros(options: BenchRosOptions) -> dict:
    """Both phases (``options.phases``); the JSON-ready result (module docstring)."""
    import torch

    say = options.progress or (lambda message: None)
    if options.seconds <= 0:
        raise ValueError(f"seconds must be > 0, got {options.seconds}")
    if options.inprocess_updates not in ("matched", "setting"):
        raise ValueError(f"inprocess_updates must be matched or setting, got {options.inprocess_updates!r}")
    if options.learner not in LEARNER_PLACES:
        raise ValueError(f"learner must be one of {', '.join(LEARNER_PLACES)}, got {options.learner!r}")
    if options.pin_learner and options.learner != "remote":
        raise ValueError("pin_learner pins learner_node: it needs learner remote")
    get_task(options.task)  # an unknown task fails here, before anything starts
    log_dir = Path(options.log_dir or tempfile.mkdtemp(prefix="sero_bench_ros_")).resolve()
    log_dir.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(options.torch_threads)
    try:
        return _bench(options, log_dir, say)
    finally:
        torch.set_num_threads(threads)


def _bench(options: BenchRosOptions, log_dir: Path, say: Callable[[str], None]) -> dict:
    started = time.monotonic()
    checkpoint, checkpoint_source = bench_checkpoint(options, log_dir, say)
    domain_id, graph = None, None
    result: dict = {"task": options.task, "checkpoint": str(checkpoint), "checkpoint_source": checkpoint_source,
                    "control_rate_hz": round(1.0 / get_task(options.task).spec.dt, 3),
                    "seconds_per_phase": options.seconds, "torch_threads": options.torch_threads,
                    "batch_size": options.batch_size, "learning_starts": options.learning_starts,
                    "mc_samples": options.mc_samples, "pin_learner": options.pin_learner,
                    "cpu_count": os.cpu_count(), "load_average_1m": round(os.getloadavg()[0], 2)}
    # The run's placement first, then (remote) the local stack beside it, phase by phase, so
    # that the two of a phase run minutes apart at most.
    placements = dict.fromkeys((options.learner, "local"))
    by_placement: dict[str, dict] = {learner: {"learner": learner} for learner in placements}
    saves: dict[str, dict[str, Path]] = {learner: {} for learner in placements}
    try:
        use_fast_discovery(log_dir)
        domain_id, graph = quiet_domain(options.domain_id)
        result["ros_domain_id"] = domain_id
        if "lockstep" in options.phases:
            for learner in placements:
                lockstep, saves[learner] = _lockstep_phase(options, learner, checkpoint, graph, log_dir, say)
                by_placement[learner].update(lockstep)
        if "latency" in options.phases:
            for learner in placements:
                by_placement[learner].update(
                    _latency_phase(options, learner, checkpoint, saves[learner], graph, log_dir, say))
    finally:
        if graph is not None:
            graph.close()
    for figures in by_placement.values():
        figures["targets_met"] = targets_met(figures)
    result.update(by_placement[options.learner])
    if options.learner != "local":
        result[LOCAL_KEY] = by_placement["local"]
    result["wall_s"] = round(time.monotonic() - started, 1)
    result["log_dir"] = str(log_dir)
    return result


def targets_met(figures: dict) -> dict[str, bool]:
    """Each target against the figures of one placement (reported, never asserted)."""
    met = {}
    if "ratio" in figures:
        met["ratio"] = figures["ratio"] >= figures["ratio_target"]
    if "control_latency_p99_ms" in figures:
        p99 = figures["control_latency_p99_ms"]
        met["control_latency_p99"] = p99 is not None and p99 <= P99_TARGET_MS
        met["missed_periods"] = figures["missed_periods"] <= MISSED_TARGET
        met["learning_ran"] = not figures["latency_learner_error"] and figures["latency_learner_updates"] > 0
        met["nodes_exited_cleanly"] = all(code == 0 for code in figures["latency_exit_codes"].values())
    return met


def run_cli(args) -> int:
    """``sero bench ros`` (arguments from sero_ros.cli)."""
    def say(message: str) -> None:
        print(f"sero bench ros: {message}", file=sys.stderr, flush=True)

    options = BenchRosOptions(task=args.task, checkpoint=args.checkpoint, seconds=args.seconds,
                              torch_threads=args.threads or 1, updates_per_step=args.updates_per_step,
                              inprocess_updates=args.inprocess_updates, sync_updates=not args.no_sync_updates,
                              phases=("lockstep", "latency") if args.phase == "both" else (args.phase,),
                              learner=args.learner, pin_learner=args.pin_learner,
                              log_dir=args.log_dir, domain_id=args.domain_id, progress=say)
    try:
        result = bench_ros(options)
    except BENCH_ERRORS as error:
        print(f"sero bench ros: error: {error}", file=sys.stderr)
        return 1
    print_result(result, args.json)
    return 0


def print_result(result: dict, as_json: bool) -> None:
    """A bench's result on stdout: one JSON line, or a key: value table (without the
    per-round ``*_detail`` lists; the local stack's figures of a remote run as ``local.<key>``)."""
    if as_json:
        print(json.dumps(result))
        return
    rows = {key: value for key, value in result.items() if key != LOCAL_KEY}
    rows.update({f"{LOCAL_KEY}.{key}": value for key, value in result.get(LOCAL_KEY, {}).items()})
    width = max(len(key) for key in rows)
    for key, value in rows.items():
        if not key.endswith("_detail"):
            print(f"{key:>{width}}: {value}")
