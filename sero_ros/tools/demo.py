"""``sero demo``: the whole stack on the shipped defaults, as three ROS processes.

sim_bridge_node serves the robot, ood_monitor_node publishes d^u, policy_node controls it.
The short demo (the default) runs the task a few seconds, flips the robot (/sim/push_ood)
and shows the policy noticing it and retraining, for ``duration_s``. ``--until-recovered``
is the long one: it measures the robot's Normal return on a first whole episode, flips it,
and runs until the policy has switched to retraining by itself, got the robot up, gone back
to task mode by itself and scored at least ``RECOVERED_FRACTION`` (90 %) of that return on a
whole task-mode episode (or ``max_steps`` after the flip); policy_node's ``task_return_floor``, set to that share,
sends it back to retraining after a whole task-mode episode below it. Its run directory then holds the node's per-episode CSV,
a PNG of it, the retrained checkpoint, a GIF of the moment the robot got up and
``summary.json``. Either way every node is stopped with SIGINT at the end (the policy saves
what it learned) and the demo says where everything is.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from sero_ros.core.checkpoint import read_header
from sero_ros.core.methods import RECOVERED_FRACTION
from sero_ros.runtime.episode_log import EpisodeRecord, read_episode_log
from sero_ros.resources import checkpoint_or_shipped, params_file, shown_path
from sero_ros.stop_signals import after_hangup, stop_signals
from sero_ros.tasks import EPISODE_STEPS, get_task
from sero_ros.tools.graph import GraphProbe, parameter_service
from sero_ros.tools.processes import DEMO_DOMAIN_IDS, Stack, domain_from_environment

STARTUP_TIMEOUT_S = 60.0
GIF_BEFORE_S, GIF_AFTER_S = 3.0, 4.0
"""The recovery GIF: robot time before and after the first in-distribution state of the
episode that went back to task mode."""
GIF_FRAME_S = 0.05
KEEP_STATES_S = 180.0
"""``until_recovered`` keeps this much robot time of states, to render the robot getting up
(the switch back to task, when they are read, can come a minute or more after it got up)."""
RECENT_QUEUE_DEPTH = 2000
SNAPSHOT_DELAY_S = 1.0
"""Wall time from the mode message of a switch to task to the snapshot of the recent states:
the mode comes on a topic of its own, and states published before the switch may still wait
in the demo's queue (a lock-step simulator runs hundreds of states a second)."""


INTERRUPTED = 130
"""Exit status of a demo stopped (Ctrl-C, SIGTERM, SIGHUP) before it had run its course: the short
demo before ``duration_s``, ``until_recovered`` before the flip (after it, the summary of what was
reached is the run's result: 0)."""


class DemoError(Exception):
    """A demo that cannot start; the message says why."""


_STOP = threading.Event()
"""Set by a stop signal (``stop_signals``). The demo's own loops turn it into KeyboardInterrupt between two
callbacks: raised inside rclpy's C++ code, a KeyboardInterrupt comes out as another error."""


@dataclass
class DemoOptions:
    task: str = "half_cheetah"
    checkpoint: Path | None = None
    duration_s: float = 90.0
    push_after_s: float | None = 8.0
    """Seconds of normal running before the robot is flipped (None: never)."""
    retraining: bool = True
    """False: the policy only acts (e.g. to watch a retrained checkpoint run)."""
    out_dir: Path | None = None
    domain_id: int | None = None
    until_recovered: bool = False
    max_steps: int = 1_000_000
    """``until_recovered``: control steps after the flip before it gives up."""
    random_steps: int = 10_000
    """``until_recovered``: retraining's random-action warm-up (the study's start in simulation)."""
    updates_per_step: float = 1.0
    min_retraining_steps: int = 0
    """``until_recovered``: policy_node's ``min_retraining_steps`` (retraining lasts at least this long)."""
    real_time: bool = False
    """``until_recovered``: the simulator at the robot's rate (``lockstep: false``) instead of lock-step."""
    seed: int = 0
    criterion: str | None = None
    """``until_recovered``: policy_node's criterion, own (d^u < epsilon) or explicit (the task's
    predicate); None: the params file's (own as shipped)."""
    learner: str = "local"
    """Where policy_node's learner runs: local (its thread) or remote (a learner_node process
    beside the stack, saving to ``learner.safetensors`` in the run directory)."""
    json: bool = False
    """``until_recovered``: print the summary as JSON (the last line of the output)."""
    resume: bool = False
    """``until_recovered``: continue the cut-off run in ``out_dir`` (``previous_run``)."""


class _Status(GraphProbe):
    """The demo's view of the graph: latest mode, d^u, the policy's diagnostics and (to
    render the recovery) the robot's recent states."""

    def __init__(self, domain_id: int, task_name: str, keep_s: float = 0.0):
        super().__init__(domain_id, "sero_demo")
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rcl_interfaces.srv import SetParameters
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from std_srvs.srv import Trigger

        from sero_ros.nodes.ros_conversions import (DIAGNOSTICS_TOPIC, JOINT_STATES_TOPIC, LATCHED_QOS,
                                                     MODE_TOPIC, ODOM_TOPIC, PUSH_OOD_SERVICE)

        self.mode = "?"
        self.policy: dict[str, str] = {}
        self.switches: list[tuple[float, str]] = []
        self.node.create_subscription(String, MODE_TOPIC, self._on_mode, LATCHED_QOS)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, 10)
        # Made now: the flip and the floor must come at the start of an episode, not once found.
        self.client(Trigger, PUSH_OOD_SERVICE)
        self.client(SetParameters, parameter_service("policy_node"))
        # The raw messages of the robot's states over the last keep_s of robot time, decoded only
        # to render: a lock-step simulator publishes hundreds a second, more than a busy
        # machine leaves the demo time to decode. A snapshot of them shortly after each
        # switch to task (once the states queued before it are in).
        self._spec = get_task(task_name).spec
        self._types = {"joint_states": JointState, "odom": Odometry}
        self.recent: deque[tuple[str, bytes]] = deque(maxlen=max(1, round(keep_s / self._spec.dt)) * 2)
        self._at_task_switch: list[tuple[str, bytes]] = []
        self._snapshot_due: float | None = None
        if keep_s > 0:
            deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=RECENT_QUEUE_DEPTH,
                              reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
            self.node.create_subscription(JointState, JOINT_STATES_TOPIC,
                                          lambda raw: self.recent.append(("joint_states", raw)), deep, raw=True)
            if self._spec.floating_base:
                self.node.create_subscription(Odometry, ODOM_TOPIC,
                                              lambda raw: self.recent.append(("odom", raw)), deep, raw=True)

    def _on_mode(self, msg) -> None:
        if msg.data != self.mode:
            self.switches.append((time.monotonic(), msg.data))
            if msg.data == "task" and self.mode == "retraining":
                self._snapshot_due = time.monotonic() + SNAPSHOT_DELAY_S
        self.mode = msg.data

    def up(self, remote: bool) -> bool:
        """policy_node acts (its first mode message comes on activation) and, with a remote
        learner, has taken learner_node's first weights."""
        return self.mode != "?" and (not remote or int(self.policy.get("weights_taken", "0")) > 0)

    @property
    def uncertainty(self) -> float:
        """policy_node's latest d^u, from its diagnostics: a subscription to every d^u would
        double the demo's callbacks, and a lock-step simulator runs hundreds of states a second."""
        return float(self.policy.get("uncertainty_distance", "nan"))

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if "policy" in status.name:
                self.policy = {kv.key: kv.value for kv in status.values}

    def newest_stamp_s(self) -> float:
        """The stamp of the newest state received (NaN before the first)."""
        from rclpy.serialization import deserialize_message

        from sero_ros.nodes.ros_conversions import stamp_nanoseconds

        for kind, raw in reversed(self.recent):
            if kind == "joint_states":
                return stamp_nanoseconds(deserialize_message(raw, self._types[kind]).header.stamp) * 1e-9
        return math.nan

    def decoded(self, messages: list[tuple[str, bytes]]) -> list[tuple[float, object, object]]:
        """(stamp s, qpos, qvel) of the states in ``messages``, republications left out."""
        from rclpy.serialization import deserialize_message

        from sero_ros.nodes.node_support import StateAssembler

        assembler, states = StateAssembler(self._spec), []
        for kind, raw in messages:
            msg = deserialize_message(raw, self._types[kind])
            try:
                state = assembler.on_joint_state(msg) if kind == "joint_states" else assembler.on_odom(msg)
            except ValueError:
                continue   # the policy reports malformed states; the GIF just misses one
            if state is not None and (not states or state.stamp_ns * 1e-9 > states[-1][0]):
                states.append((state.stamp_ns * 1e-9, state.qpos, state.qvel))
        return states

    def spin_once(self, timeout_s: float) -> None:
        super().spin_once(timeout_s)
        if self._snapshot_due is not None and time.monotonic() >= self._snapshot_due:
            self._take_snapshot()
        if _STOP.is_set():
            raise KeyboardInterrupt

    def states_at_task_switch(self) -> list[tuple[float, object, object]]:
        """The recent states as they were shortly after the last switch back to task."""
        self._take_snapshot()
        return self.decoded(self._at_task_switch)

    def _take_snapshot(self) -> None:
        if self._snapshot_due is not None:
            self._at_task_switch, self._snapshot_due = list(self.recent), None

    def push_ood(self, timeout_s: float = 30.0) -> str:
        """/sim/push_ood's reply, or why there is none."""
        from std_srvs.srv import Trigger

        from sero_ros.nodes.ros_conversions import PUSH_OOD_SERVICE

        try:
            return self.call(Trigger, PUSH_OOD_SERVICE, timeout=timeout_s).message
        except TimeoutError as error:
            return str(error)

    def line(self, elapsed: float) -> str:
        p = self.policy
        return (f"t={elapsed:5.1f}s  mode={self.mode:<10} d^u={self.uncertainty:5.3f}  "
                f"episode_return={float(p.get('episode_return', 'nan')):8.1f}  "
                f"updates={p.get('updates', '?'):>6}  updates/s={float(p.get('updates_per_s', 'nan')):6.1f}  "
                f"buffer={p.get('buffer_size', '?')}")


def _domain_id(options: DemoOptions) -> int:
    """``options.domain_id``, else the user's ROS_DOMAIN_ID (as every ROS tool), else one of
    the demo's own."""
    if options.domain_id is not None:
        return options.domain_id
    try:
        return domain_from_environment(default=DEMO_DOMAIN_IDS[os.getpid() % len(DEMO_DOMAIN_IDS)])
    except ValueError as error:
        raise DemoError(str(error)) from None


# --- recovery, measured from the policy's episode log ------------------------------------
@dataclass
class Push:
    stamp_s: float
    """Stamp of the pushed state (robot time)."""
    wall_time: float


def parse_push_reply(message: str) -> float:
    """The pushed state's stamp from /sim/push_ood's reply ("... at sim time X s")."""
    found = re.search(r"at sim time ([0-9.]+) s", message)
    if found is None:
        raise DemoError(f"/sim/push_ood did not push: {message}")
    return float(found.group(1))


@dataclass
class Recovery:
    """What the episodes after a push show. Steps count control steps after the pushed state;
    wall seconds count from the push's reply. None: not (yet) reached."""
    normal_return: float
    recovered: bool = False
    steps_to_detect: int | None = None
    steps_to_in_distribution: int | None = None
    steps_to_task: int | None = None
    wall_s_to_detect: float | None = None
    wall_s_to_in_distribution: float | None = None
    wall_s_to_task: float | None = None
    final_task_return: float | None = None
    """The return of the last whole task-mode episode after a switch back to task (kept or not)."""
    steps_to_recovered: int | None = None
    """The end of the whole task-mode episode that recovered."""
    push_total_steps: int | None = None
    """The policy's ``total_steps`` at the pushed state."""
    steps_since_push: int = 0
    switches_to_retraining: int = 0
    switch_backs_not_kept: int = 0
    """Switches back to task mode after which the robot left distribution again before its
    episode ended, unnoticed by the decision rule; in logs from before ``left_distribution_step``,
    every switch before its episode's last step (they cannot show it was kept)."""
    retraining_steps: int = 0
    """Control steps in retraining mode (every transition the learner could learn from)."""
    updates: int = 0
    """The learner's updates at the last episode (its learning rate per step: updates /
    retraining_steps; ``updates_per_step`` is at most that setting)."""
    getting_up: EpisodeRecord | None = field(default=None, repr=False)
    """The last retraining episode whose robot got up and went back to task mode (for the GIF)."""


def measure_recovery(records: list[EpisodeRecord], push: Push, dt: float, normal_return: float,
                     episode_steps: int = EPISODE_STEPS) -> Recovery:
    """Recovery milestones from the episode log (``runtime.episode_log``) of a run pushed at ``push``.

    Every step and every reset or push advances the simulator's clock by one ``dt``, so within
    the pushed episode the steps after the push are (stamp - push stamp) / dt; later ones are
    counted by the log's ``total_steps``. The milestones are the first after the push: the
    switch to retraining, the first in-distribution state of a retraining episode, the switch
    back to task mode. Recovered: after a switch back that was kept (the robot stayed in
    distribution to that episode's end), a whole task-mode episode of full length that stayed
    in distribution, at ``RECOVERED_FRACTION`` of ``normal_return`` or more
    (``steps_to_recovered``: its end). In simulation a task-mode episode starts at the Normal
    spawn, so the kept switch is what shows the robot up and running from where it fell.
    """
    result = Recovery(normal_return=normal_return)
    after = [r for r in records if r.stamp_s >= push.stamp_s - dt / 2]
    if not after:
        return result
    pushed = after[0]
    push_total = result.push_total_steps = pushed.total_steps - round((pushed.stamp_s - push.stamp_s) / dt)
    since = lambda total: total - push_total  # noqa: E731
    result.steps_since_push = since(after[-1].total_steps)
    result.updates = after[-1].updates
    result.retraining_steps = sum(r.switch_to_task_step if r.switch_to_task_step >= 0 else r.steps
                                  for r in after if r.start_mode == "retraining")
    back_in_task = kept = False   # kept: the last switch back was kept (the robot stayed in)
    for previous, record in zip([None, *after], after):
        if (previous is not None and previous.end_mode == "task" and previous.end != "switched"
                and record.start_mode == "retraining"):
            # A switch at an episode's end (task_return_floor): it logs no 'switched' row.
            result.switches_to_retraining += 1
            back_in_task = False
        if record.start_mode == "retraining" and result.steps_to_in_distribution is None:
            first_in = record.first_in_distribution_total_steps
            if first_in is not None:
                result.steps_to_in_distribution = since(first_in)
                result.wall_s_to_in_distribution = record.first_in_distribution_wall_time - push.wall_time
        if record.switch_to_task_step >= 0:
            back_in_task, kept = True, record.stayed_in_after_switch is True
            result.switch_backs_not_kept += not kept
            result.getting_up = record
            if result.steps_to_task is None:
                result.steps_to_task = since(record.total_steps - record.steps + record.switch_to_task_step)
                result.wall_s_to_task = record.switch_to_task_wall_time - push.wall_time
        if record.end == "switched":
            result.switches_to_retraining += 1
            if result.steps_to_detect is None:
                result.steps_to_detect = since(record.total_steps)
                result.wall_s_to_detect = record.wall_time - push.wall_time
            back_in_task = False
        elif back_in_task and record.whole_task_mode and record.steps >= episode_steps:
            result.final_task_return = record.episode_return
            stayed_in = record.left_distribution_step is None or record.left_distribution_step < 0
            if kept and stayed_in and record.episode_return >= RECOVERED_FRACTION * normal_return:
                result.recovered = True
                result.steps_to_recovered = since(record.total_steps)
                break
    return result


@dataclass(frozen=True)
class Resume:
    """Where a cut-off run was continued (``sero demo --until-recovered --resume``)."""
    at_row: int
    """Rows of the episode log written before it."""
    gap_s: float
    """Wall time from the last of those rows to the continued run's start: not the run's time."""


def stitched(records: list[EpisodeRecord], resumes: list[Resume], dt: float) -> list[EpisodeRecord]:
    """The episode log of a run continued at ``resumes``, as one run. A continued policy node
    counts its control steps from 0 again and its simulator its stamps, so from each resume on
    both go on from the row before it (the first episode starting one ``dt`` after the last),
    and the wall times leave out the gap."""
    starts = {resume.at_row: resume for resume in resumes}
    out: list[EpisodeRecord] = []
    step_offset, stamp_offset, wall_offset = 0, 0.0, 0.0
    for row, record in enumerate(records):
        if row in starts and out:
            before = out[-1]
            step_offset = before.total_steps - (record.total_steps - record.steps)
            stamp_offset = before.stamp_s + dt - (record.stamp_s - record.steps * dt)
            wall_offset -= starts[row].gap_s
        if not (step_offset or stamp_offset or wall_offset):
            out.append(record)   # the run's first part, as it was logged
            continue
        out.append(replace(record, total_steps=record.total_steps + step_offset,
                           stamp_s=record.stamp_s + stamp_offset, wall_time=record.wall_time + wall_offset,
                           first_in_distribution_wall_time=record.first_in_distribution_wall_time + wall_offset,
                           switch_to_task_wall_time=record.switch_to_task_wall_time + wall_offset))
    return out


RESUME_MUST_MATCH = ("random_steps", "min_retraining_steps", "updates_per_step", "seed", "lockstep", "learner",
                     "in_distribution_exit_s", "criterion")
"""A continued run is the same run: these settings of its summary must be the command's, and
so must its trained policy (``_same_trained_policy``)."""
RECORDED_LATER = {"learner": "local", "criterion": "own"}
"""What a run from before a setting was recorded in its summary ran with."""


RUN_FILES = ("episodes.csv", "summary.json", "policy.safetensors", "learner.safetensors")
"""What a demo leaves in its run directory that another run there would overwrite (the
learner's saves, an --until-recovered run's log and summary)."""


def refuse_a_run_there(out_dir: Path) -> None:
    """DemoError when ``out_dir`` holds a run (``RUN_FILES``) that a new one would overwrite."""
    held = [name for name in RUN_FILES if (out_dir / name).exists()]
    if held:
        advice = (start_over_advice(out_dir) if "episodes.csv" in held   # an --until-recovered run's
                  else "choose another --out, or remove those files to start again there")
        raise DemoError(f"{out_dir} already holds a run ({', '.join(held)}), which a new one would overwrite: "
                        f"{advice}")


def start_over_advice(out_dir: Path) -> str:
    """What to do with an --out that holds a run, when the command starts one."""
    try:
        previous_run_state(out_dir)
    except DemoError as error:
        return (f"it cannot be continued ({error}); choose another --out, or remove its files to start "
                "again there")
    return "choose another --out, or continue it with --resume"


def previous_run_state(out_dir: Path) -> dict:
    """The summary of a run in ``out_dir`` that could be continued; DemoError saying why not."""
    path = out_dir / "summary.json"
    if not path.is_file():
        raise DemoError(f"{path} does not exist: it stopped before the flip or before its summary")
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise DemoError(f"cannot read {path}: {error}") from None
    if summary.get("push_stamp_s") is None or summary.get("push_wall_time") is None:
        raise DemoError(f"the run in {out_dir} stopped before the flip")
    if not (out_dir / "policy.safetensors").is_file():
        raise DemoError(f"{out_dir / 'policy.safetensors'} does not exist: the policy's learning was not saved "
                        "(stopped in the random phase, before any update?)")
    return summary


def previous_run(out_dir: Path, settings: dict, max_steps: int, task: str) -> dict:
    """The summary of the cut-off run in ``out_dir`` to continue, checked against the
    ``settings`` of this command (``_run_settings``): only ``max_steps`` may differ."""
    if not (out_dir / "episodes.csv").is_file():
        raise DemoError(f"--resume: {out_dir} holds no run (episodes.csv) to continue: leave out --resume to start one")
    try:
        summary = previous_run_state(out_dir)
    except DemoError as error:
        raise DemoError(f"--resume: nothing to continue: {error}; choose another --out, or remove its files to "
                        "start again there") from None
    if summary.get("task") != task:
        raise DemoError(f"--resume: {out_dir} holds a run of {summary.get('task')!r}, not {task!r}")
    if summary.get("recovered") and _recovered_by_todays_criterion(out_dir, summary, task):
        raise DemoError(f"--resume: the run in {out_dir} recovered at {summary.get('steps_to_recovered')} steps "
                        "after the flip: nothing to continue")
    theirs = summary.get("settings", {})
    for key in RESUME_MUST_MATCH:
        value = theirs.get(key, RECORDED_LATER.get(key))
        if value != settings[key]:
            raise DemoError(f"--resume: the run in {out_dir} has {key} {value!r}, this command {settings[key]!r}: "
                            "continue it with the command that started it")
    if not _same_trained_policy(theirs, settings):
        raise DemoError(f"--resume: the run in {out_dir} started from another trained policy "
                        f"({theirs.get('checkpoint')!r}, {theirs.get('training_steps')} training steps) than this "
                        f"command's {settings['checkpoint']!r} ({settings['training_steps']} training steps): give "
                        "--checkpoint the policy the run started from")
    if summary["steps_since_push"] >= max_steps:
        raise DemoError(f"--resume: the run in {out_dir} is at {summary['steps_since_push']} steps after the flip, "
                        f"--max-steps is {max_steps}: give a larger --max-steps")
    return summary


def _recovered_by_todays_criterion(out_dir: Path, summary: dict, task: str) -> bool:
    """A run that stopped as recovered, measured again from its log: a stricter criterion
    than its code's (a kept switch back) may say it is not, and then it can go on."""
    dt = get_task(task).spec.dt
    records = stitched(read_episode_log(out_dir / "episodes.csv"), [Resume(**r) for r in summary.get("resumes", [])],
                       dt)
    push = Push(summary["push_stamp_s"], summary["push_wall_time"])
    return measure_recovery(records, push, dt, summary["normal_return"]).recovered


def _same_trained_policy(theirs: dict, settings: dict) -> bool:
    """The run's trained policy is the command's: the same file contents (it may have moved;
    a shipped checkpoint replaced by a newer one keeps its path), or, for runs from before
    the hash was recorded, the same path and training steps."""
    if "checkpoint_sha256" in theirs:
        return theirs["checkpoint_sha256"] == settings["checkpoint_sha256"]
    return (theirs.get("checkpoint") is not None
            and Path(theirs["checkpoint"]).resolve() == Path(settings["checkpoint"]).resolve()
            and theirs.get("training_steps") == settings["training_steps"])


def continued_seed(seed: int, steps_since_push: int) -> int:
    """The nodes' seed in a continued run: from the run's seed and where it stood, so the
    continuation does not replay the random draws it started with."""
    return (seed + steps_since_push) % 2**31


def summary_dict(recovery: Recovery, task: str, wall_s: float, settings: dict) -> dict:
    keys = ("recovered", "steps_to_detect", "steps_to_in_distribution", "steps_to_task", "steps_to_recovered",
            "final_task_return",
            "normal_return", "wall_s_to_detect", "wall_s_to_in_distribution", "wall_s_to_task",
            "steps_since_push", "switches_to_retraining", "switch_backs_not_kept", "retraining_steps", "updates")
    summary = {"task": task, **{key: getattr(recovery, key) for key in keys}, "wall_s": round(wall_s, 1)}
    for key, value in summary.items():
        if isinstance(value, float):
            summary[key] = round(value, 3)
    return {**summary, "settings": settings}


def summary_lines(summary: dict) -> list[str]:
    def at(what: str, key: str) -> str:
        steps, wall = summary[f"steps_to_{key}"], summary[f"wall_s_to_{key}"]
        return f"  {what:<32} " + ("not reached" if steps is None else f"{steps:>8} steps, {wall:8.1f} s")
    final = summary["final_task_return"]
    return [
        f"sero demo: {'RECOVERED' if summary['recovered'] else 'not recovered'} "
        f"({summary['steps_since_push']} steps after the flip, {summary['wall_s']:.0f} s in all)",
        at("detected (switch to retraining)", "detect"),
        at("first in-distribution state", "in_distribution"),
        at("back in task mode by itself", "task"),
        f"  {f'recovered ({RECOVERED_FRACTION:.0%} episode ends)':<32} " + (
            "not reached" if summary["steps_to_recovered"] is None else f"{summary['steps_to_recovered']:>8} steps"),
        f"  {'last whole task-mode episode':<32} "
        + ("none" if final is None else f"return {final:.1f} of the Normal {summary['normal_return']:.1f} "
                                        f"({final / summary['normal_return']:.0%})"),
        f"  {'switches back not kept (fell)':<32} {summary['switch_backs_not_kept']:>8}",
    ]


def plot_episodes(records: list[EpisodeRecord], recovery: Recovery, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7.6, 3.4), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    for mode, colour in (("task", "tab:blue"), ("retraining", "tab:orange")):
        chosen = [r for r in records if r.start_mode == mode and r.end != "stopped"]   # a cut one: no return
        axes.plot([r.total_steps for r in chosen], [r.episode_return for r in chosen], "o", ms=3,
                  color=colour, label=f"episode started in {mode} mode")
    axes.axhline(RECOVERED_FRACTION * recovery.normal_return, color="grey", ls="--", lw=1,
                 label=f"{RECOVERED_FRACTION:.0%} of the Normal return")
    push_total = recovery.push_total_steps
    if push_total is not None:
        axes.axvline(push_total, color="tab:red", lw=1, label="flip")
        if recovery.steps_to_task is not None:
            axes.axvline(push_total + recovery.steps_to_task, color="tab:green", lw=1, label="back in task mode")
    axes.set_xlabel("control steps")
    axes.set_ylabel("episode return (r^e, OOD states 0)")
    axes.legend(fontsize=7, loc="best")
    figure.savefig(out, dpi=110)


def render_states(task_name: str, states: list[tuple[float, object, object]], out: Path) -> int:
    """A GIF of recorded robot states (qpos, qvel) set into the task's MuJoCo model, one frame
    per ``GIF_FRAME_S`` of robot time; returns the frame count."""
    import imageio.v2 as imageio
    import numpy as np

    from sim_bridge.simulation import Simulation

    sim = Simulation(get_task(task_name).spec)
    frames, next_s = [], -math.inf
    for stamp_s, qpos, qvel in states:
        if stamp_s + 1e-9 < next_s:
            continue
        sim.reset(np.asarray(qpos), np.asarray(qvel))
        frames.append(np.asarray(sim.render()))
        next_s = stamp_s + GIF_FRAME_S
    sim.close()
    if frames:
        imageio.mimsave(out, frames, duration=GIF_FRAME_S, loop=0)
    return len(frames)


def _getting_up_states(status: _Status, record: EpisodeRecord, dt: float) -> list[tuple[float, object, object]]:
    """The states recorded around the first in-distribution state of ``record`` (else the last
    ones before the switch back to task)."""
    kept = status.states_at_task_switch()
    start_s = record.stamp_s - record.steps * dt   # no reset inside an episode: one dt a step
    up_s = start_s + record.first_in_distribution_step * dt
    begin = max(start_s, up_s - GIF_BEFORE_S)
    around = [s for s in kept if begin - dt / 2 <= s[0] <= up_s + GIF_AFTER_S]
    if not kept or (around and around[0][0] <= begin + dt / 2):
        return around
    # The moment fell (partly) out of the states kept: the last seconds before the switch instead.
    return [s for s in kept if s[0] >= kept[-1][0] - GIF_BEFORE_S - GIF_AFTER_S]


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


# --- the demo ----------------------------------------------------------------------------
def run_demo(options: DemoOptions) -> int:
    from sero_ros.nodes.parameters import node_arguments, with_learner

    checkpoint = checkpoint_or_shipped(options.checkpoint, options.task).resolve()
    # Fails early, with the reason, on a bad checkpoint or one of another task (else the policy
    # node refuses it, and the demo waits for it).
    header = read_header(checkpoint, options.task)
    params = params_file(options.task)
    if not params.is_file():
        raise FileNotFoundError(f"parameter file not found: {params}")
    domain_id = _domain_id(options)
    name = "recovery" if options.until_recovered else "demo"
    out_dir = (options.out_dir or Path("runs") / f"{name}-{options.task}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    # Checked before the directory is made: a refused command leaves nothing behind.
    cut_off_run = None
    if options.until_recovered and options.resume:
        cut_off_run = previous_run(out_dir, _run_settings(options, checkpoint), options.max_steps, options.task)
    else:
        refuse_a_run_there(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    saved_policy = out_dir / "policy.safetensors"
    say = _say_to(sys.stderr if options.json else sys.stdout)
    say(f"sero demo: {options.task}, checkpoint {checkpoint} ({header.training_steps} training steps), "
        f"ROS_DOMAIN_ID={domain_id}, logs in {out_dir}")
    policy = {"checkpoint": checkpoint, "save_path": saved_policy, "retraining_enabled": options.retraining}
    sim = {"spawn": "normal", "lockstep": True}
    if options.until_recovered:
        seed = options.seed
        if cut_off_run is not None:
            # Back where a cut-off run always goes on: a retraining episode from the OOD spawn,
            # the learner and its replay as saved (so no second random phase), the same floor.
            seed = continued_seed(options.seed, cut_off_run["steps_since_push"])
            policy.update(resume=True, initial_mode="retraining",
                          task_return_floor=cut_off_run["settings"]["task_return_floor"])
            sim["spawn"] = "ood"
        policy.update(episode_log=out_dir / "episodes.csv", random_steps=options.random_steps,
                      updates_per_step=options.updates_per_step, seed=seed,
                      min_retraining_steps=options.min_retraining_steps,
                      sync_updates=not options.real_time)
        if options.criterion is not None:
            policy["criterion"] = options.criterion
        sim.update(lockstep=not options.real_time, seed=seed)
    rows_before = read_episode_log(out_dir / "episodes.csv") if cut_off_run is not None else []
    common = ["--params-file", str(params)]
    policy, learner = with_learner(options.learner, policy, save_path=out_dir / "learner.safetensors")
    parameters = {"sim_bridge": sim, "ood_monitor_node": {"checkpoint": checkpoint}, "policy_node": policy}
    if learner is not None:
        parameters["learner_node"] = learner
    arguments = {node: common + node_arguments(node, {"task": options.task, **values})
                 for node, values in parameters.items()}
    status = _Status(domain_id, options.task, keep_s=KEEP_STATES_S if options.until_recovered else 0.0)
    stack: Stack | None = None
    started = time.monotonic()
    # Ctrl-C, SIGTERM and SIGHUP (a closed terminal: the nodes run in sessions of their own and
    # would be left running) stop the nodes; SIGINT explicitly: a shell starts a background job ignoring it.
    _STOP.clear()
    previous = {signum: signal.signal(signum, _interrupt) for signum in stop_signals()}
    try:   # whatever happens from here on, the nodes are stopped (they run in sessions of their own)
        try:
            stack = Stack(arguments, domain_id, out_dir)
            # The clock starts once the policy acts (loading torch and the checkpoint takes a while)
            # and, with a remote learner, once the learner's first weights reached it: a push
            # before then would leave the demo's time to start-up, not to retraining.
            remote = learner is not None
            while not status.up(remote) and time.monotonic() - started < STARTUP_TIMEOUT_S:
                status.spin_for(0.25)
                if stack.crashed():
                    break
            if status.up(remote):
                say(f"sero demo: stack up after {time.monotonic() - started:.1f} s")
            elif crashed := stack.crashed():
                say(f"sero demo: {', '.join(crashed)} stopped while starting; see {out_dir}/<node>.log")
                _stop_and_report(stack, say)
                return 1
            else:
                waited_for, node = (("the policy", "policy_node") if status.mode == "?"
                                    else ("learner_node's weights", "learner_node"))
                say(f"sero demo: {waited_for} did not come up within {STARTUP_TIMEOUT_S:.0f} s; "
                    f"see {out_dir}/{node}.log; going on")
        except KeyboardInterrupt:
            say("\nsero demo: interrupted while starting; stopping the nodes")
            if stack is not None:
                _stop_and_report(stack, say)
            return INTERRUPTED
        if options.until_recovered:
            return _until_recovered(options, status, stack, out_dir, say, checkpoint, cut_off_run, rows_before)
        return _short_demo(options, status, stack, out_dir, say, saved_policy)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if stack is not None:
            stack.stop()
        status.close()


def _interrupt(signum, frame) -> None:
    _STOP.set()
    after_hangup(signum)


def _say_to(stream):
    def say(text: str = "", end: str = "\n") -> None:
        print(text, end=end, file=stream, flush=True)
    return say


def _stop_and_report(stack: Stack, say) -> dict[str, int]:
    codes = stack.stop()
    failed = {name: code for name, code in codes.items() if code != 0}
    say(f"sero demo: nodes stopped ({'all cleanly' if not failed else f'exit codes {failed}'})")
    return failed


def _short_demo(options: DemoOptions, status: _Status, stack: Stack, out_dir: Path, say, saved_policy: Path) -> int:
    interactive = sys.stdout.isatty()
    started = time.monotonic()
    pushed = options.push_after_s is None
    last_print = 0.0
    interrupted = False
    try:
        while (elapsed := time.monotonic() - started) < options.duration_s:
            status.spin_for(0.25)
            if crashed := stack.crashed():
                say(f"\nsero demo: {', '.join(crashed)} stopped unexpectedly; see {out_dir}/<node>.log")
                return 1
            if not pushed and elapsed >= options.push_after_s:
                say(("\n" if interactive else "") + f"sero demo: flipping the robot: {status.push_ood()}")
                pushed = True
            if interactive:
                say("\r" + status.line(elapsed), end="")
            elif elapsed - last_print >= 5.0:
                say(status.line(elapsed))
                last_print = elapsed
        say()
    except KeyboardInterrupt:
        say("\nsero demo: interrupted, stopping the nodes")
        interrupted = True
    failed = _stop_and_report(stack, say)
    for when, mode in status.switches:
        say(f"  mode -> {mode} at t={when - started:.1f}s")
    if status.mode == "retraining":
        # Recovery by retraining takes far longer than the default run (docs/RESULTS.md).
        say(f"sero demo: still retraining after {status.policy.get('buffer_size', '?')} stored transitions; "
            "watch it to the end with --until-recovered, or watch the shipped retrained policy get up "
            "with --recovered (make demo DEMO_ARGS=--recovered)")
    written = saved_policy if saved_policy.exists() else (
        "none" if not options.retraining else "not written (see policy_node.log)")
    say(f"sero demo: logs: {out_dir}; policy checkpoint: {written}")
    return 1 if failed else INTERRUPTED if interrupted else 0


def _run_settings(options: DemoOptions, checkpoint: Path) -> dict:
    """What an ``until_recovered`` run is (its summary's ``settings``)."""
    from sero_ros.nodes.parameters import policy_node_value

    settings = {"checkpoint": shown_path(checkpoint), "checkpoint_sha256": _sha256(checkpoint),
                "training_steps": read_header(checkpoint).training_steps,
                "random_steps": options.random_steps, "min_retraining_steps": options.min_retraining_steps,
                "updates_per_step": options.updates_per_step, "seed": options.seed,
                "lockstep": not options.real_time, "learner": options.learner, "max_steps": options.max_steps,
                "in_distribution_exit_s": policy_node_value(params_file(options.task), "in_distribution_exit_s",
                                                            get_task(options.task).spec),
                "criterion": options.criterion or policy_node_value(params_file(options.task), "criterion",
                                                                    get_task(options.task).spec),
                "cpu": cpu_model()}
    if options.real_time:
        settings["rate_hz"] = round(1.0 / get_task(options.task).spec.dt, 3)
    return settings


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _until_recovered(options: DemoOptions, status: _Status, stack: Stack, out_dir: Path, say,
                     checkpoint: Path, previous: dict | None, before: list[EpisodeRecord]) -> int:
    """``before``: the episode log of the cut-off run ``previous``, read before the nodes
    started (a row the continued nodes log is none of its)."""
    spec = get_task(options.task).spec
    log_path = out_dir / "episodes.csv"
    started = time.monotonic()
    interactive = sys.stdout.isatty() and not options.json
    settings = _run_settings(options, checkpoint)
    push: Push | None = None
    resumes: list[Resume] = []
    wall_before = 0.0
    outcome = "interrupted"
    last_print = 0.0
    flips_again, flipped_after = 0, -1   # flipped_after: total_steps of the episode last flipped after
    if previous is not None:
        # A continued run: the flip and the Normal return are the run's; its wall time goes on.
        push = Push(previous["push_stamp_s"], previous["push_wall_time"])
        normal_return = previous["normal_return"]
        settings = {**previous["settings"], "learner": options.learner, "max_steps": options.max_steps,
                    "checkpoint_sha256": settings["checkpoint_sha256"]}
        resumes = [Resume(**r) for r in previous.get("resumes", [])]
        resumes.append(Resume(at_row=len(before), gap_s=round(time.time() - (before[-1].wall_time if before
                                                                              else push.wall_time), 3)))
        wall_before = previous["wall_s"]
        flips_again = previous.get("flips_again", 0)
        say(f"sero demo: continuing the run in {out_dir} from {previous['steps_since_push']} steps after the flip "
            f"(Normal return {normal_return:.1f}), retraining from the OOD spawn")
    try:
        if previous is None:
            push, normal_return = _flip_after_a_normal_episode(status, stack, out_dir, log_path, spec, settings, say)
        # 3. Until recovered, or max_steps after the flip.
        while True:
            status.spin_for(0.25)
            if crashed := stack.crashed():
                raise _Crash(crashed)
            raw = read_episode_log(log_path)
            records = stitched(raw, resumes, spec.dt)
            recovery = measure_recovery(records, push, spec.dt, normal_return)
            if recovery.recovered:
                outcome = "recovered"
                break
            if recovery.steps_since_push >= options.max_steps:
                outcome = f"max steps ({options.max_steps}) reached"
                break
            this_part = len(records) > (resumes[-1].at_row if resumes else 0)   # a row of the live nodes
            if this_part and records[-1].total_steps > flipped_after and needs_another_flip(
                    records, recovery, settings["task_return_floor"]):
                flipped_after = records[-1].total_steps
                _wait_for_the_next_episode(status, stack, raw[-1], spec)   # the live nodes' own stamps
                reply = status.push_ood()
                try:
                    parse_push_reply(reply)
                    flips_again += 1
                except DemoError:
                    pass   # said below; the next whole task-mode episode tries again
                say(("\n" if interactive else "") + f"sero demo: the robot fell again after its switch back to "
                    f"task mode ({recovery.switch_backs_not_kept} such switches so far); flipping it again: {reply}")
            elapsed = time.monotonic() - started
            live_offset = records[resumes[-1].at_row - 1].total_steps if resumes and resumes[-1].at_row else 0
            line = _recovery_line(elapsed, status, recovery, records, live_offset)
            if interactive:
                say("\r" + line, end="")
            elif elapsed - last_print >= 10.0:
                say(line)
                last_print = elapsed
    except KeyboardInterrupt:
        say("\nsero demo: interrupted, stopping the nodes (the policy saves what it learned)")
    except _Crash as crash:
        say(f"\nsero demo: {', '.join(crash.names)} stopped unexpectedly; see {out_dir}/<node>.log")
        outcome = "crashed"
    if interactive:
        say()
    wall_s = wall_before + time.monotonic() - started
    failed = _stop_and_report(stack, say)
    raw = read_episode_log(log_path)
    if push is None:   # nothing measured yet: no summary
        say(f"sero demo: stopped before the flip ({outcome}); logs: {out_dir}")
        return INTERRUPTED if outcome == "interrupted" and not failed else 1
    records = stitched(raw, resumes, spec.dt)
    recovery = measure_recovery(records, push, spec.dt, normal_return)
    summary = summary_dict(recovery, options.task, wall_s, settings)
    summary.update(outcome=outcome, push_stamp_s=push.stamp_s, push_wall_time=round(push.wall_time, 3),
                   flips_again=flips_again)
    if resumes:
        summary["resumes"] = [asdict(resume) for resume in resumes]
    saved = out_dir / "policy.safetensors"
    # Nothing learned (no update yet): the policy is still the one the demo started from.
    summary["checkpoint"] = shown_path(saved if saved.exists() else checkpoint)
    figures = {"episodes.png": lambda path: plot_episodes(records, recovery, path)}
    # The GIF is rendered from the states this segment of the run kept.
    row = next((i for i, record in enumerate(records) if record is recovery.getting_up), None)
    if row is not None and row >= (resumes[-1].at_row if resumes else 0):
        figures["recovery.gif"] = lambda path: render_states(options.task, _getting_up_states(status, raw[row], spec.dt),
                                                              path)
    written = write_results(out_dir, summary, figures, say)
    for line in summary_lines(summary):
        say(line)
    say(f"sero demo: {outcome}; in {out_dir}: episodes.csv, {', '.join(written)}; policy: {summary['checkpoint']}")
    if options.json:
        print(json.dumps(summary), flush=True)
    if outcome == "crashed" or failed:
        return 1
    return 0 if recovery.recovered or outcome == "interrupted" else 3


def write_results(out_dir: Path, summary: dict, figures: dict, say) -> list[str]:
    """summary.json first, then each figure (file name -> a function that draws it there and
    returns its GIF frames or None), each best effort: a figure that fails (no offscreen GL,
    say) is a warning, and costs neither the summary nor the other figures. ``gif_frames``
    goes into the summary. Returns the names written."""
    path = out_dir / "summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    written = [path.name]
    for name, draw in figures.items():
        try:
            frames = draw(out_dir / name)
        except Exception as error:  # noqa: BLE001 - see above
            say(f"sero demo: warning: {name} not drawn: {type(error).__name__}: {error}")
            continue
        if name.endswith(".gif"):
            if not frames:
                continue
            summary["gif_frames"] = frames
            path.write_text(json.dumps(summary, indent=2) + "\n")
        written.append(name)
    return written


def _flip_after_a_normal_episode(status: _Status, stack: Stack, out_dir: Path, log_path: Path, spec,
                                 settings: dict, say) -> tuple[Push, float]:
    """Steps 1 and 2 of a run: the Normal return of a first whole episode, then the flip at
    the start of the next; the floor goes into ``settings``."""
    # 1. The Normal return: the first whole episode, the trained policy in task mode.
    say("sero demo: a first Normal episode gives the return to recover ...")
    first, announced = None, 0
    while first is None:
        status.spin_for(0.05)
        if crashed := stack.crashed():
            raise _Crash(crashed)
        records = read_episode_log(log_path)
        first = normal_episode(records, out_dir)
        for cut in records[announced:]:
            if cut.end == "dropped":
                say(f"sero demo: episode {cut.episode} was cut after {cut.steps} steps: no valid state for "
                    "policy_node's stale_timeout_s (a stalled simulator or an overloaded machine); "
                    "the next whole one gives the return")
        announced = len(records)
    normal_return = first.episode_return
    _wait_for_the_next_episode(status, stack, first, spec)
    # Upright is not yet back at the task: a whole task-mode episode below this share of the
    # return sends the policy back to retraining (policy_node's task_return_floor).
    floor = RECOVERED_FRACTION * normal_return
    refused = status.set_parameter("policy_node", "task_return_floor", floor)
    if refused is not None:
        raise DemoError(f"could not set policy_node's task_return_floor: {refused}")
    say(f"sero demo: Normal return {normal_return:.1f} (task_return_floor {floor:.1f}); flipping the robot")
    settings["task_return_floor"] = round(floor, 3)
    # 2. The flip, at the start of the second episode.
    asked = time.time()   # the flip comes between the request and its reply
    reply = status.push_ood()
    push = Push(parse_push_reply(reply), asked)
    say(f"sero demo: {reply}")
    return push, normal_return


def normal_episode(records: list[EpisodeRecord], out_dir: Path) -> EpisodeRecord | None:
    """The first whole task-mode episode that ran to the time limit, whose return is the one
    to recover; None while there is none yet. A task-mode episode cut by a stall of the
    states (``dropped``) is passed over; any other end before it stops the demo."""
    for record in records:
        if record.whole_task_mode and record.end == "truncated":
            return record
        if record.whole_task_mode and record.end == "dropped":
            continue
        if record.whole_task_mode and record.end == "terminated":
            raise DemoError(f"the trained policy fell on the Normal task before the robot was flipped "
                            f"(episode {record.episode} terminated after {record.steps} steps in task mode)")
        raise DemoError(f"the policy left task mode before the robot was flipped (episode {record.episode} "
                        f"ended {record.end} after {record.steps} steps): the decision rule fired on "
                        f"normal running; see {out_dir}/policy_node.log")
    return None


def _wait_for_the_next_episode(status: _Status, stack: Stack, record: EpisodeRecord, spec) -> None:
    """Until the episode after ``record`` runs: a flip during the reset would be undone by it."""
    while not status.newest_stamp_s() >= record.stamp_s + 1.5 * spec.dt:
        status.spin_for(0.05)
        if crashed := stack.crashed():
            raise _Crash(crashed)


def needs_another_flip(records: list[EpisodeRecord], recovery: Recovery, floor: float) -> bool:
    """The policy stays in task mode (its last whole task-mode episode reached the floor) but
    the run has not shown a recovery: the robot fell again after its switch back, unnoticed,
    and task-mode episodes start at the Normal spawn, so only another flip tests it again."""
    if recovery.recovered or not records:
        return False
    last = records[-1]
    return (last.whole_task_mode and last.end == "truncated" and last.steps >= EPISODE_STEPS
            and last.episode_return >= floor and recovery.steps_to_task is not None)


class _Crash(Exception):
    def __init__(self, names: list[str]):
        super().__init__(", ".join(names))
        self.names = names


def _recovery_line(elapsed: float, status: _Status, recovery: Recovery, records: list[EpisodeRecord],
                   live_offset: int = 0) -> str:
    """The live status; ``live_offset``: steps of the run before a resume (the node counts from 0)."""
    p = status.policy
    last = records[-1].episode_return if records else math.nan
    steps = recovery.steps_since_push
    if recovery.push_total_steps is not None and "total_steps" in p:   # live, between two episodes' rows
        steps = max(steps, int(p["total_steps"]) + live_offset - recovery.push_total_steps)
    reached = ("back in task" if recovery.steps_to_task is not None else
               "got up" if recovery.steps_to_in_distribution is not None else
               "detected" if recovery.steps_to_detect is not None else "pushed")
    return (f"t={elapsed:6.0f}s  steps after flip={steps:>8}  mode={status.mode:<10} "
            f"d^u={status.uncertainty:5.3f}  last episode return={last:8.1f}  "
            f"updates/s={float(p.get('updates_per_s', 'nan')):6.1f}  ({reached})")
