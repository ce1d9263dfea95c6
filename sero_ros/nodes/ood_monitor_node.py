"""ood_monitor_node: the uncertainty distance d^u of every robot state, and an OOD flag.

Loads a checkpoint (pi_org: its frozen ``policy_org`` when it has one, else its policy;
and sigma_max), rebuilds the policy's observation from /joint_states (+ /odom for a
floating base) with the task definition and publishes, for every state received:

- /sero/uncertainty_distance (std_msgs/Float32): d^u in [0, 1] (N MC-dropout passes);
- /sero/is_ood (std_msgs/Bool): the decision rule's flag (core.detection, the same rule as
  policy_node's automatic switch): d^u smoothed over ``ood_smoothing_states``, above
  ``uncertainty_threshold`` for ``ood_confirm_states`` states in a row to rise, below
  threshold - ``hysteresis`` to fall.

A state that cannot be used (missing joints, wrong lengths, NaN/inf) gets no d^u: it is
counted, named in a throttled warning and reported as ERROR on /diagnostics.
No valid state for ``stale_timeout_s`` while active (the robot or the simulator is gone, or
never came): logged once, reported as WARN on /diagnostics (``stale``, ``state_age_s``)
until states return; nothing is published meanwhile, since there is nothing to measure.
Inactive, the node takes no state and reports OK "inactive".
The rule's parameters and ``mc_samples`` can be changed at run time (``ros2 param set``).
"""
from __future__ import annotations

import time

import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.experimental import EventsExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float32

from sero_ros.core.agent import load_for_task
from sero_ros.core.detection import OodDetector
from sero_ros.core.rates import RateMeter
from sero_ros.nodes.node_support import (EVERY_STATE_QOS, WARN_THROTTLE_S, StateAssembler,
                                         configure_and_activate, configure_or_refuse, declare_parameters,
                                         destroy_entities, parameter_values, run_node)
from sero_ros.nodes.parameters import (OOD_MONITOR_NODE, by_name, refused_choice, detection_settings,
                                       detection_settings_with)
from sero_ros.nodes.ros_conversions import (DIAGNOSTICS_TOPIC, IS_OOD_TOPIC, JOINT_STATES_TOPIC,
                                            ODOM_TOPIC, UNCERTAINTY_TOPIC, diagnostic_array,
                                            diagnostic_status, status_name)
from sero_ros.resources import checkpoint_or_shipped
from sero_ros.runtime.recovery import RobotState
from sero_ros.tasks import get_task

NODE_NAME = "ood_monitor_node"
_PARAMETERS = by_name(OOD_MONITOR_NODE)


class OodMonitorNode(LifecycleNode):
    """A managed node: configure loads and checks the checkpoint, activate starts publishing
    d^u, deactivate stops it, cleanup lets the checkpoint go (``autostart``: all at start)."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self._ready = False   # configured: the rule and the estimator exist
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._values = declare_parameters(self, OOD_MONITOR_NODE)
        self._active = False
        self._configure_error: str | None = None
        if self._values["autostart"]:
            configure_and_activate(self, lambda: self._configure_error)

    def on_configure(self, state) -> TransitionCallbackReturn:
        self._configure_error = configure_or_refuse(self, self._configure, self._values["autostart"])
        return TransitionCallbackReturn.SUCCESS if self._configure_error is None else TransitionCallbackReturn.FAILURE

    def on_activate(self, state) -> TransitionCallbackReturn:
        self._active = True
        # Staleness counts from here: a monitor that never gets a state is stale too.
        self._last_state_wall = time.monotonic()
        self._stale = False
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._active = False
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._ready = False
        destroy_entities(self, self._entities)
        del self._flag, self._estimator   # the checkpoint goes
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        # As the parameters stand now: a value set while unconfigured (or since a cleanup) counts.
        self._values = parameter_values(self, OOD_MONITOR_NODE)
        settings = detection_settings(self._values)
        value = self._values.__getitem__
        torch.set_num_threads(value("torch_threads"))
        self._task = get_task(value("task"))
        spec = self._task.spec
        checkpoint = checkpoint_or_shipped(value("checkpoint"), spec.name)
        agent, header = load_for_task(checkpoint, spec.name)
        self._estimator = agent.uncertainty_estimator()
        self._estimator.n_samples = value("mc_samples")
        self._flag = OodDetector(settings)
        self._assembler = StateAssembler(spec)

        self._states = self._published = self._bad = 0
        self._last_error = ""
        self._last_bad_wall = 0.0
        self._last_distance = float("nan")
        self._max_distance = 0.0
        self._ood_count = 0
        self._publish_rate = RateMeter()
        self._stale_timeout_s: float = value("stale_timeout_s")
        self._last_state_wall = 0.0   # set at activation, then at each valid state
        self._stale = False

        self._distance_pub = self.create_publisher(Float32, UNCERTAINTY_TOPIC, EVERY_STATE_QOS)
        self._ood_pub = self.create_publisher(Bool, IS_OOD_TOPIC, EVERY_STATE_QOS) if value("publish_is_ood") else None
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self._entities = [self._distance_pub, self._diagnostics_pub, *([self._ood_pub] if self._ood_pub else []),
                          self.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_joint_state,
                                                   EVERY_STATE_QOS),
                          self.create_timer(value("diagnostics_period_s"), self._publish_diagnostics,
                                            clock=Clock(clock_type=ClockType.STEADY_TIME))]
        if spec.floating_base:
            self._entities.append(self.create_subscription(Odometry, ODOM_TOPIC, self._on_odom, EVERY_STATE_QOS))
        self.get_logger().info(
            f"monitoring {spec.name} with {checkpoint} ({header.method}, {header.training_steps} training "
            f"steps), N={self._estimator.n_samples}, rule {self._flag.settings}")
        self._ready = True

    # --- parameters --------------------------------------------------------------------
    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Validation beyond the descriptors' types and ranges; changes nothing."""
        reason = refused_choice(_PARAMETERS, parameters)
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
        if self._ready:
            try:
                detection_settings_with(self._flag.settings, parameters)
            except ValueError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        # Unconfigured (the startup values too): the next configure reads the parameters.
        if not self._ready:
            return
        settings = detection_settings_with(self._flag.settings, parameters)
        if settings is not None:
            self._flag.configure(settings)
        for parameter in parameters:
            if parameter.name == "mc_samples":
                self._estimator.n_samples = parameter.value

    # --- states ------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        if self._active:
            self._take(lambda: self._assembler.on_joint_state(msg))

    def _on_odom(self, msg: Odometry) -> None:
        if self._active:
            self._take(lambda: self._assembler.on_odom(msg))

    def _take(self, assemble) -> None:
        try:
            state = assemble()
        except ValueError as error:
            self._reject(str(error))
            return
        if state is not None:
            self._on_state(state)

    def _reject(self, reason: str) -> None:
        self._bad += 1
        self._last_error = reason
        self._last_bad_wall = time.monotonic()
        self.get_logger().warning(f"bad state, no d^u published: {reason}",
                                  throttle_duration_sec=WARN_THROTTLE_S)

    def _on_state(self, state: RobotState) -> None:
        self._states += 1
        try:
            obs = self._task.checked_observation(state.qpos, state.qvel)
        except ValueError as error:
            self._reject(str(error))   # no valid state: a sensor stuck beyond the bounds goes stale
            return
        self._last_state_wall = time.monotonic()
        if self._stale:
            self._stale = False
            self.get_logger().info("states are back")
        distance = self._estimator.state_distance(obs, on_nonfinite=self._on_nonfinite)
        self._last_distance = distance
        self._max_distance = max(self._max_distance, distance)
        self._distance_pub.publish(Float32(data=distance))
        ood = self._flag.update(distance)
        self._ood_count += ood
        if self._ood_pub is not None:
            self._ood_pub.publish(Bool(data=ood))
        self._published += 1

    def _on_nonfinite(self, message: str) -> None:
        self.get_logger().error(message, throttle_duration_sec=WARN_THROTTLE_S)

    # --- diagnostics -------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        rate = self._publish_rate.per_second(self._published)
        recent_error = self._bad and now - self._last_bad_wall < 2.0 * WARN_THROTTLE_S
        age = now - self._last_state_wall
        if self._active and age > self._stale_timeout_s and not self._stale:
            self._stale = True
            self.get_logger().warning(f"no valid state for {age:.1f} s: no d^u until states return")
        if not self._active:   # states are not taken while inactive: none is missed
            level, message = DiagnosticStatus.OK, "inactive"
        elif recent_error:
            level, message = DiagnosticStatus.ERROR, f"bad states: {self._last_error}"
        elif self._stale:
            level, message = DiagnosticStatus.WARN, f"no valid state for {age:.1f} s"
        elif self._flag.is_ood:
            level, message = DiagnosticStatus.WARN, "robot is out of distribution"
        else:
            level, message = DiagnosticStatus.OK, "in distribution" if self._published else "waiting for states"
        status = diagnostic_status(
            status_name(self.get_fully_qualified_name(), "uncertainty"), {
                "task": self._task.spec.name, "states": self._states, "published": self._published,
                "rate_hz": round(rate, 3), "uncertainty_distance": round(self._last_distance, 6),
                "max_uncertainty_distance": round(self._max_distance, 6), "is_ood": self._flag.is_ood,
                "ood_states": self._ood_count, "threshold": self._flag.settings.threshold,
                "hysteresis": self._flag.settings.hysteresis, "confirm_states": self._flag.settings.confirm_states,
                "smoothing_states": self._flag.settings.smoothing_states, "mc_samples": self._estimator.n_samples,
                "bad_states": self._bad, "unpaired_states": self._assembler.unpaired,
                "nonfinite_distances": self._estimator.nonfinite_distances,
                "last_error": self._last_error, "stale": self._stale,
                "state_age_s": round(age, 3) if self._active else "inactive"},
            level=level, message=message, hardware_id=self._task.spec.name)
        self._diagnostics_pub.publish(diagnostic_array([status], self.get_clock().now().to_msg()))


def main(args: list[str] | None = None) -> None:
    # rclpy's C++ executor: about 30 % less CPU per state here than the Python one (1.3-1.5
    # against 2.0 ms in `sero bench ros`). This node uses none of what it lacks (guard
    # conditions, message info, coroutine callbacks); policy_node and sim_bridge do.
    run_node(NODE_NAME, OodMonitorNode, executor_factory=EventsExecutor, args=args)


if __name__ == "__main__":
    main()
