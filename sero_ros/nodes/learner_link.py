"""policy_node's link to learner_node (``learner: remote``): transitions out, weights and
progress in, for a ``runtime.remote.RemoteLearner``.

The subscriptions live in a side node (``node_support.SideNode``), ``<owner>_learner_link``:
a lock-step state that waits for the learner's acknowledgement (``sync_updates``) blocks the
owner's executor, and decoding a weights payload (300 kB for HalfCheetah) stays off the
control thread. Publishing the transitions from the control thread is thread-safe.
"""
from __future__ import annotations

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, UInt8MultiArray

from sero_ros.core.wire import WireError, decode_progress, transition_label
from sero_ros.nodes.node_support import WARN_THROTTLE_S, SideNode
from sero_ros.nodes.ros_conversions import (LATCHED_QOS, PROGRESS_TOPIC, TRANSITIONS_QOS, TRANSITIONS_TOPIC,
                                            WEIGHTS_TOPIC, array_label, array_msg)
from sero_ros.runtime.remote import RemoteLearner


class LearnerLink:
    def __init__(self, owner: Node, task: str):
        self.learner: RemoteLearner | None = None
        """Set once the loop is built (it needs ``send`` first)."""
        self._owner = owner
        self._label = transition_label(task)
        self._side = SideNode(owner, "learner_link", "learner link")
        node = self._side.node
        self._transitions = node.create_publisher(
            Float64MultiArray, owner.resolve_topic_name(TRANSITIONS_TOPIC), TRANSITIONS_QOS)
        node.create_subscription(UInt8MultiArray, owner.resolve_topic_name(WEIGHTS_TOPIC),
                              self._on_weights, LATCHED_QOS)
        node.create_subscription(Float64MultiArray, owner.resolve_topic_name(PROGRESS_TOPIC),
                              self._on_progress, TRANSITIONS_QOS)

    def start(self) -> None:
        self._side.start()

    def send(self, values: np.ndarray) -> None:
        """Publish one transition (core.wire's layout); from the control thread."""
        self._transitions.publish(array_msg(values, self._label))

    def _on_weights(self, msg: UInt8MultiArray) -> None:
        if self.learner is None:
            return
        try:
            self.learner.on_weights(msg.data.tobytes() if hasattr(msg.data, "tobytes") else bytes(msg.data))
        except WireError as error:
            self._owner.get_logger().warning(f"weights refused, the acting policy kept: {error}",
                                             throttle_duration_sec=WARN_THROTTLE_S)

    def _on_progress(self, msg: Float64MultiArray) -> None:
        if self.learner is None:
            return
        try:
            self.learner.on_progress(decode_progress(msg.data, array_label(msg)))
        except WireError as error:
            self.learner.counts["progress_refused"] += 1
            self._owner.get_logger().warning(f"learner progress refused: {error}", throttle_duration_sec=WARN_THROTTLE_S)

    def close(self) -> None:
        self._side.close()
