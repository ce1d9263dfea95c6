"""learner_node: the SeRO learner as a node of its own, for policy nodes with ``learner: remote``.

It takes the transitions of one or more policy nodes of the same task (``robots``) into one
replay buffer, runs the learner exactly as policy_node's thread does (core.online: the same
updates, one per stored transition by default, ``sync_updates`` for a lock-step simulation),
sends the improved weights to every robot every ``publish_every_updates`` updates, and saves
its full state (periodic, atomic, ``resume``). The wire format (core.wire) and the exchange:
docs/DESIGN.md, "The learner over DDS"; its parameters: the README.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, UInt8MultiArray

from sero_ros.core.networks import GaussianPolicy
from sero_ros.core.wire import (LearnerProgress, PROGRESS_LABEL, WeightsHeader, WireError, decode_transition,
                                encode_progress, encode_weights)
from sero_ros.nodes.node_support import (WARN_THROTTLE_S, LatencyStats, NodeWarnings, declare_parameters,
                                         node_save_path, run_node)
from sero_ros.nodes.parameters import LEARNER_NODE, by_name, refused_choice
from sero_ros.nodes.ros_conversions import (DIAGNOSTICS_TOPIC, LATCHED_QOS, PROGRESS_TOPIC, TRANSITIONS_QOS,
                                            TRANSITIONS_TOPIC, WEIGHTS_TOPIC, array_label, array_msg,
                                            diagnostic_array, diagnostic_status, status_name)
from sero_ros.runtime.assembly import build_learner
from sero_ros.runtime.recovery import apply_learner_changes, check_learner_changes, method_name
from sero_ros.runtime.saves import CheckpointSaves, remove_unfinished_saves
from sero_ros.tasks import get_task

NODE_NAME = "learner_node"
_PARAMETERS = by_name(LEARNER_NODE)


@dataclass
class _Robot:
    """One policy node this learner serves."""

    name: str
    """Its namespace as given in ``robots``; ``own`` for this node's own (``''``, the default)."""
    weights_pub: object
    progress_pub: object
    last_sequence: int = 0
    counts: dict = field(default_factory=lambda: dict(transitions=0, refused=0, lost=0, restarts=0))


class LearnerNode(Node):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self._ready = False
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._values = values = declare_parameters(self, LEARNER_NODE)
        spec = get_task(values["task"]).spec
        self._spec = spec
        self._sync: bool = values["sync_updates"]
        self._save_path = node_save_path(self, values["save_path"], spec.name, "learner")
        remove_unfinished_saves(self._save_path, self.get_logger().warning)
        self._counts = dict(refused=0, weights_published=0)
        self._last_refusal = ""
        self._warnings = NodeWarnings(self)
        self._publish_cost = LatencyStats()
        self._weights_bytes = 0
        self._robots: list[_Robot] = []
        # 'r1', '/r1' and 'r1/' are one namespace: listed twice, its transitions would be stored twice.
        names = [name.strip("/") for name in values["robots"]]
        if len(set(names)) != len(names):
            raise ValueError(f"robots lists a namespace twice: {list(values['robots'])}")
        self._prefixes = [f"{name}/" if name else "" for name in names]
        for name, prefix in zip(names, self._prefixes):
            robot = _Robot(name or "own",
                           self.create_publisher(UInt8MultiArray, prefix + WEIGHTS_TOPIC, LATCHED_QOS),
                           self.create_publisher(Float64MultiArray, prefix + PROGRESS_TOPIC, TRANSITIONS_QOS))
            self.create_subscription(Float64MultiArray, prefix + TRANSITIONS_TOPIC,
                                     lambda msg, robot=robot: self._on_transition(robot, msg), TRANSITIONS_QOS)
            self._robots.append(robot)
        self._online, source = build_learner(
            values, self._save_path, on_learner_error=self._on_learner_error,
            periodic_save=lambda: self._saves.save("periodic"),
            on_save_error=lambda detail: self._warnings.warn(self._saves.periodic_failed(detail)),
            on_publish=self._publish_weights)
        # The policy nodes clip their actions to the checkpoint's range (runtime.assembly.build_recovery).
        self._action_low, self._action_high = self._online.agent.spec.action_bounds()
        self._saves = CheckpointSaves(self._online, self._save_path, values["save_replay"], lambda: (
            method_name(self._values["criterion"]), {"online": True, "learner_node": True,
                                                     "robots": [robot.name for robot in self._robots]}))
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(values["progress_period_s"], self._heartbeat, clock=wall)
        self.create_timer(values["diagnostics_period_s"], self._publish_diagnostics, clock=wall)
        self._publish_weights(self._online.acting_policy, self._online.policy_version)   # a late policy gets these
        self._online.start()
        self._online.set_enabled(True)   # credit comes only with transitions: idle until they do
        self._ready = True
        config = self._online.config
        topics = ", ".join(self.resolve_topic_name(prefix + TRANSITIONS_TOPIC) for prefix in self._prefixes)
        self.get_logger().info(
            f"{spec.name}: learning from {source}, method {method_name(values['criterion'])} (lambda "
            f"{config.aux_coef}, c {config.upc_coef}), from {topics}"
            f"{', in sync with the policies' if self._sync else ''}; saves go to {self._save_path}")

    # --- transitions in, progress out ----------------------------------------------------
    def _on_transition(self, robot: _Robot, msg: Float64MultiArray) -> None:
        try:
            transition = decode_transition(msg.data, array_label(msg), self._spec.name, self._spec.obs_size,
                                           self._spec.action_size, action_low=self._action_low,
                                           action_high=self._action_high, value_bound=self._spec.state_bound)
        except WireError as error:
            self._refuse(robot, error)
            if error.sequence is None:   # not readable as this robot's transition: nothing to acknowledge
                return
            self._follow(robot, error.sequence)
        else:
            self._follow(robot, transition.sequence)
            try:
                self._online.add_transition(transition.obs, transition.action, transition.next_obs,
                                            transition.task_reward, transition.terminated,
                                            transition.in_distribution, transition.uncertainty,
                                            transition.next_uncertainty)
                robot.counts["transitions"] += 1
            except ValueError as error:   # the replay buffer refused it
                self._refuse(robot, error)
        if self._sync:
            # Acknowledged (stored or refused) once the update owed for it has begun (or the wait
            # timed out): the lock-step policy waits for that. Otherwise progress goes out with
            # the heartbeat only.
            self._online.wait_until_caught_up()
            self._send_progress(robot)

    def _follow(self, robot: _Robot, sequence: int) -> None:
        """Take ``sequence`` as the robot's last, a refused one's too (the next is then no loss)."""
        if sequence <= robot.last_sequence:
            # Numbering from the start again: the policy node restarted.
            robot.counts["restarts"] += 1
        elif robot.last_sequence:
            robot.counts["lost"] += sequence - robot.last_sequence - 1
        robot.last_sequence = sequence

    def _refuse(self, robot: _Robot, error: ValueError) -> None:
        robot.counts["refused"] += 1
        self._counts["refused"] += 1
        self._last_refusal = f"{robot.name}: {error}"
        self.get_logger().warning(f"transition refused, not stored: {self._last_refusal}",
                                  throttle_duration_sec=WARN_THROTTLE_S)

    def _send_progress(self, robot: _Robot) -> None:
        online = self._online
        robot.progress_pub.publish(array_msg(encode_progress(LearnerProgress(
            robot.last_sequence, online.buffer_size, online.updates, online.policy_version,
            online.agent.learner.alpha, online.error is not None)), PROGRESS_LABEL))

    def _heartbeat(self) -> None:
        for robot in self._robots:
            self._send_progress(robot)

    # --- weights out (the learner thread) ------------------------------------------------
    def _publish_weights(self, policy: GaussianPolicy, version: int) -> None:
        started = time.perf_counter()
        try:
            payload = encode_weights(policy, WeightsHeader(
                self._spec.name, self._spec.obs_size, self._spec.action_size, policy.hidden_size, version,
                self._online.updates))
            msg = UInt8MultiArray()
            msg.data = payload
            for robot in self._robots:
                robot.weights_pub.publish(msg)
        except Exception as error:  # noqa: BLE001 - a failed send is no learner failure; the next one may go
            self._warnings.warn(f"weights of version {version} not sent: {error!r}")
            return
        self._publish_cost.add((time.perf_counter() - started) * 1e3)
        self._weights_bytes = len(payload)
        self._counts["weights_published"] += 1

    # --- parameters ----------------------------------------------------------------------
    def _check_parameters(self, parameters) -> SetParametersResult:
        reason = refused_choice(_PARAMETERS, parameters)
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
        if self._ready:
            try:
                check_learner_changes(self._online, {q.name: q.value for q in parameters})
            except (TypeError, ValueError) as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters) -> None:
        if not self._ready:
            return
        changes = {q.name: q.value for q in parameters}
        self._values.update(changes)
        apply_learner_changes(self._online, changes)
        self.get_logger().info("parameters set: " + ", ".join(f"{q.name}={q.value}" for q in parameters))

    # --- failures, saves, diagnostics ----------------------------------------------------
    def _on_learner_error(self, detail: str) -> None:
        # The learner thread: learning stops, the last good weights stay published (and saved:
        # a failed learner's state is never written); a restart with resume goes on from there.
        # The progress messages say so from now on (the policy nodes end retraining).
        self.get_logger().error(f"learner failed, learning stops, last good weights kept: {detail}")

    def _publish_diagnostics(self) -> None:
        stats = self._online.stats()
        values = {
            "task": self._spec.name, "method": method_name(self._values["criterion"]), **stats.as_values(),
            **self._counts, "save_failures": self._saves.periodic_failures, "weights_bytes": self._weights_bytes,
            **{f"weights_publish_ms_{k}": v for k, v in self._publish_cost.percentiles().items()},
            **{f"{robot.name}.{key}": value for robot in self._robots for key, value in robot.counts.items()},
            "last_save": self._saves.last, "last_refusal": self._last_refusal, "last_warning": self._warnings.last,
        }
        if stats.error:
            level, message = DiagnosticStatus.ERROR, f"learner failed: {stats.error}"
        elif self._saves.failure is not None:
            level, message = DiagnosticStatus.WARN, self._saves.failure
        else:
            level, message = DiagnosticStatus.OK, f"{stats.buffer_size} transitions, {stats.updates} updates"
        status = diagnostic_status(status_name(self.get_fully_qualified_name(), "learner"), values, level=level,
                                   message=message, hardware_id=self._spec.name)
        self._diagnostics_pub.publish(diagnostic_array([status], self.get_clock().now().to_msg()))

    def close(self) -> None:
        """Stop learning and save what was learned since the last save (main at exit)."""
        if not self._ready:
            return
        self._ready = False
        self._online.stop()
        if said := self._saves.save_at_shutdown(self._values["save_on_shutdown"]):
            print(f"{NODE_NAME}: {said}", flush=True)


def main(args: list[str] | None = None) -> None:
    run_node(NODE_NAME, LearnerNode, args=args)


if __name__ == "__main__":
    main()
