"""policy_node: runs a trained SeRO policy, notices OOD states by itself and retrains online.

A ROS shell around ``sero_ros.runtime.recovery.RecoveryLoop`` (the modes, the decision
rule's switch, the episode rules, the transitions and the learner calls): the state
subscriptions, the command publisher, /sero/mode, /sero/set_retraining, /sero/save_checkpoint,
the simulator's reset handshake, staleness and /diagnostics. How it behaves in detail:
docs/DESIGN.md, "policy_node"; its parameters: the README.
"""
from __future__ import annotations

import gc
import sys
import time
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger

from sero_ros.nodes.learner_link import LearnerLink
from sero_ros.nodes.node_support import (WARN_THROTTLE_S, LatencyStats, NodeWarnings, ResetHandshake, StartupError,
                                         StateAssembler, TopicWatch, configure_and_activate, configure_or_refuse,
                                         declare_parameters, destroy_entities, node_save_path, parameter_values,
                                         run_node)
from sero_ros.nodes.parameters import (POLICY_NODE, by_name, refused_choice, detection_settings,
                                       detection_settings_with)
from sero_ros.nodes.ros_conversions import (COMMAND_TOPIC, DIAGNOSTICS_TOPIC, JOINT_STATES_TOPIC, LATCHED_QOS,
                                            MODE_TOPIC, ODOM_TOPIC, SAVE_SERVICE, SET_RETRAINING_SERVICE,
                                            STATE_QOS, UNCERTAINTY_TOPIC, command_msg, diagnostic_array,
                                            diagnostic_status, status_name)
from sero_ros.runtime.assembly import build_recovery
from sero_ros.runtime.episode_log import EpisodeLog
from sero_ros.runtime.recovery import RETRAINING_MODE, TASK_MODE, RobotState, method_name
from sero_ros.runtime.saves import loop_saves, remove_unfinished_saves
from sero_ros.tasks import get_task

NODE_NAME = "policy_node"
_PARAMETERS = by_name(POLICY_NODE)
_RESEND_AFTER_S = 0.2
"""A republished state we already answered gets its command again only if that command went
out this long ago (it was lost); a republication crossing a fresh command is left alone."""


class PolicyNode(LifecycleNode):
    """A managed node: configure loads and checks the checkpoint and builds the loop, activate
    starts control and the learner, deactivate sends one zero command and pauses learning,
    cleanup saves what was learned (``autostart``: configure and activate at start)."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self._ready = self._active = self._learner_started = False
        self._configure_error: str | None = None
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._values = declare_parameters(self, POLICY_NODE)
        # The save service awaits its worker thread: its own callback group keeps the default
        # one (states, timers, the other services) free meanwhile, and the guard condition
        # the worker triggers wakes the executor to finish the reply. Reentrant, so that a
        # second request is answered (refused) while the first save runs, not queued. Both
        # live as long as the node: a request still awaiting its save when a cleanup comes is
        # answered all the same, and one while unconfigured is refused with the reason.
        save_group = ReentrantCallbackGroup()
        self.create_service(Trigger, SAVE_SERVICE, self._on_save, callback_group=save_group)
        self._wake = self.create_guard_condition(lambda: None, callback_group=save_group)
        if self._values["autostart"]:
            configure_and_activate(self, lambda: self._configure_error)

    # --- lifecycle ---------------------------------------------------------------------
    def on_configure(self, state) -> TransitionCallbackReturn:
        self._configure_error = configure_or_refuse(self, self._configure, self._values["autostart"])
        return TransitionCallbackReturn.SUCCESS if self._configure_error is None else TransitionCallbackReturn.FAILURE

    def on_activate(self, state) -> TransitionCallbackReturn:
        self._last_valid_wall = time.monotonic()
        if not self._learner_started:
            self._online.start()
            self._learner_started = True
        self._online.set_enabled(self._loop.mode == RETRAINING_MODE)
        self._active = True
        # Only now: a first mode message means the checkpoint is loaded and the policy acts
        # (sero demo starts its clock on it).
        self._mode_pub.publish(String(data=self._loop.mode))
        self.get_logger().info(f"active ({self._loop.mode})")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._active = False
        if self._last_command is not None:
            self._command_pub.publish(command_msg(np.zeros(self._task.spec.action_size)))   # release the actuators
            self._last_command = None
        self._online.set_enabled(False)   # learning pauses; the transition in progress is dropped
        self._loop.drop_episode()
        self._answered = None
        self.get_logger().info("inactive: one zero command sent, learning paused")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.close()
        destroy_entities(self, self._entities)
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self.close()
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        # As the parameters stand now: a value set while unconfigured (or since a cleanup) counts.
        values = self._values = parameter_values(self, POLICY_NODE)
        p = values.__getitem__
        detection = detection_settings(values)
        self._task = get_task(p("task"))
        spec = self._task.spec
        self._save_path = node_save_path(self, p("save_path"), spec.name, "retrained")
        remove_unfinished_saves(self._save_path, self.get_logger().warning)
        self._episodic = bool(p("reset_service"))
        try:
            self._episode_log = EpisodeLog(Path(p("episode_log"))) if p("episode_log") else None
        except (OSError, ValueError) as error:
            raise StartupError(f"episode_log: {error}") from error
        self._entities, self._link, self._monitor = [], None, None
        try:
            self._build(values, detection, spec)
        except BaseException:
            # A refused configure leaves the node as it found it (unconfigured, nothing on the
            # graph), so that the next configure does not add a second set of everything.
            destroy_entities(self, self._entities)
            for side in (self._link, self._monitor):
                if side is not None:
                    side.close()
            if self._episode_log is not None:
                self._episode_log.close()
            raise
        self._ready = True
        # Everything built so far (torch, the networks, the node) lives as long as the process:
        # out of the collector's sight, a full collection no longer walks it (milliseconds
        # with the GIL held, in whichever thread it strikes).
        gc.freeze()
        self.get_logger().info(
            f"{spec.name}: policy from {self._source}, method {method_name(p('criterion'))} (lambda "
            f"{p('aux_coef')}, c {p('upc_coef')}), rule {detection}, epsilon {p('own_criterion_epsilon')}, "
            f"N={self._loop.estimator.n_samples}, "
            f"{'episodic via ' + p('reset_service') if self._episodic else 'non-episodic'}; "
            f"checkpoints go to {self._save_path}")

    def _build(self, values: dict[str, object], detection, spec) -> None:
        """What ``_configure`` makes: each ROS entity goes into ``_entities`` as it is made."""
        p = values.__getitem__
        entities = self._entities
        self._command_pub = self.create_publisher(Float64MultiArray, COMMAND_TOPIC, STATE_QOS)
        self._mode_pub = self.create_publisher(String, MODE_TOPIC, LATCHED_QOS)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        entities += [self._command_pub, self._mode_pub, self._diagnostics_pub]
        self._warnings = NodeWarnings(self)
        self._link = LearnerLink(self, spec.name) if p("learner") == "remote" else None
        self._loop, self._source = build_recovery(values, detection, save_path=self._save_path, episodic=self._episodic,
                                  episode_log=self._episode_log, on_switch=self._on_switch,
                                  on_learner_error=self._on_learner_error, periodic_save=lambda: self._saves.save("periodic"),
                                  on_save_error=lambda detail: self._warnings.warn(
                                      self._saves.periodic_failed(detail, goes_on="retraining")),
                                  send_transition=self._link.send if self._link is not None else None,
                                  info=self.get_logger().info, warn=self._warnings.warn)
        self._online = self._loop.online
        self._learner_silent = False
        self._nonfinite_reported = 0   # nonfinite_actions at the last diagnostics report
        if self._link is not None:
            self._link.learner = self._online
            self._link.start()
        self._saves = loop_saves(self._loop, self._save_path, p("save_replay"))
        self._save_on_shutdown: bool = p("save_on_shutdown")
        self._stale_timeout_s: float = p("stale_timeout_s")

        # ROS-side state (touched only by this node's single executor thread).
        self._assembler = StateAssembler(spec)
        self._last_sequence: int | None = None
        self._answered: RobotState | None = None
        self._answered_at = 0.0
        self._last_command: Float64MultiArray | None = None
        self._last_valid_wall = time.monotonic()
        self._stale = False
        self._counts = dict(states=0, bad_states=0, commands=0, resent=0, unstamped_states=0, dropped_states=0)
        self._last_bad = ""
        self._last_bad_wall = 0.0
        self._latency = LatencyStats()
        self._compute = LatencyStats()

        entities.append(self.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_joint_state, STATE_QOS))
        if spec.floating_base:
            entities.append(self.create_subscription(Odometry, ODOM_TOPIC, self._on_odom, STATE_QOS))
        self._monitor = TopicWatch(self, UNCERTAINTY_TOPIC)
        entities.append(self.create_service(SetBool, SET_RETRAINING_SERVICE, self._on_set_retraining))
        self._terminal: RobotState | None = None   # the state that ended the episode
        self._buffered: RobotState | None = None   # the state that came during the reset
        spawn = lambda: "ood" if self._loop.mode == RETRAINING_MODE else "normal"  # noqa: E731
        self._reset = (ResetHandshake(self, p("reset_service"), p("sim_node"), p("reset_timeout_s"), spawn,
                                      on_done=self._on_reset_done, warn=self._warnings.warn) if self._episodic else None)
        if self._reset is not None:
            entities += self._reset.entities
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        entities += [self.create_timer(p("diagnostics_period_s"), self._publish_diagnostics, clock=wall),
                     self.create_timer(0.1, self._housekeeping, clock=wall)]
        self._learner_started = False

    # --- parameters --------------------------------------------------------------------
    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Validation beyond the descriptors' types and ranges; changes nothing."""
        reason = refused_choice(_PARAMETERS, parameters)
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
        if self._ready:
            try:
                detection_settings_with(self._loop.detector.settings, parameters)
                self._loop.check_changes({q.name: q.value for q in parameters})
            except (TypeError, ValueError) as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        if not self._ready:
            return
        self._loop.apply_changes({q.name: q.value for q in parameters})
        detection = detection_settings_with(self._loop.detector.settings, parameters)
        if detection is not None:
            self._loop.set_detection(detection)
        self.get_logger().info("parameters set: " + ", ".join(f"{q.name}={q.value}" for q in parameters))

    # --- modes -------------------------------------------------------------------------
    def _on_switch(self, previous: str, mode: str, reason: str) -> None:
        if self._active:   # while inactive, activation publishes the mode reached
            self._mode_pub.publish(String(data=mode))
        self.get_logger().info(f"mode: {previous} -> {mode} ({reason})")

    def _on_set_retraining(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        mode = RETRAINING_MODE if request.data else TASK_MODE
        self._loop.set_mode(mode, f"{SET_RETRAINING_SERVICE} {str(request.data).lower()}")
        if mode == TASK_MODE:
            self._loop.disarm("asked for task mode")
        response.success = True
        response.message = self._loop.mode
        return response

    def _on_learner_error(self, detail: str) -> None:
        # Learner thread: only log and flag; the control thread switches the mode.
        self._loop.learner_failure = detail
        self.get_logger().error(f"learner failed, retraining stops, last good weights kept: {detail}")

    # --- state input -------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState, info: dict) -> None:
        # States the subscription's queue dropped (the node was behind), from the gaps in the
        # publisher's sequence numbers; a number that goes back is a new publisher.
        sequence = info.get("publication_sequence_number")
        if sequence is not None:
            if self._last_sequence is not None and sequence > self._last_sequence + 1:
                self._counts["dropped_states"] += sequence - self._last_sequence - 1
            self._last_sequence = sequence
        self._take(lambda: self._assembler.on_joint_state(msg, info.get("received_timestamp", 0)))

    def _on_odom(self, msg: Odometry) -> None:
        self._take(lambda: self._assembler.on_odom(msg))

    def _take(self, assemble) -> None:
        if not self._active:
            return   # configured but inactive: no command, nothing learned
        started = time.perf_counter()
        try:
            state = assemble()
        except ValueError as error:
            self._reject(str(error))
            return
        if state is None:
            return
        self._counts["states"] += 1
        if not state.stamped:
            self._counts["unstamped_states"] += 1
            if self._counts["unstamped_states"] == 1:
                self._warnings.warn("states arrive unstamped (header stamp 0): each is taken as a new state, "
                                    "stamped with its receive time, and answered with an untagged command")
        # Input is stale when no valid state comes, not while this node held one for the learner;
        # a state the loop refuses (beyond the task's bounds) is none: a sensor stuck there goes
        # stale, and the actuators get the zero command.
        previous, self._last_valid_wall = self._last_valid_wall, time.monotonic()
        if not self._process(state, started):
            self._last_valid_wall = previous
            return
        self._last_valid_wall = time.monotonic()
        if self._stale:
            self._stale = False
            self.get_logger().info("states are back")

    def _process(self, state: RobotState, started: float) -> bool:
        """Answer ``state``; False when it was refused or the control step failed."""
        try:
            return self._on_state(state, started)
        except Exception as error:  # noqa: BLE001 - a bug must not silence the robot for good
            self._warnings.last = f"control step failed: {error!r}"
            self.get_logger().error(self._warnings.last, throttle_duration_sec=WARN_THROTTLE_S)
            return False

    def _reject(self, reason: str) -> None:
        self._counts["bad_states"] += 1
        self._last_bad = reason
        self._last_bad_wall = time.monotonic()
        self.get_logger().warning(f"bad state ignored (no command, nothing stored): {reason}",
                                  throttle_duration_sec=WARN_THROTTLE_S)

    def _on_state(self, state: RobotState, started: float) -> bool:
        last = self._loop.last_state
        if state.same_as(last):
            # A republication (lockstep sim waiting for a command): resend a lost answer.
            if self._answered is last and time.monotonic() - self._answered_at > _RESEND_AFTER_S:
                self._command_pub.publish(self._last_command)
                self._answered_at = time.monotonic()
                self._counts["resent"] += 1
            return True
        if self._reset is not None and self._reset.awaiting:
            if not state.same_as(self._terminal):
                self._buffered = state  # the reset's state, or one racing it: used once the reset answers
            return True
        # (sim_bridge gives a reset or push state a stamp of its own; a command still in flight
        # for the old state is then ignored there, being tagged with the old stamp.)
        answers = state.stamp_ns if state.stamped else None
        result = self._loop.step(state, lambda action: self._send(command_msg(action, answers_stamp_ns=answers),
                                                                  state, started))
        if result.rejected is not None:
            self._reject(result.rejected)
            return False
        if result.episode_over:
            self._terminal, self._buffered = state, None
            self._reset.start()
        return True

    def _send(self, command: Float64MultiArray, state: RobotState, started: float) -> None:
        self._command_pub.publish(command)
        done_ns = time.time_ns()
        self._counts["commands"] += 1
        self._last_command = command
        self._answered = state
        self._answered_at = time.monotonic()
        self._compute.add((time.perf_counter() - started) * 1e3)
        if state.received_ns:
            self._latency.add((done_ns - state.received_ns) * 1e-6)

    def _on_reset_done(self) -> None:
        buffered, self._buffered = self._buffered, None
        if buffered is not None:   # counted and checked when it came
            self._process(buffered, time.perf_counter())

    def _housekeeping(self) -> None:
        if not self._active:
            return
        now = time.monotonic()
        self._loop.check_learner()
        if self._link is not None and self._online.silent() != self._learner_silent:
            self._learner_silent = not self._learner_silent
            if self._learner_silent:
                self._warnings.warn(f"learner_node silent for {self._online.silence_s:g} s: control goes on with "
                                    f"the last good weights (version {self._online.policy_version})")
            else:
                self.get_logger().info("learner_node is back")
        if self._reset is not None:
            self._reset.retry_if_due()
        if not self._stale and now - self._last_valid_wall > self._stale_timeout_s:
            self._stale = True
            self._loop.drop_episode()
            self._answered = None
            if self._last_command is not None:
                # The actuators would hold the last command with no feedback: release them.
                self._command_pub.publish(command_msg(np.zeros(self._task.spec.action_size)))
                self._last_command = None
            self._warnings.warn(f"no valid state for {self._stale_timeout_s} s: zero command, transition "
                                f"in progress dropped, learning pauses until states return")

    # --- checkpoints -------------------------------------------------------------------
    async def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if not self._ready:
            response.success = False
            response.message = "not configured: nothing to save (configure the node first)"
            return response
        done = Future()

        def finished(path: Path | None, error: Exception | None) -> None:   # in the save's thread
            if error is None:
                done.set_result(path)
            else:
                done.set_exception(error)
            self._wake.trigger()

        if not self._saves.in_background("service", finished):
            response.success = False
            response.message = "a save is already running; try again when it has finished"
            return response
        try:
            response.success, response.message = True, f"saved {await done}"
        except Exception as error:  # noqa: BLE001
            response.success, response.message = False, f"save failed: {error}"
        self.get_logger().info(response.message)
        return response

    def close(self) -> None:
        """Stop the learner and save what it learned (cleanup, shutdown, and main at exit);
        nothing when not configured."""
        if not self._ready:
            return
        self._ready = self._active = False
        self._monitor.close()
        self._online.stop()
        if self._link is not None:
            self._link.close()
        self._loop.drop_episode("stopped")   # the steps of a cut episode count (sero demo --resume)
        if self._episode_log is not None:
            self._episode_log.close()
        # Beside a remote learner the save is the acting policy: last good weights that acted finite.
        if said := self._saves.save_at_shutdown(self._save_on_shutdown):
            print(f"{NODE_NAME}: {said}", flush=True)

    # --- diagnostics -------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        loop = self._loop
        values = {
            **loop.status(), **self._counts, "unpaired_states": self._assembler.unpaired,
            "awaiting_reset": self._reset is not None and self._reset.awaiting,
            "resets": self._reset.resets if self._reset is not None else 0,
            "stale": self._stale, "state_age_s": round(now - self._last_valid_wall, 3),
            "monitor_uncertainty_distance": round(self._monitor.value, 6),
            "monitor_age_s": round(now - self._monitor.wall, 3) if self._monitor.wall else "never",
            **{f"latency_{k}": v for k, v in self._latency.percentiles().items()},
            **{f"compute_{k}": v for k, v in self._compute.percentiles().items()},
            "save_failures": self._saves.periodic_failures, "last_save": self._saves.last,
            "last_bad_state": self._last_bad, "last_warning": self._warnings.last,
            "learner": "remote" if self._link is not None else "local",
        }
        if self._link is not None:
            values.update(self._online.counts, learner_silent=self._learner_silent,
                          last_weights_refusal=self._online.last_refusal)
        error = values["last_error"]
        fell_back = values["nonfinite_actions"] > self._nonfinite_reported   # since the last report
        self._nonfinite_reported = values["nonfinite_actions"]
        if error:
            level, message = DiagnosticStatus.ERROR, f"learner failed: {error}"
        elif fell_back:
            level, message = DiagnosticStatus.ERROR, (f"{loop.mode}; the learned policy's actions come out "
                                                      "non-finite: the trained policy acts instead")
        elif self._counts["bad_states"] and now - self._last_bad_wall < 2 * WARN_THROTTLE_S:
            level, message = DiagnosticStatus.ERROR, f"bad states: {self._last_bad}"
        elif self._saves.failure is not None:
            level, message = DiagnosticStatus.WARN, f"{loop.mode}; {self._saves.failure}"
        elif self._stale:
            level, message = DiagnosticStatus.WARN, f"no valid state for {now - self._last_valid_wall:.1f} s"
        elif self._learner_silent:
            level, message = DiagnosticStatus.WARN, (f"{loop.mode}; learner_node silent: acting with the weights "
                                                     f"of version {self._online.policy_version}")
        elif self._monitor.wall is not None and now - self._monitor.wall > self._stale_timeout_s:
            level, message = DiagnosticStatus.WARN, (
                f"{loop.mode}; {UNCERTAINTY_TOPIC} silent for {now - self._monitor.wall:.1f} s "
                f"(the monitor's d^u is stale; this node uses its own)")
        else:
            level, message = DiagnosticStatus.OK, loop.mode
        status = diagnostic_status(status_name(self.get_fully_qualified_name(), "control"), values, level=level, message=message,
                                   hardware_id=self._task.spec.name)
        self._diagnostics_pub.publish(diagnostic_array([status], self.get_clock().now().to_msg()))


_GIL_SWITCH_INTERVAL_S = 0.0005
"""The learner thread runs Python between its torch ops; a state callback that wants the GIL
meanwhile waits up to the switch interval (CPython's default: 5 ms) before the interpreter
forces a hand-over. A shorter interval bounds that wait well below a control period."""


def main(args: list[str] | None = None) -> None:
    sys.setswitchinterval(_GIL_SWITCH_INTERVAL_S)
    run_node(NODE_NAME, PolicyNode, args=args)


if __name__ == "__main__":
    main()
