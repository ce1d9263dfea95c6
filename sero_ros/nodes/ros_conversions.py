"""ROS messages <-> the tasks' MuJoCo-ordered state, shared by every node.

sim_bridge publishes a robot's state as /joint_states (every 1-DOF joint, by name) plus,
for a floating base, /odom (pose in the ``odom`` frame, twist in the body frame, the
nav_msgs convention). ``state_from_msgs`` rebuilds from them the ``(qpos, qvel)`` a
``sero_ros.tasks.Task`` takes, so a node computes the same observation, reward and
in-distribution predicate as the gymnasium env. The rest are small builders and checkers
for the other messages of the graph (commands, stamps, diagnostics) and the QoS profiles
both ends of a topic must agree on. Message level only: no node, no spinning.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from sero_ros.tasks import TaskSpec

# --- names of the graph (docs/DESIGN.md) -----------------------------------------------
# Relative: each resolves in the node's namespace, so `--ros-args -r __ns:=/robot1` (or the
# launch file's `namespace`) runs a whole stack per robot; at the root namespace they are
# the documented /joint_states, /sero/mode, ... /diagnostics stays absolute, as ROS's
# diagnostics tools expect it (each status names its node).
JOINT_STATES_TOPIC = "joint_states"
ODOM_TOPIC = "odom"
CLOCK_TOPIC = "clock"
COMMAND_TOPIC = "effort_controller/commands"
DIAGNOSTICS_TOPIC = "/diagnostics"
RESET_SERVICE = "sim/reset"
PUSH_OOD_SERVICE = "sim/push_ood"
UNCERTAINTY_TOPIC = "sero/uncertainty_distance"
IS_OOD_TOPIC = "sero/is_ood"
MODE_TOPIC = "sero/mode"
SET_RETRAINING_SERVICE = "sero/set_retraining"
SAVE_SERVICE = "sero/save_checkpoint"
TRANSITIONS_TOPIC = "sero/transitions"
WEIGHTS_TOPIC = "sero/policy_weights"
PROGRESS_TOPIC = "sero/learner_progress"
"""The learner over DDS (``learner: remote``; core.wire has the layouts): transitions from a
policy node, weights and progress from learner_node, each in the robot's namespace."""
SIM_NODE = "sim_bridge"
"""sim_bridge_node's node name: policy_node sets its ``spawn`` parameter before a reset."""
ODOM_FRAME = "odom"
"""Frame of /odom's pose (header.frame_id)."""
BASE_FRAME = "torso"
"""Frame of /odom's twist (child_frame_id): the floating base body."""

# --- QoS -------------------------------------------------------------------------------
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
"""/joint_states, /odom and /effort_controller/commands: in lockstep a lost message stalls
the loop, so delivery is reliable; volatile, as an old state is useless to a late joiner."""
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
"""/clock: only the newest time matters (rclcpp's ClockQoS; what rclpy's time source asks for)."""
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""Latched topics such as /sero/mode: a late subscriber still gets the current value
(it must ask for TRANSIENT_LOCAL too). The policy weights too: a policy node that (re)starts
gets the latest at once."""
TRANSITIONS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                             reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
"""Every transition counts: reliable, and deep enough for 8 s of a 125 Hz robot while the
learner is descheduled."""

# --- time ------------------------------------------------------------------------------
def to_stamp(seconds: float) -> Time:
    """builtin_interfaces/Time of ``seconds``, rounded to the nanosecond."""
    if not math.isfinite(seconds):
        raise ValueError(f"a stamp needs a finite time, got {seconds}")
    nanoseconds = round(seconds * 1e9)
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def stamp_nanoseconds(stamp: Time) -> int:
    """Exact integer nanoseconds of a stamp: use it to compare or pair stamps."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


# --- robot state -----------------------------------------------------------------------
def joint_state_msg(names: Sequence[str], positions: Sequence[float], velocities: Sequence[float],
                    efforts: Sequence[float] | None, stamp: Time) -> JointState:
    """A JointState; ``efforts`` may be None (left empty, as sensor_msgs allows)."""
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(names)
    msg.position = [float(v) for v in positions]
    msg.velocity = [float(v) for v in velocities]
    msg.effort = [] if efforts is None else [float(v) for v in efforts]
    return msg


def odometry_msg(position: Sequence[float], orientation_wxyz: Sequence[float],
                 linear_body: Sequence[float], angular_body: Sequence[float], stamp: Time,
                 frame_id: str = ODOM_FRAME, child_frame_id: str = BASE_FRAME) -> Odometry:
    """An Odometry: pose in ``frame_id``, twist in the body frame ``child_frame_id``.

    The orientation is given w-first (MuJoCo's order) and stored x, y, z, w as
    geometry_msgs/Quaternion has it. Covariances stay zero: the simulation is exact.
    """
    msg = Odometry()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    w, x, y, z = (float(v) for v in orientation_wxyz)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = x, y, z, w
    twist = msg.twist.twist
    twist.linear.x, twist.linear.y, twist.linear.z = (float(v) for v in linear_body)
    twist.angular.x, twist.angular.y, twist.angular.z = (float(v) for v in angular_body)
    return msg


def rotate(quaternion_wxyz: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """``vector`` rotated by the (normalised) quaternion: body frame to world frame."""
    q = np.asarray(quaternion_wxyz, dtype=np.float64)
    norm = np.linalg.norm(q)
    if not norm > 0.0:
        raise ValueError(f"orientation quaternion {q.tolist()} has no direction")
    w, u = q[0] / norm, q[1:] / norm
    v = np.asarray(vector, dtype=np.float64)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def state_from_msgs(spec: TaskSpec, joint_state: JointState,
                    odom: Odometry | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rebuild the task's ``(qpos, qvel)`` in MuJoCo order from the published state.

    Joints are matched by name (any order; joints the task does not have are ignored).
    A floating-base task needs ``odom``: its pose gives the free joint's position and
    orientation (w, x, y, z); its twist is in the body frame, so the linear part is
    rotated to the world frame (MuJoCo's qvel[0:3]) and the angular part is kept
    (MuJoCo stores it in the body frame, qvel[3:6]). ValueError naming the problem for a
    missing or duplicated joint, mismatched array lengths, a missing odom, a non-finite
    value, or an orientation that is not a unit quaternion (within 1 % it is normalised).
    """
    names = list(joint_state.name)
    for field in ("position", "velocity"):
        if len(getattr(joint_state, field)) != len(names):
            raise ValueError(f"JointState has {len(names)} names but {len(getattr(joint_state, field))} "
                             f"{field} values")
    if len(set(names)) != len(names):
        duplicated = sorted({name for name in names if names.count(name) > 1})
        raise ValueError(f"JointState names joints more than once: {duplicated}")
    index = {name: i for i, name in enumerate(names)}
    missing = [name for name in spec.joint_names if name not in index]
    if missing:
        raise ValueError(f"JointState lacks joints {missing} of task {spec.name!r}")
    rows = [index[name] for name in spec.joint_names]
    joint_qpos = np.asarray(joint_state.position, dtype=np.float64)[rows]
    joint_qvel = np.asarray(joint_state.velocity, dtype=np.float64)[rows]
    _check_finite("JointState position", joint_qpos, spec.joint_names)
    _check_finite("JointState velocity", joint_qvel, spec.joint_names)
    if not spec.floating_base:
        return joint_qpos, joint_qvel
    if odom is None:
        raise ValueError(f"task {spec.name!r} has a floating base: its state needs an Odometry message")
    pose, twist = odom.pose.pose, odom.twist.twist
    base_qpos = np.array([pose.position.x, pose.position.y, pose.position.z,
                          pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z])
    linear_body = np.array([twist.linear.x, twist.linear.y, twist.linear.z])
    angular_body = np.array([twist.angular.x, twist.angular.y, twist.angular.z])
    _check_finite("Odometry pose", base_qpos, ("x", "y", "z", "qw", "qx", "qy", "qz"))
    _check_finite("Odometry twist", np.concatenate([linear_body, angular_body]),
                  ("linear.x", "linear.y", "linear.z", "angular.x", "angular.y", "angular.z"))
    base_qpos[3:] = _unit_quaternion(base_qpos[3:])
    base_qvel = np.concatenate([rotate(base_qpos[3:], linear_body), angular_body])
    return np.concatenate([base_qpos, joint_qpos]), np.concatenate([base_qvel, joint_qvel])


QUATERNION_NORM_TOLERANCE = 0.01
"""How far from 1 an odometry quaternion's norm may be (tf2 warns from about there): within
it the quaternion is normalised, as every orientation the policy was trained on is; beyond
it the estimate is not a rotation and the state is refused."""


def _unit_quaternion(quaternion: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(quaternion))
    if not abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"Odometry orientation {quaternion.tolist()} (w, x, y, z) is not a unit quaternion: "
                         f"norm {norm:.6g}, allowed 1 +- {QUATERNION_NORM_TOLERANCE}")
    return quaternion / norm


def _check_finite(what: str, values: np.ndarray, names: Sequence[str]) -> None:
    bad = [f"{names[i]}={values[i]}" for i in np.flatnonzero(~np.isfinite(values))]
    if bad:
        raise ValueError(f"{what} has non-finite values: {', '.join(bad)}")


# --- commands --------------------------------------------------------------------------
ANSWERS_LABEL_PREFIX = "answers_stamp_ns="
"""A command's array dimension label ``answers_stamp_ns=<int>`` names the state it answers."""


def command_msg(action: Sequence[float], answers_stamp_ns: int | None = None) -> Float64MultiArray:
    """The /effort_controller/commands message of an action (one value per actuator).

    ``answers_stamp_ns``: the stamp of the state the action was computed for. A lock-step
    sim_bridge applies a tagged command only to that state, so a command crossing a reset
    or a push is never applied to the new state. The tag is the label of the array's one
    layout dimension: a forward-command controller, which reads ``data`` only, is unaffected.
    """
    values = [float(v) for v in action]
    if answers_stamp_ns is None:
        return Float64MultiArray(data=values)
    return array_msg(values, f"{ANSWERS_LABEL_PREFIX}{answers_stamp_ns}")


def answered_stamp(msg: Float64MultiArray) -> int | None:
    """The stamp (ns) of the state a command answers, None for an untagged command;
    ValueError naming a malformed tag."""
    for dim in msg.layout.dim:
        if dim.label.startswith(ANSWERS_LABEL_PREFIX):
            value = dim.label[len(ANSWERS_LABEL_PREFIX):]
            if not value.isdigit():
                raise ValueError(f"command layout label {dim.label!r}: expected "
                                 f"{ANSWERS_LABEL_PREFIX}<non-negative integer nanoseconds>")
            return int(value)
    return None


# --- diagnostics -----------------------------------------------------------------------
def diagnostic_status(name: str, values: Mapping[str, object], level: int | bytes = 0,
                      message: str = "", hardware_id: str = "") -> DiagnosticStatus:
    """A DiagnosticStatus with one KeyValue per item (values as ``str``).

    ``level``: 0 OK, 1 WARN, 2 ERROR, 3 STALE, as an int or as the message's own byte
    constants (``DiagnosticStatus.WARN``).
    """
    if isinstance(level, bytes) and len(level) == 1:
        level = level[0]
    if level not in (0, 1, 2, 3):
        raise ValueError(f"diagnostic level must be 0 (OK), 1 (WARN), 2 (ERROR) or 3 (STALE), got {level}")
    return DiagnosticStatus(level=bytes([level]), name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=str(key), value=str(value)) for key, value in values.items()])


def status_name(fully_qualified_node_name: str, part: str) -> str:
    """A node's DiagnosticStatus name, ``<node>: <part>``, the node with its namespace (one
    /diagnostics for every robot: ``robot2/policy_node: control``; at the root namespace
    ``policy_node: control``), so that aggregators and rqt keep the robots apart."""
    return f"{fully_qualified_node_name.lstrip('/')}: {part}"


def diagnostic_array(statuses: Sequence[DiagnosticStatus], stamp: Time) -> DiagnosticArray:
    msg = DiagnosticArray(status=list(statuses))
    msg.header.stamp = stamp
    return msg


def diagnostic_values(status: DiagnosticStatus) -> dict[str, str]:
    """A DiagnosticStatus's key-value pairs as a dict (for monitors and tests)."""
    return {kv.key: kv.value for kv in status.values}


def array_msg(values: np.ndarray | Sequence[float], label: str) -> Float64MultiArray:
    """A float64 array with one layout dimension labelled ``label`` (core.wire's formats)."""
    msg = Float64MultiArray()
    msg.data = values.tolist() if isinstance(values, np.ndarray) else list(values)
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(msg.data), stride=len(msg.data))]
    return msg


def array_label(msg: Float64MultiArray) -> str:
    """The label of an array's first layout dimension ('' when it has none)."""
    return msg.layout.dim[0].label if msg.layout.dim else ""
