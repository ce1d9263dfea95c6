"""sim_bridge_node: a task's MuJoCo simulation served over ROS 2.

Publishes the robot's state (/joint_states, /odom for a floating base, /clock with sim
time) and steps the physics with the actions on /effort_controller/commands:

- ``lockstep: true`` (default): one step per published state, taken as soon as the first
  valid command for that state arrives, so a policy that answers every state drives the
  sim as fast as it can. A command tagged with the stamp of the state it answers
  (``ros_conversions.command_msg``, as policy_node sends them) is applied only to that
  state; an untagged one only if it was received after the latest state was published.
  Others answer an older state (one before a reset or push, say): they are counted
  (``commands_ignored``), never applied.
  While no command comes, the latest state is republished unchanged (same stamp) every
  ``republish_period_s``, so a policy that starts after the bridge still gets it.
  Every new state has a stamp of its own (a reset or push advances sim time by one
  ``dt``): answer each stamp once, and pair /odom with /joint_states by stamp. No state is
  stamped 0 (ROS's "not stamped"): sim time starts at one ``dt``.
- ``lockstep: false``: a wall-clock timer steps at ``rate_hz`` with the last valid command
  held (zero before the first one and after a reset).

A command of the wrong length or with a non-finite value is never applied (and in lockstep
the sim does not step): a throttled warning names the problem and /diagnostics counts it.
/sim/reset starts a new episode from the task's Normal or OOD spawn (parameter ``spawn``);
/sim/push_ood puts the running robot in the OOD spawn state. The startup state is drawn
like ``env.reset(seed=seed)`` of the gymnasium env and each /sim/reset like a later
``env.reset()``, so the same seed and actions give the same trajectory over ROS and offline.
"""
from __future__ import annotations

import time

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from gymnasium.utils import seeding
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from sero_ros.core.rates import RateMeter
from sero_ros.nodes.node_support import WARN_THROTTLE_S, declare_parameters, run_node
from sero_ros.nodes.parameters import SIM_BRIDGE, by_name, refused_choice
from sero_ros.nodes.ros_conversions import (CLOCK_QOS, CLOCK_TOPIC, COMMAND_TOPIC, DIAGNOSTICS_TOPIC,
                                            JOINT_STATES_TOPIC, ODOM_TOPIC, PUSH_OOD_SERVICE,
                                            RESET_SERVICE, STATE_QOS, diagnostic_array,
                                            diagnostic_status, status_name, joint_state_msg, odometry_msg,
                                            answered_stamp, stamp_nanoseconds, to_stamp)
from sero_ros.tasks import get_task
from sim_bridge.envs import spawn
from sim_bridge.simulation import Simulation

NODE_NAME = "sim_bridge_node"
_PARAMETERS = by_name(SIM_BRIDGE)


def state_messages(sim: Simulation, stamp: Time) -> tuple[JointState, Odometry | None]:
    """The /joint_states and (floating base only) /odom messages of the current sim state."""
    joint_state = joint_state_msg(sim.joint_names, sim.joint_positions(), sim.joint_velocities(),
                                  sim.joint_efforts(), stamp)
    base = sim.floating_base()
    if base is None:
        return joint_state, None
    return joint_state, odometry_msg(base.position, base.orientation, base.linear_velocity,
                                     base.angular_velocity, stamp)


class SimBridgeNode(Node):
    """The simulation of one task, stepped by commands (lockstep) or by a wall-clock timer."""

    def __init__(self) -> None:
        super().__init__("sim_bridge")
        # Registered first so it also checks the values given at startup.
        self.add_on_set_parameters_callback(self._check_parameters)
        values = declare_parameters(self, SIM_BRIDGE)
        self._task = get_task(values["task"])
        spec = self._task.spec
        self._lockstep: bool = values["lockstep"]
        rate_hz: float = values["rate_hz"]
        seed: int = values["seed"]
        publish_odom: bool = values["publish_odom"]
        republish_period_s: float = values["republish_period_s"]
        diagnostics_period_s: float = values["diagnostics_period_s"]
        if publish_odom and not spec.floating_base:
            raise ValueError(f"publish_odom is true but task {spec.name!r} has no floating base")

        self._sim = Simulation(spec)
        self._episode_rng = seeding.np_random(seed)[0]  # the generator env.reset(seed=seed) makes
        # Pushes draw from their own stream so they do not shift the episodes' draws.
        self._push_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
        self._held_action = np.zeros(self._sim.model.nu)
        self._steps = self._received = self._rejected = self._ignored = self._resets = self._pushes = 0
        self._saturated = 0   # commands applied clipped to the control range (a policy's never are)
        self._last_rejection = ""
        self._state_published_ns = 0
        self._state_stamp_ns = 0
        self._republish_period_s = republish_period_s
        self._last_state: tuple[JointState, Odometry | None] = (JointState(), None)  # set by _publish_state
        self._last_publish = time.monotonic()
        self._step_rate = RateMeter()
        self._rejected_reported = 0   # commands rejected at the last diagnostics report

        self._joint_state_pub = self.create_publisher(JointState, JOINT_STATES_TOPIC, STATE_QOS)
        self._odom_pub = self.create_publisher(Odometry, ODOM_TOPIC, STATE_QOS) if publish_odom else None
        self._clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self.create_subscription(Float64MultiArray, COMMAND_TOPIC, self._on_command, STATE_QOS)
        self.create_service(Trigger, RESET_SERVICE, self._on_reset)
        self.create_service(Trigger, PUSH_OOD_SERVICE, self._on_push_ood)
        # The bridge owns sim time: its own timers always run on the wall clock.
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        if not self._lockstep:
            self.create_timer(1.0 / rate_hz, self._on_step_timer, clock=wall)
        elif republish_period_s > 0.0:
            self.create_timer(republish_period_s, self._on_republish_timer, clock=wall)
        self.create_timer(diagnostics_period_s, self._publish_diagnostics, clock=wall)

        spawn(self._task, self._sim, self.get_parameter("spawn").value, self._episode_rng)
        # Sim time starts at one dt, not 0: a zero stamp is ROS's "not stamped", which
        # policy_node replaces with the receive time (a real robot's driver that does not stamp).
        self._sim.data.time += self._sim.dt
        self._publish_state()
        self.get_logger().info(
            f"simulating {spec.name} ({'lockstep' if self._lockstep else f'{rate_hz:g} Hz'}, seed {seed}, "
            f"actuators: {', '.join(self._sim.actuator_names)})")

    # --- parameters --------------------------------------------------------------------
    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        reason = refused_choice(_PARAMETERS, parameters)
        return SetParametersResult(successful=reason is None, reason=reason or "")

    # --- commands and stepping ---------------------------------------------------------
    def _on_command(self, msg: Float64MultiArray, info: dict[str, int]) -> None:
        self._received += 1
        try:
            action = self._sim.checked("command", msg.data, self._sim.model.nu)
            answers = answered_stamp(msg)
        except ValueError as error:
            self._rejected += 1
            self._last_rejection = str(error)
            self.get_logger().warning(f"rejected command: {error}", throttle_duration_sec=WARN_THROTTLE_S)
            return
        if not self._lockstep:
            self._held_action = action
            return
        if answers is not None:
            stale = answers != self._state_stamp_ns
        else:
            # Received (local wall clock, 0 where the middleware does not tell) before the
            # latest state went out: it answers an earlier state.
            received_ns = info.get("received_timestamp", 0)
            stale = 0 < received_ns < self._state_published_ns
        if stale:
            self._ignored += 1
            return
        self._step(action)

    def _on_step_timer(self) -> None:
        self._step(self._held_action)

    def _step(self, action: np.ndarray) -> None:
        applied = self._sim.step(action)
        self._saturated += not np.array_equal(applied, action)
        self._steps += 1
        self._publish_state()

    # --- services ----------------------------------------------------------------------
    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        variant = self.get_parameter("spawn").value
        spawn(self._task, self._sim, variant, self._episode_rng)
        self._resets += 1
        response.success = True
        response.message = f"reset {self._task.spec.name} to its {variant} spawn ({self._distribution()})"
        self._after_jump(response.message)
        return response

    def _on_push_ood(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        spawn(self._task, self._sim, "ood", self._push_rng)
        self._pushes += 1
        self._after_jump(f"pushed {self._task.spec.name} into its OOD spawn state")
        response.success = True
        # The pushed state's stamp, so that a client can time what follows in sim time.
        response.message = (f"pushed {self._task.spec.name} into its OOD spawn state ({self._distribution()}) "
                            f"at sim time {self._sim.time:.3f} s")
        return response

    def _distribution(self) -> str:
        inside = self._task.is_in_distribution(self._sim.qpos, self._sim.qvel)
        return "in distribution" if inside else "out of distribution"

    def _after_jump(self, message: str) -> None:
        # A new state gets its own instant: then every state has its own stamp (a republished
        # one keeps its stamp) and /odom pairs with /joint_states by stamp unambiguously.
        self._sim.data.time += self._sim.dt
        # Simulation.reset zeroes the control; the held command belonged to the old state.
        self._held_action = np.zeros(self._sim.model.nu)
        self._publish_state()
        self.get_logger().info(message)

    # --- publishing --------------------------------------------------------------------
    def _publish_state(self) -> None:
        stamp = to_stamp(self._sim.time)
        joint_state, odom = state_messages(self._sim, stamp)
        if self._odom_pub is None:
            odom = None
        self._last_state = (joint_state, odom)
        self._state_stamp_ns = stamp_nanoseconds(stamp)
        self._state_published_ns = time.time_ns()  # the clock of DDS's received_timestamp
        self._send(joint_state, odom)

    def _send(self, joint_state: JointState, odom: Odometry | None) -> None:
        # /odom first: a consumer driven by /joint_states then usually has the matching odom.
        if odom is not None:
            self._odom_pub.publish(odom)
        self._joint_state_pub.publish(joint_state)
        self._clock_pub.publish(ClockMsg(clock=joint_state.header.stamp))
        self._last_publish = time.monotonic()

    def _on_republish_timer(self) -> None:
        # Only when the loop is idle: a fresh state went out less than a period ago otherwise.
        if time.monotonic() - self._last_publish >= 0.9 * self._republish_period_s:
            self._send(*self._last_state)

    def _publish_diagnostics(self) -> None:
        rate = self._step_rate.per_second(self._steps)
        rejecting = self._rejected > self._rejected_reported
        self._rejected_reported = self._rejected
        status = diagnostic_status(
            status_name(self.get_fully_qualified_name(), "simulation"),
            {"task": self._task.spec.name, "lockstep": self._lockstep, "sim_time": self._sim.time,
             "steps": self._steps, "step_rate_hz": round(rate, 3), "commands_received": self._received,
             "commands_rejected": self._rejected, "commands_ignored": self._ignored,
             "commands_saturated": self._saturated,
             "resets": self._resets, "ood_pushes": self._pushes, "last_rejection": self._last_rejection},
            level=DiagnosticStatus.WARN if rejecting else DiagnosticStatus.OK,
            message=f"rejecting commands: {self._last_rejection}" if rejecting else "running",
            hardware_id=self._task.spec.name)
        self._diagnostics_pub.publish(diagnostic_array([status], self.get_clock().now().to_msg()))


def main(args: list[str] | None = None) -> None:
    # run_node's default executor has one thread: every callback reads or steps the one
    # MuJoCo state, and a single thread without locks is also the fastest lockstep loop.
    run_node(NODE_NAME, SimBridgeNode, args=args)


if __name__ == "__main__":
    main()
