"""The ROS parameters of the four nodes (policy_node, learner_node, ood_monitor_node,
sim_bridge): one typed table each (name, default, range, choices, run-time or not, description). The nodes declare their descriptors from it
(``node_support.declare_parameters``), the README's parameter tables are checked against it
(test/test_parameters.py), and tools that start nodes check their overrides against it.
A default that depends on the robot is a function of its TaskSpec."""
from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from sero_ros.core.detection import DetectionSettings
from sero_ros.core.methods import BATCH_SIZE, CRITERIA, DIVERGENCES, MC_SAMPLES, MC_SAMPLES_MAX
from sero_ros.nodes.ros_conversions import RESET_SERVICE, SIM_NODE
from sero_ros.resources import LEARNER_PLACES
from sero_ros.runtime.recovery import MODES, TASK_MODE
from sero_ros.tasks import EPISODE_STEPS, TASK_NAMES, VARIANTS, TaskSpec

if TYPE_CHECKING:
    from rclpy.parameter import Parameter

Value = bool | int | float | str | tuple[str, ...]

SAVE_EVERY_UPDATES = 10_000
"""Default of ``save_every_updates``. Measured on this project's 2-core machine: one update
(batch 256) 15-17 ms, one save with a full 1e6 buffer 0.5-1.5 s (HalfCheetah, 183 MB) and
0.7-2.2 s (Ant, 272 MB); every 10 000 updates (2.5-3 min of learning) that is about 1 % of
the learner's time, and a crash loses at most those minutes."""


@dataclass(frozen=True)
class ParameterSpec:
    """One row of a node's parameter table."""

    name: str
    default: Value | Callable[[TaskSpec], Value]
    """The value, or a function of the robot's TaskSpec giving it (``default_for``)."""
    description: str
    """The descriptor's description (and the README's)."""
    run_time: bool = False
    """Changeable with ``ros2 param set`` (else read-only after start)."""
    value_range: tuple[float, float] | None = None
    """Inclusive (low, high) of a number, which rclpy enforces; None: any."""
    choices: tuple[str, ...] = ()
    """The values a string may take (checked by ``check_choice``); (): any."""

    def default_for(self, spec: TaskSpec) -> Value:
        """The default for the robot of ``spec``."""
        return self.default(spec) if callable(self.default) else self.default


def by_name(parameters: tuple[ParameterSpec, ...]) -> dict[str, ParameterSpec]:
    """A table by parameter name."""
    return {parameter.name: parameter for parameter in parameters}


def check_choice(parameters: dict[str, ParameterSpec], name: str, value: object) -> str | None:
    """Why ``value`` is not allowed for ``name`` (None: it is, or ``name`` has no choices)."""
    spec = parameters.get(name)
    if spec is not None and spec.choices and value not in spec.choices:
        return f"{name} must be one of {', '.join(spec.choices)}, got {value!r}"
    return None


def refused_choice(parameters: dict[str, ParameterSpec], changes: Iterable[Parameter]) -> str | None:
    """Why one of ``changes`` (rclpy Parameters being set) is not among its choices; None: all are."""
    for change in changes:
        reason = check_choice(parameters, change.name, change.value)
        if reason is not None:
            return reason
    return None


_RULE = DetectionSettings()
TASK = ParameterSpec("task", "half_cheetah", "Robot task", choices=TASK_NAMES)
DETECTION = (
    ParameterSpec("uncertainty_threshold", _RULE.threshold,
                  "Decision rule: the OOD flag (and policy_node's automatic switch to retraining) rises when "
                  "the smoothed d^u is above this for ood_confirm_states states in a row",
                  run_time=True, value_range=(0.0, 1.0)),
    ParameterSpec("ood_confirm_states", _RULE.confirm_states,
                  "Decision rule: states in a row with the smoothed d^u above the threshold before the flag "
                  "rises (d^u of one state is an MC estimate: a spike must not count)",
                  run_time=True, value_range=(1, 10_000)),
    ParameterSpec("ood_smoothing_states", _RULE.smoothing_states,
                  "Decision rule: d^u is averaged over the last this many states (1: not smoothed)",
                  run_time=True, value_range=(1, 10_000)),
    ParameterSpec("hysteresis", _RULE.hysteresis,
                  "Decision rule: the flag falls when the smoothed d^u is below threshold - hysteresis",
                  run_time=True, value_range=(0.0, 0.5)),
)
"""The decision rule's settings (core.detection), the same in both nodes, so that one
params-file section of values fits both."""
DETECTION_FIELDS = {"uncertainty_threshold": "threshold", "ood_confirm_states": "confirm_states",
                    "ood_smoothing_states": "smoothing_states", "hysteresis": "hysteresis"}
"""Parameter name -> DetectionSettings field."""
CHECKPOINT = ParameterSpec("checkpoint", "", "Trained policy (.safetensors with sigma_max); pi_org of d^u "
                                             "('': the shipped checkpoints/<task>.safetensors)")
DIAGNOSTICS_PERIOD = ParameterSpec("diagnostics_period_s", 1.0, "Wall-clock seconds between /diagnostics messages",
                                   value_range=(0.05, 60.0))
TORCH_THREADS = ParameterSpec("torch_threads", 1, "CPU threads of torch", value_range=(1, 64))
AUTOSTART = ParameterSpec("autostart", True, "Managed (lifecycle) node: configure and activate itself at start; "
                                             "false: wait in 'unconfigured' for the lifecycle services")

POLICY_NODE = (
    TASK, CHECKPOINT, *DETECTION,
    ParameterSpec("own_criterion_epsilon", lambda spec: spec.own_criterion_epsilon,
                  "epsilon of the own criterion (criterion: own): in-distribution while d^u < epsilon, in the "
                  "reward and for leaving retraining (the study: 0.4, 0.3 for Ant)",
                  run_time=True, value_range=(0.0, 1.0)),
    ParameterSpec("retraining_enabled", True, "Switch to retraining by itself when the decision rule says OOD",
                  run_time=True),
    ParameterSpec("in_distribution_exit_s", 10.0,
                  "Back to task mode after this many seconds (state stamps) continuously in-distribution by "
                  "the criterion; 0: never by itself", run_time=True, value_range=(0.0, 3600.0)),
    ParameterSpec("min_retraining_steps", 0,
                  "Back to task mode only after at least this many steps since the switch to retraining (time "
                  "to learn: getting up comes sooner than the task); 0: any time", run_time=True,
                  value_range=(0, 100_000_000)),
    ParameterSpec("task_return_floor", 0.0,
                  "A whole task-mode episode (simulator: episodic) that returns less than this switches back to "
                  "retraining: in-distribution but not yet doing the task; 0: off", run_time=True,
                  value_range=(0.0, 1e9)),
    ParameterSpec("aux_coef", lambda spec: spec.aux_coef,
                  "lambda: weight of the auxiliary reward -d^u(s') in OOD states", run_time=True,
                  value_range=(0.0, 100.0)),
    ParameterSpec("upc_coef", lambda spec: spec.upc_coef,
                  "c: weight of uncertainty-aware policy consolidation (0: off)", run_time=True,
                  value_range=(0.0, 100.0)),
    ParameterSpec("criterion", "own",
                  "In-distribution criterion of the reward and of leaving retraining: own (d^u < epsilon, "
                  "SeRO+OC) or explicit (the task's predicate, SeRO)", run_time=True, choices=CRITERIA),
    ParameterSpec("divergence", "sampled",
                  "UPC divergence: sampled (-log pi(a_org|s), the study's code) or kl", choices=DIVERGENCES),
    ParameterSpec("bf16_matmuls", False,
                  "The learner's hidden-layer products in bfloat16 (output layers stay float32)"),
    ParameterSpec("mc_samples", MC_SAMPLES, "MC-dropout passes per state for d^u (N)", value_range=(2, MC_SAMPLES_MAX)),
    ParameterSpec("batch_size", BATCH_SIZE, "Minibatch size of an update", value_range=(1, 65536)),
    ParameterSpec("keep_learner_state", False,
                  "Retrain with the trained critic, target critic, alpha and optimiser state; false: only the "
                  "actor carries over and the rest starts fresh (alpha 1), as in the study"),
    ParameterSpec("random_steps", 0,
                  "Retraining's first transitions (counted in the replay buffer) act uniformly at random and "
                  "no update runs before they are in (the study: 10000 in simulation; on a real robot random "
                  "commands are the user's choice)", value_range=(0, 10_000_000)),
    ParameterSpec("learning_starts", BATCH_SIZE, "Transitions in the buffer before updates start",
                  value_range=(1, 10_000_000)),
    ParameterSpec("updates_per_step", 1.0,
                  "Updates per stored transition at most (the study: 1); the learner never slows the control "
                  "loop, so it may do fewer", run_time=True, value_range=(0.01, 64.0)),
    ParameterSpec("sync_updates", False,
                  "Lock-step simulation only: in retraining, hold each new state until the learner has done "
                  "updates_per_step updates per stored transition (the study's retraining phase over ROS, at "
                  "the learner's pace); never on a real robot"),
    ParameterSpec("publish_every_updates", 10, "Updates between two swaps of improved weights into the acting "
                                               "policy", value_range=(1, 1_000_000)),
    ParameterSpec("replay_capacity", 1_000_000, "Replay buffer capacity (transitions)",
                  value_range=(1000, 50_000_000)),
    ParameterSpec("reset_service", RESET_SERVICE,
                  "Trigger service that resets the simulator at an episode's end; '' for a real robot "
                  "(non-episodic)"),
    ParameterSpec("sim_node", SIM_NODE,
                  "Simulator node whose 'spawn' parameter is set before each reset (ood in retraining, normal "
                  "in task mode); '' leaves it alone"),
    ParameterSpec("max_episode_steps", EPISODE_STEPS, "Time limit of an episode (a truncation)",
                  value_range=(1, 10_000_000)),
    ParameterSpec("reset_timeout_s", 5.0, "Retry a reset that got no answer within this time",
                  value_range=(0.1, 600.0)),
    ParameterSpec("stale_timeout_s", 2.0,
                  "No valid state for this long: zero command, transition dropped, learning pauses",
                  value_range=(0.05, 600.0)),
    ParameterSpec("save_path", "",
                  "Where saves go: /sero/save_checkpoint's, the periodic ones and the one at shutdown ('': "
                  "$ROS_HOME/sero/[<namespace>/]<task>_retrained.safetensors)"),
    ParameterSpec("episode_log", "",
                  "CSV file that gets one row per episode (mode, steps, return, first in-distribution state, "
                  "switch to task, left distribution again; runtime.episode_log), appended to; '': none"),
    ParameterSpec("save_replay", True, "Include the replay buffer in saved checkpoints"),
    ParameterSpec("save_on_shutdown", True, "Save on shutdown when learning happened (updates, or transitions "
                                             "stored) since the last save"),
    ParameterSpec("save_every_updates", SAVE_EVERY_UPDATES,
                  "Also save every this many updates (0: only on request and shutdown); a save of a full "
                  "1e6-transition buffer takes 0.5-2 s, about 1 % of the learner's time at the default",
                  value_range=(0, 1_000_000_000)),
    ParameterSpec("resume", False, "Start from save_path (learner state and replay buffer) when it exists"),
    ParameterSpec("initial_mode", TASK_MODE, "Mode at startup", choices=MODES),
    ParameterSpec("seed", 0, "Seed of torch, of replay sampling and of random actions", value_range=(0, 2**31 - 1)),
    DIAGNOSTICS_PERIOD, AUTOSTART,
    ParameterSpec("learner_nice", 10,
                  "Scheduling priority of the learner thread below the control thread (Linux nice levels; 0: "
                  "the same; not used with sync_updates)", value_range=(0, 19)),
    TORCH_THREADS,
    ParameterSpec("learner", "local",
                  "Where the learning runs: local (a thread of this node) or remote (learner_node, over DDS: this "
                  "node acts, computes d^u, sends its transitions and swaps in the weights that come back)",
                  choices=LEARNER_PLACES),
    ParameterSpec("learner_timeout_s", 5.0,
                  "learner: remote: nothing heard from learner_node for this long is a silent learner (WARN; "
                  "control goes on with the last good weights, a lock-step state no longer waits for it)",
                  value_range=(0.1, 600.0)),
)

_POLICY = by_name(POLICY_NODE)
LEARNER_NODE = (
    TASK,
    ParameterSpec("checkpoint", "", "Trained policy the learning starts from ('': the shipped "
                                    "checkpoints/<task>.safetensors); the policy nodes' own"),
    ParameterSpec("robots", ("",),
                  "Namespaces of the policy nodes to learn from, all of this task, into one replay buffer; each "
                  "gets the weights; names resolve in this node's namespace (a leading '/' is dropped); '' (the "
                  "default, ['']): the policy node of this node's own namespace"),
    replace(_POLICY["own_criterion_epsilon"],
            description="epsilon of the own criterion (criterion: own) in the reward: in-distribution while "
                        "d^u < epsilon (the study: 0.4, 0.3 for Ant); the policy nodes' own decides their mode"),
    *(_POLICY[name] for name in ("aux_coef", "upc_coef", "criterion", "divergence",
                                 "bf16_matmuls", "batch_size", "keep_learner_state")),
    ParameterSpec("random_steps", 0,
                  "No update before the buffer holds this many transitions (give the policy nodes the same "
                  "random_steps: they act at random meanwhile, the study's start)", value_range=(0, 10_000_000)),
    *(_POLICY[name] for name in ("learning_starts", "updates_per_step", "publish_every_updates",
                                 "replay_capacity")),
    ParameterSpec("sync_updates", False,
                  "Lock-step simulation only: acknowledge a transition once the updates owed for it have begun, "
                  "so a policy node with sync_updates keeps the study's one update per step"),
    ParameterSpec("save_path", "",
                  "Where the learner's full state goes ('': $ROS_HOME/sero/[<namespace>/]<task>_learner.safetensors)"),
    *(_POLICY[name] for name in ("save_replay", "save_on_shutdown")),
    replace(_POLICY["save_every_updates"], description="Also save every this many updates (0: only on shutdown)"),
    ParameterSpec("resume", False, "Start from save_path (learner state and replay buffer) when it exists"),
    replace(_POLICY["seed"], description="Seed of torch and of replay sampling"),
    ParameterSpec("progress_period_s", 0.5,
                  "Wall-clock seconds between two progress messages to each policy node, whether transitions "
                  "come or not (they tell a silent learner from an idle one); with sync_updates also one "
                  "after each transition", value_range=(0.01, 60.0)),
    DIAGNOSTICS_PERIOD,
    ParameterSpec("learner_nice", 0, "Nice levels of the learner thread below this node's callbacks (Linux)",
                  value_range=(0, 19)),
    TORCH_THREADS,
)

OOD_MONITOR_NODE = (
    TASK, CHECKPOINT, *DETECTION,
    ParameterSpec("mc_samples", MC_SAMPLES, "MC-dropout passes per state (N)", run_time=True, value_range=(2, MC_SAMPLES_MAX)),
    DIAGNOSTICS_PERIOD,
    ParameterSpec("stale_timeout_s", 2.0, "No valid state for this long: the input is reported stale",
                  value_range=(0.05, 600.0)),
    TORCH_THREADS,
    ParameterSpec("publish_is_ood", True, "Publish /sero/is_ood beside every d^u"),
    AUTOSTART,
)

SIM_BRIDGE = (
    ParameterSpec("task", "half_cheetah", "Robot task to simulate", choices=TASK_NAMES),
    ParameterSpec("spawn", "normal", "Initial state used at startup and by /sim/reset", run_time=True,
                  choices=VARIANTS),
    ParameterSpec("lockstep", True,
                  "true: step once per state when its command arrives; false: step on a wall-clock timer"),
    ParameterSpec("rate_hz", lambda spec: 1.0 / spec.dt,
                  "Steps per wall-clock second when lockstep is false (default: real time, 1/dt of the task)",
                  value_range=(0.1, 10_000.0)),
    ParameterSpec("seed", 0, "Seed of the spawn noise (as env.reset(seed=seed))", value_range=(0, 2**31 - 1)),
    ParameterSpec("publish_odom", lambda spec: spec.floating_base,
                  "Publish /odom (default: true for a floating base)"),
    ParameterSpec("republish_period_s", 0.5,
                  "Lockstep: republish the unchanged latest state after this many wall-clock seconds without a "
                  "step (0: never)", value_range=(0.0, 60.0)),
    DIAGNOSTICS_PERIOD,
)

NODE_PARAMETERS: dict[str, tuple[ParameterSpec, ...]] = {
    "policy_node": POLICY_NODE, "ood_monitor_node": OOD_MONITOR_NODE, "sim_bridge": SIM_BRIDGE,
    "learner_node": LEARNER_NODE}
"""Each node's table, by node name."""


def node_arguments(node: str, values: dict[str, object]) -> list[str]:
    """``-p name:=value`` overrides of ``node``'s parameters for a tool that starts it (demo,
    benches); ValueError for a name the node's table lacks, so a tool's typo fails at once."""
    from sero_ros.resources import parameter_arguments

    table = by_name(NODE_PARAMETERS[node])
    unknown = sorted(set(values) - set(table))
    if unknown:
        raise ValueError(f"{node} has no parameter {', '.join(map(repr, unknown))}")
    return parameter_arguments(values)


def with_learner(learner: str, policy: dict[str, object], **own) -> tuple[dict, dict | None]:
    """policy_node's values for a ``learner`` placement, and learner_node's (None for local).
    remote: learner_node gets every one of ``policy``'s values its table shares by name (the
    learner's settings), then ``own`` (e.g. its save_path), for a tool that starts both."""
    if learner == "local":
        return policy, None
    table = by_name(LEARNER_NODE)
    return {**policy, "learner": "remote"}, {**{k: v for k, v in policy.items() if k in table}, **own}


def defaults(parameters: tuple[ParameterSpec, ...], spec: TaskSpec) -> dict[str, Value]:
    """Every parameter's default for the robot of ``spec`` (what a node with no overrides has)."""
    return {parameter.name: parameter.default_for(spec) for parameter in parameters}


def section_applies(section: object, node: str) -> bool:
    """Whether a params-file section applies to the node of fully qualified name ``node``
    (``/robot1/policy_node``), as rcl matches them: a key counts from the root with or without
    its leading '/'; a name '*' stands for any one name, '**' for any number of them (so
    ``/**/policy_node`` is policy_node in any namespace, and a bare ``policy_node`` only the
    root's)."""
    names = str(section).removeprefix("/").split("/")
    pattern = "".join("(/[^/]+)*" if name == "**" else "/[^/]+" if name == "*" else "/" + re.escape(name)
                      for name in names)
    return re.fullmatch(pattern, node) is not None


def node_parameters(params: Path, node: str) -> dict[str, object]:
    """The parameters the params file ``params`` gives the node of fully qualified name
    ``node`` (``/policy_node`` at the root): those of every section that applies to it, in the
    file's order."""
    sections = yaml.safe_load(params.read_text(encoding="utf-8")) or {}
    given: dict[str, object] = {}
    for section, body in sections.items():
        if section_applies(section, node):
            given.update((body or {}).get("ros__parameters") or {})
    return given


def policy_node_value(params: Path, name: str, spec: TaskSpec) -> Value:
    """policy_node's parameter ``name`` as the params file ``params`` sets it for the root
    namespace's policy_node, else its default."""
    given = node_parameters(params, "/policy_node")
    return given[name] if name in given else _POLICY[name].default_for(spec)


def detection_settings(values: dict[str, object]) -> DetectionSettings:
    """The decision rule the declared values give."""
    return DetectionSettings(**{field: values[name] for name, field in DETECTION_FIELDS.items()})


def detection_settings_with(settings: DetectionSettings,
                            parameters: Iterable[Parameter]) -> DetectionSettings | None:
    """``settings`` with the decision-rule parameters among ``parameters`` changed; None when
    none of them is; ValueError when the result is not a valid rule."""
    changes = {DETECTION_FIELDS[p.name]: p.value for p in parameters if p.name in DETECTION_FIELDS}
    return DetectionSettings(**{**settings.as_dict(), **changes}) if changes else None
