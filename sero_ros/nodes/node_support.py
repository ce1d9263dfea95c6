"""Pieces shared by the nodes: parameter declaration and checks, the ``main`` boilerplate
(also sim_bridge_node's), the save paths, managed-node configure/cleanup helpers, rebuilding
the robot state from /joint_states (+ /odom), throttled warnings, latency statistics
(policy_node and learner_node), policy_node's reset handshake, and side nodes spun in a
thread of their own (``SideNode``, ``TopicWatch``).
"""
from __future__ import annotations

import difflib
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rclpy
import rclpy.utilities
import yaml
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import NameValidationException, ParameterException, ParameterNotDeclaredException
from rclpy.experimental import EventsExecutor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32

from sero_ros.nodes.parameters import ParameterSpec, by_name, check_choice, section_applies
from sero_ros.nodes.ros_conversions import STATE_QOS, stamp_nanoseconds, state_from_msgs
from sero_ros.runtime.recovery import RobotState
from sero_ros.stop_signals import after_hangup, stop_signals
from sero_ros.tasks import TaskSpec, get_task

_RCLError = rclpy_implementation.RCLError
_UnknownROSArgsError = rclpy_implementation.UnknownROSArgsError

STRING = ParameterType.PARAMETER_STRING
DOUBLE = ParameterType.PARAMETER_DOUBLE
INTEGER = ParameterType.PARAMETER_INTEGER
BOOL = ParameterType.PARAMETER_BOOL

WARN_THROTTLE_S = 2.0
"""The least time between two logs of one throttled warning (rclpy's ``throttle_duration_sec``)."""

EVERY_STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                             reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
"""Compatible with ``STATE_QOS`` (reliable, volatile) but 200 deep: for a consumer that must
see every state (ood_monitor_node publishes one d^u per state) and for what it publishes, so a
process descheduled for a while on a busy machine catches up instead of dropping messages."""


def descriptor(type_: int, description: str, *, read_only: bool = False, constraints: str = "",
               floating_range: tuple[float, float] | None = None,
               integer_range: tuple[int, int] | None = None) -> ParameterDescriptor:
    """A ParameterDescriptor; rclpy itself rejects values of another type or out of range."""
    return ParameterDescriptor(
        type=type_, description=description, read_only=read_only, additional_constraints=constraints,
        floating_point_range=[] if floating_range is None else [
            FloatingPointRange(from_value=float(floating_range[0]), to_value=float(floating_range[1]))],
        integer_range=[] if integer_range is None else [
            IntegerRange(from_value=int(integer_range[0]), to_value=int(integer_range[1]))])


_PARAMETER_TYPES = {bool: BOOL, int: INTEGER, float: DOUBLE, str: STRING,
                    tuple: ParameterType.PARAMETER_STRING_ARRAY}


def declare_parameters(node: Node, parameters: tuple[ParameterSpec, ...]) -> dict[str, object]:
    """Declare a node's parameters from its table (``nodes.parameters``), with descriptors
    rclpy enforces (type, range, read-only); returns their values. ``task`` comes first: the
    others' defaults may depend on the robot."""
    values: dict[str, object] = {}
    spec: TaskSpec | None = None
    for parameter in parameters:
        if spec is None and parameter.name != "task":
            raise ValueError(f"{parameter.name}: the parameter table must start with 'task'")
        default = parameter.default_for(spec) if spec is not None else parameter.default
        kind = type(default)
        value_range = parameter.value_range
        if kind is tuple and not default:
            # rclpy types an empty list as bytes, and a list declared by its type alone stays
            # unset, which fails every `ros2 param get` and `dump` that names it.
            raise ValueError(f"{parameter.name}: a list parameter needs a non-empty default")
        value = node.declare_parameter(parameter.name, list(default) if kind is tuple else default,
                                       descriptor(
            _PARAMETER_TYPES[kind], parameter.description, read_only=not parameter.run_time,
            constraints=f"one of: {', '.join(parameter.choices)}" if parameter.choices else "",
            floating_range=value_range if kind is float else None,
            integer_range=value_range if kind is int else None)).value
        values[parameter.name] = tuple(value) if kind is tuple else value
        if parameter.name == "task":
            reason = check_choice(by_name(parameters), "task", values["task"])
            if reason is not None:
                raise StartupError(reason)
            spec = get_task(values["task"]).spec
    # Before the node does anything (an autostart publishes, a learner_node its weights):
    # a misspelled name ends it with nothing sent.
    refuse_unknown_parameters(node)
    _refuse_unknown_names_at_run_time(node)
    return values


def parameter_values(node: Node, parameters: tuple[ParameterSpec, ...]) -> dict[str, object]:
    """The node's parameters as they stand now (after ``ros2 param set`` too), as
    ``declare_parameters`` returns them: what a (re)configure builds from."""
    values: dict[str, object] = {}
    for parameter in parameters:
        value = node.get_parameter(parameter.name).value
        values[parameter.name] = tuple(value) if isinstance(value, (list, tuple)) else value
    return values


def default_save_path(task: str, kind: str = "retrained", namespace: str = "/") -> Path:
    """$ROS_HOME/sero/[<namespace>/]<task>_<kind>.safetensors (ROS_HOME defaults to ~/.ros):
    policy_node's saves are ``retrained``, learner_node's ``learner``. A namespaced node's go
    under its namespace: two robots of one task on one machine never share a file."""
    ros_home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return Path(ros_home, "sero", *namespace.strip("/").split("/")) / f"{task}_{kind}.safetensors"


def node_save_path(node: Node, given: str, task: str, kind: str) -> Path:
    """``given`` (the node's ``save_path``) or the default for the node's namespace, warning of
    a save at the root namespace's default that this namespaced node no longer looks at
    (before namespaces had their own, every robot saved there)."""
    if given:
        return Path(given)
    path = default_save_path(task, kind, node.get_namespace())
    root = default_save_path(task, kind)
    if path != root and root.exists() and not path.exists():
        node.get_logger().warning(f"{root} exists, but this node's saves go to {path} (one file per namespace): "
                                  "move it there to resume from it")
    return path


class StartupError(Exception):
    """A node cannot start (bad checkpoint, bad parameters): main exits non-zero with it."""


def destroy_entities(node: Node, entities: list) -> None:
    """Destroy what a managed node made in ``on_configure`` (publishers, subscriptions,
    services, clients, timers), for ``on_cleanup``."""
    from rclpy.client import Client
    from rclpy.guard_condition import GuardCondition
    from rclpy.publisher import Publisher
    from rclpy.service import Service
    from rclpy.subscription import Subscription
    from rclpy.timer import Timer

    destroy = {Publisher: node.destroy_publisher, Subscription: node.destroy_subscription,
               Service: node.destroy_service, Client: node.destroy_client, Timer: node.destroy_timer,
               GuardCondition: node.destroy_guard_condition}
    for entity in entities:
        next(fn for kind, fn in destroy.items() if isinstance(entity, kind))(entity)
    entities.clear()


def configure_or_refuse(node: Node, configure: Callable[[], None], autostart: bool) -> str | None:
    """A managed node's ``on_configure``: run ``configure``; None when it worked, else the
    reason on one line (logged when configured through the service; with autostart the
    process ends with it, on one line, so it is not logged twice)."""
    try:
        configure()
    except Exception as error:  # noqa: BLE001 - any failure is a refused configure, with its reason
        reason = one_line(error)
        if not autostart:
            node.get_logger().error(f"configure failed: {reason}")
        return reason
    return None


def configure_and_activate(node, configure_error: Callable[[], str | None]) -> None:
    """``autostart`` of a managed node: configure, then activate; StartupError with the reason
    ``configure_error()`` gives when configuring failed (main exits 1 with it, as before)."""
    from rclpy.lifecycle import TransitionCallbackReturn

    if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
        raise StartupError(configure_error() or "configuring failed")
    node.trigger_activate()


def _robot_state(qpos: np.ndarray, qvel: np.ndarray, stamp_ns: int, received_ns: int) -> RobotState:
    if stamp_ns == 0:   # not stamped: the receive time stands in (the local clock when unknown)
        return RobotState(qpos, qvel, received_ns or time.time_ns(), received_ns, stamped=False)
    return RobotState(qpos, qvel, stamp_ns, received_ns)


class StateAssembler:
    """Rebuilds ``RobotState`` from /joint_states, paired by stamp with /odom for a floating base.

    sim_bridge publishes /odom just before /joint_states with the same stamp; the pairing
    also works the other way round. ``on_joint_state`` / ``on_odom`` return a state when
    one is complete, else None; a malformed message raises ValueError naming the problem.
    A message stamped zero (unstamped) gives a state stamped with its receive time
    (``RobotState.stamped`` false); unstamped /joint_states pair with the latest unstamped
    /odom.
    """

    _KEEP = 8  # odometry messages kept for pairing

    def __init__(self, spec: TaskSpec):
        self.spec = spec
        self._odom: dict[int, Odometry] = {}
        self._waiting: tuple[JointState, int] | None = None  # a joint state without its odom yet
        self.unpaired = 0
        """Joint states passed over because the next came before their odometry (diagnostics)."""

    def on_joint_state(self, msg: JointState, received_ns: int = 0) -> RobotState | None:
        if not self.spec.floating_base:
            qpos, qvel = state_from_msgs(self.spec, msg)
            return _robot_state(qpos, qvel, stamp_nanoseconds(msg.header.stamp), received_ns)
        stamp = stamp_nanoseconds(msg.header.stamp)
        odom = self._odom.get(stamp)
        if odom is None:
            self.unpaired += self._waiting is not None
            self._waiting = (msg, received_ns)
            return None
        self._waiting = None
        qpos, qvel = state_from_msgs(self.spec, msg, odom)
        return _robot_state(qpos, qvel, stamp, received_ns)

    def on_odom(self, msg: Odometry) -> RobotState | None:
        stamp = stamp_nanoseconds(msg.header.stamp)
        self._odom[stamp] = msg
        while len(self._odom) > self._KEEP:
            del self._odom[next(iter(self._odom))]
        if self._waiting is not None and stamp_nanoseconds(self._waiting[0].header.stamp) == stamp:
            joint_state, received_ns = self._waiting
            self._waiting = None
            qpos, qvel = state_from_msgs(self.spec, joint_state, msg)
            return _robot_state(qpos, qvel, stamp, received_ns)
        return None


class ResetHandshake:
    """policy_node's side of an episode reset: set the simulator's ``spawn`` parameter (where
    the next episode starts), then call its reset service; retried while either goes
    unanswered for ``timeout_s``, is refused or is not there. ``on_done`` runs once the reset
    has answered; ``awaiting`` is true in between."""

    def __init__(self, node: Node, reset_service: str, sim_node: str, timeout_s: float,
                 spawn: Callable[[], str], on_done: Callable[[], None], warn: Callable[[str], None]):
        from rcl_interfaces.srv import SetParameters
        from std_srvs.srv import Trigger

        self._reset_client = node.create_client(Trigger, reset_service)
        sim_node = sim_node.rstrip("/")
        self._spawn_client = node.create_client(SetParameters, f"{sim_node}/set_parameters") if sim_node else None
        self.entities = [client for client in (self._reset_client, self._spawn_client) if client is not None]
        self._timeout_s, self._spawn, self._on_done, self._warn = timeout_s, spawn, on_done, warn
        self.awaiting = False
        self.resets = 0
        self._future = None
        self._sent_at = 0.0

    def start(self) -> None:
        self.awaiting = True
        self._request()

    def retry_if_due(self) -> None:
        """Retry an unanswered request after ``timeout_s``, a failed one after 0.5 s (timer)."""
        if not self.awaiting:
            return
        if time.monotonic() - self._sent_at > (self._timeout_s if self._future is not None else 0.5):
            if self._future is not None:
                self._warn(f"no answer to the reset within {self._timeout_s} s; retrying")
                self._future.cancel()
                self._future = None
            self._request()

    def _request(self) -> None:
        from rcl_interfaces.msg import Parameter, ParameterValue
        from rcl_interfaces.srv import SetParameters

        self._sent_at = time.monotonic()
        if self._spawn_client is None:
            self._call_reset()
            return
        # Set every time: someone else may have changed the simulator's spawn meanwhile.
        spawn = self._spawn()
        if not self._spawn_client.service_is_ready():
            self._warn(f"{self._spawn_client.srv_name} is not available: resetting with the simulator's own spawn")
            self._call_reset()
            return
        value = ParameterValue(type=STRING, string_value=spawn)
        future = self._spawn_client.call_async(SetParameters.Request(parameters=[Parameter(name="spawn", value=value)]))
        self._future = future
        future.add_done_callback(lambda done: self._on_spawn_set(done, spawn))

    def _on_spawn_set(self, future, spawn: str) -> None:
        if future is not self._future or not self.awaiting:
            return   # an answer to a request given up on
        try:
            result = future.result().results[0]
            if not result.successful:
                self._warn(f"the simulator refused spawn={spawn}: {result.reason}")
        except Exception as error:  # noqa: BLE001
            self._warn(f"setting the simulator's spawn failed: {error!r}")
        self._call_reset()

    def _call_reset(self) -> None:
        from std_srvs.srv import Trigger

        self._sent_at = time.monotonic()
        if not self._reset_client.service_is_ready():
            self._future = None
            self._warn(f"reset service {self._reset_client.srv_name} is not available; retrying")
            return
        self._future = self._reset_client.call_async(Trigger.Request())
        self._future.add_done_callback(self._on_reset_answer)

    def _on_reset_answer(self, future) -> None:
        if future is not self._future or not self.awaiting:
            return
        self._future = None
        try:
            response = future.result()
        except Exception as error:  # noqa: BLE001
            self._warn(f"reset failed: {error!r}; retrying")
            return
        if not response.success:
            self._warn(f"reset refused: {response.message}; retrying")
            return
        self.resets += 1
        self.awaiting = False
        self._on_done()


class NodeWarnings:
    """A node's throttled warnings, the latest kept (``last``) for its /diagnostics."""

    def __init__(self, node: Node):
        self._logger = node.get_logger()
        self.last = ""

    def warn(self, message: str) -> None:
        """Log ``message`` as a warning (throttled: WARN_THROTTLE_S) and keep it as the last."""
        self.last = message
        self._logger.warning(message, throttle_duration_sec=WARN_THROTTLE_S)


class LatencyStats:
    """Percentiles of the last ``window`` samples (milliseconds)."""

    def __init__(self, window: int = 2000):
        self._samples: deque[float] = deque(maxlen=window)

    def add(self, milliseconds: float) -> None:
        self._samples.append(milliseconds)

    def __len__(self) -> int:
        return len(self._samples)

    def percentiles(self) -> dict[str, float]:
        if not self._samples:
            return {}
        values = np.fromiter(self._samples, float)
        p50, p99 = np.percentile(values, [50, 99])
        return {"p50_ms": round(float(p50), 3), "p99_ms": round(float(p99), 3),
                "max_ms": round(float(values.max()), 3)}


_STOP_POLL_S = 0.1
"""The longest a stop request waits while the node is idle."""


SIDE_NODE_JOIN_S = 5.0
"""How long closing a side node waits for its spin thread to end."""


class SideNode:
    """A node beside the owner's, ``<owner>_<suffix>`` in the owner's namespace, spun by
    rclpy's C++ EventsExecutor in a thread of its own, so that its callbacks never wait in
    the owner's executor (nor hold it up). Create its entities on ``node`` (topic names resolved
    with the owner's ``resolve_topic_name``, so the owner's remappings hold), then ``start``."""

    def __init__(self, owner: Node, suffix: str, thread_name: str):
        self.node = Node(f"{owner.get_name()}_{suffix}", namespace=owner.get_namespace(),
                         context=owner.context, use_global_arguments=False, start_parameter_services=False)
        self._executor = EventsExecutor(context=owner.context)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=thread_name, daemon=True)

    def start(self) -> None:
        self._executor.add_node(self.node)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while not self._stop.is_set() and self.node.context.ok():
                self._executor.spin_once(timeout_sec=_STOP_POLL_S)
        except ExternalShutdownException:
            pass  # the context is shutting down: the owner stops too

    def close(self) -> None:
        """End the spin thread, then destroy the node.

        rclpy does not support destroying a node that another thread is still spinning: it
        can hang or crash in the middleware. So the node goes only once the thread has ended
        (its spin_once times out every _STOP_POLL_S, so that is at once unless the machine is
        very busy); a thread still alive after SIDE_NODE_JOIN_S keeps its node to the
        process's exit."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(SIDE_NODE_JOIN_S)
        if self._thread.is_alive():
            print(f"{self.node.get_name()}: its spin thread did not end within {SIDE_NODE_JOIN_S:g} s; the node "
                  "is left to the process's exit", file=sys.stderr, flush=True)
            return
        self.node.destroy_node()


class TopicWatch:
    """The latest value of a std_msgs/Float32 topic and when it came (``time.monotonic``),
    for reporting only.

    The subscription lives in a side node, ``<owner>_watch``: taking a message per state
    through the owner's Python executor cost the owner's control thread about 0.3 ms each.
    """

    def __init__(self, owner: Node, topic: str):
        self.value = math.nan
        self.wall: float | None = None
        self._side = SideNode(owner, "watch", f"watch {topic}")
        self._side.node.create_subscription(Float32, owner.resolve_topic_name(topic), self._on_message, STATE_QOS)
        self._side.start()

    def _on_message(self, msg: Float32) -> None:
        self.value, self.wall = msg.data, time.monotonic()

    def close(self) -> None:
        self._side.close()


def run_node(name: str, build: Callable[[], Node], executor_factory=SingleThreadedExecutor,
             args: list[str] | None = None) -> None:
    """``main`` of a node: init, build, spin until Ctrl-C / SIGTERM / SIGHUP, clean up, exit.

    Exits 0 after a signal (no traceback) and non-zero with the reason, on one line, when
    the node cannot start (``StartupError``, a bad checkpoint, an invalid parameter, topic or
    service name, a malformed or unknown ROS argument).
    The stop signals (``stop_signals``: SIGHUP unless ignored, as under nohup) only set a
    flag, seen between callbacks: rclpy's own handlers shut the context down at once, and a
    callback still taking a message then failed (exit code 1 with a traceback, seen now and
    then in CI).
    """
    stop = threading.Event()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _RCLError as error:   # e.g. a malformed -p override
        sys.exit(f"{name}: {one_line(error)}")
    except _UnknownROSArgsError as error:   # e.g. an unquoted space in a -p value
        sys.exit(f"{name}: unknown ROS arguments {error}")
    for sig in stop_signals():
        signal.signal(sig, lambda signum, _: (stop.set(), after_hangup(signum)))
    node = None
    failure: str | None = None
    try:
        _refuse_positional_arguments(args if args is not None else sys.argv)
        node = build()
        check_parameter_overrides(node, args if args is not None else sys.argv)
        executor = executor_factory()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=_STOP_POLL_S)
    except ExternalShutdownException:
        pass  # someone shut the context down: stop like after a signal
    except (StartupError, ParameterException, NameValidationException, ValueError) as error:
        # ValueError includes core.checkpoint.CheckpointError (a bad checkpoint); not named
        # here, so that sim_bridge_node, which has none, does not import torch for it.
        failure = f"{name}: {one_line(error)}"
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as error:  # noqa: BLE001 - report, still shut down
                    print(f"{name}: error while closing: {error}", file=sys.stderr)
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - the context may be gone already
                pass
        rclpy.try_shutdown()
    if failure is not None:
        # As below: nothing is left to save, and the interpreter's teardown of torch and the
        # ROS libraries is slow on a busy machine (once seen to outlast a test's 60 s).
        print(failure, file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(1)
    # Stopped by a signal, everything saved and closed: skip the interpreter's teardown.
    # Unloading torch and the ROS libraries takes 1-2 s more on a busy 2-core machine
    # (measured: 0.8 s for torch alone), which would stretch a clean stop past 2 s.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


STACK_NODE_NAMES = ("policy_node", "ood_monitor_node", "sim_bridge", "learner_node")
"""The node names of this stack: the sections a params file of ours may have."""


def _refuse_positional_arguments(argv: list[str]) -> None:
    stray = rclpy.utilities.remove_ros_args(argv)[1:]
    if stray:
        raise StartupError(f"unexpected arguments {stray}: this node takes none of its own; ROS arguments "
                           "go after --ros-args (e.g. --ros-args -p name:=value)")


def refuse_unknown_parameters(node: Node) -> None:
    """Refuse a parameter given to ``node`` (by -p or a params file) that it does not
    declare: rclpy would drop it without a word, and the node would run on the default."""
    # rclpy keeps the overrides meant for this node here, and has no public accessor for them.
    given = getattr(node, "_parameter_overrides", {})
    unknown = [name for name in given if not node.has_parameter(name) and not name.startswith("qos_overrides.")]
    if unknown:
        raise StartupError(_unknown_parameters(node, unknown))


def _refuse_unknown_names_at_run_time(node: Node) -> None:
    """A ``ros2 param set`` of a name ``node`` does not declare is refused naming it and the
    closest declared one (rclpy's own refusal names neither)."""
    def refuse(parameters: list[Parameter]) -> list[Parameter]:
        unknown = [q.name for q in parameters if not node.has_parameter(q.name)]
        if unknown:
            reason = _unknown_parameters(node, unknown)
            node.get_logger().warning(f"parameter change refused: {reason}")
            raise ParameterNotDeclaredException(reason)   # the parameter service replies with it
        return parameters

    node.add_pre_set_parameters_callback(refuse)


def _unknown_parameters(node: Node, unknown: list[str]) -> str:
    """Names ``node`` does not declare, each with the closest one it does."""
    declared = list(node._parameters)   # noqa: SLF001 - rclpy has no public list of them
    hints = []
    for name in sorted(unknown):
        close = difflib.get_close_matches(name, declared, n=1)
        hints.append(f"'{name}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
    return (f"unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(hints)}: "
            f"{node.get_name()} declares no such parameter")


def check_parameter_overrides(node: Node, argv: list[str]) -> None:
    """``refuse_unknown_parameters`` (for a node that declares its own later), and warn of a
    params-file section that names no node of this stack (rcl ignores it)."""
    refuse_unknown_parameters(node)
    here = node.get_fully_qualified_name()
    for path in _params_files(argv):
        try:
            sections = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
        except (OSError, yaml.YAMLError):
            continue   # rcl has read it already, or failed at init with its own message
        sections = list(sections) if isinstance(sections, dict) else []
        # A section for this node's name keyed for another namespace (a bare 'policy_node' is the
        # root's): rcl would drop its parameters without a word, and the node run on defaults.
        elsewhere = [s for s in sections if _section_node(s) == node.get_name() and not section_applies(s, here)]
        if elsewhere and not any(section_applies(s, here) for s in sections):
            raise StartupError(f"{path}: section '{elsewhere[0]}' does not apply to this node, {here}, and "
                               f"none there does: its parameters would be ignored. Key it "
                               f"'/**/{node.get_name()}' (this name in any namespace) or '{here}'")
        for section in sections:
            node_name = _section_node(section)
            if section in ("/**", "**") or node_name in STACK_NODE_NAMES or node_name == node.get_name():
                continue
            close = difflib.get_close_matches(node_name, STACK_NODE_NAMES, n=1)
            node.get_logger().warning(
                f"{path}: section '{section}' names no node of this stack ({', '.join(STACK_NODE_NAMES)})"
                + (f"; did you mean '{close[0]}'?" if close else "") + " Its parameters are ignored.")


def _section_node(section: object) -> str:
    """The node name a params-file section's key ends in."""
    return str(section).rstrip("/").rsplit("/", 1)[-1]


def _params_files(argv: list[str]) -> list[str]:
    """The files of ``--params-file`` options among ROS arguments."""
    return [argv[i + 1] for i, arg in enumerate(argv[:-1]) if arg == "--params-file"]


def one_line(error: Exception) -> str:
    """The error's message on one line: rclpy's name errors put the name on a line of its
    own, with a line holding only a caret under the bad character."""
    lines = (line.strip() for line in str(error).splitlines())
    return " ".join(line for line in lines if line and line != "^")
