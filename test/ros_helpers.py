"""Test helpers for real ROS processes: start a node as a subprocess, talk to it with rclpy.

Every ``RosClient`` from ``free_domain_client`` has a ROS domain of its own, and the nodes
started for it run there: tests of other modules, or other people's tests on this machine,
do not hear each other. The fixtures in ``conftest.py`` wire these together::

    def test_something(ros: RosClient, launch) -> None:
        sim = launch("sim_bridge.sim_bridge_node", task="ant")
        states = ros.inbox(JointState, "/joint_states")
        first = states.wait(timeout=10.0)          # the first state (or a TimeoutError)
        ros.publish(Float64MultiArray, "/effort_controller/commands", command_msg([0.0] * 8))
        assert sim.stop(signal.SIGINT) == 0
"""
from __future__ import annotations

import itertools
import os
import tempfile
import zlib
from pathlib import Path
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile

from sero_ros.nodes.ros_conversions import STATE_QOS
from sero_ros.resources import MAX_ROS_DOMAIN_ID
from sero_ros.tools.graph import GraphProbe
from sero_ros.tools.processes import DEMO_DOMAIN_IDS, use_fast_discovery

Message = TypeVar("Message")

# This process and the nodes it starts announce themselves every 0.2 s (the tools' profile):
# with Fast DDS's default, a node started by a test was often discovered up to 3 s late.
use_fast_discovery(Path(tempfile.mkdtemp(prefix="sero_ros_tests_")))

_next_domain = itertools.count(zlib.crc32(str(os.getpid()).encode()))
# Under pytest-xdist each worker has ids of its own (every n-th): the quiet-domain probe
# cannot be relied on to hear another worker's nodes in time on a busy machine.
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw"))
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
_DOMAIN_IDS = [domain for domain in range(1, MAX_ROS_DOMAIN_ID + 1)
               if domain not in DEMO_DOMAIN_IDS and domain % _WORKERS == _WORKER]


def free_domain_client(name: str = "test_client", probe_s: float = 0.2, attempts: int = 10) -> RosClient:
    """A RosClient on a ROS domain of its own: ids are handed out in turn from a start
    that depends on this process's id (no two clients of one test run share one), outside
    the domains of a demo running on this machine, and an id on which other nodes are
    already heard within ``probe_s`` (someone else's tests) is skipped."""
    for _ in range(attempts):
        domain_id = _DOMAIN_IDS[next(_next_domain) % len(_DOMAIN_IDS)]
        client = RosClient(domain_id, f"{name}_{domain_id}")  # rosout wants one name per node
        client.spin_for(probe_s)
        if not client.others_heard():
            return client
        client.close()
    raise RuntimeError(f"no quiet ROS domain found in {attempts} tries")


def free_domain_id() -> int:
    """A domain id of this test process's own (as ``free_domain_client``), for a tool that
    opens the domain itself (``sero bench ros --domain-id``)."""
    client = free_domain_client("domain_probe")
    client.close()
    return client.domain_id


class Inbox(Generic[Message]):
    """Every message received on one topic, in arrival order (``messages``)."""

    def __init__(self, client: RosClient, msg_type: type[Message], topic: str, qos: QoSProfile | int) -> None:
        self._client = client
        self.topic = topic
        self.messages: list[Message] = []
        client.node.create_subscription(msg_type, topic, self.messages.append, qos)

    def __len__(self) -> int:
        return len(self.messages)

    def wait(self, predicate: Callable[[Message], bool] = lambda msg: True, *, after: int = 0,
             timeout: float = 5.0) -> Message:
        """The first message at index >= ``after`` that satisfies ``predicate``, spinning until
        one arrives; TimeoutError after ``timeout`` seconds. Pass ``after=len(inbox)`` to
        wait for a message that has not arrived yet."""
        found: list[Message] = []
        scanned = after

        def arrived() -> bool:
            nonlocal scanned
            for msg in self.messages[scanned:]:
                scanned += 1
                if predicate(msg):
                    found.append(msg)
                    return True
            return False

        self._client.spin_until(arrived, timeout, f"a matching message on {self.topic}")
        return found[0]


class RosClient(GraphProbe):
    """The test's side of the graph (``GraphProbe``): inboxes and publishers on top."""

    def __init__(self, domain_id: int, name: str = "test_client") -> None:
        super().__init__(domain_id, name)
        self._publishers: dict[str, Publisher] = {}

    def inbox(self, msg_type: type[Message], topic: str, qos: QoSProfile | int = STATE_QOS) -> Inbox[Message]:
        return Inbox(self, msg_type, topic, qos)

    def publisher(self, msg_type: type, topic: str, qos: QoSProfile | int = STATE_QOS,
                  timeout: float = 60.0) -> Publisher:
        """The client's publisher on ``topic`` (made once), after a subscriber has matched it:
        a message published earlier would reach no one. ``timeout`` allows for a node that is
        still starting (torch, the checkpoint: tens of seconds on a busy machine)."""
        publisher = self._publishers.get(topic)
        if publisher is None:
            publisher = self._publishers[topic] = self.node.create_publisher(msg_type, topic, qos)
        self.spin_until(lambda: publisher.get_subscription_count() > 0, timeout, f"subscriber of {topic}")
        return publisher

    def publish(self, msg_type: type, topic: str, msg: Any, qos: QoSProfile | int = STATE_QOS) -> None:
        self.publisher(msg_type, topic, qos).publish(msg)

    def topic_types(self) -> dict[str, list[str]]:
        return dict(self.node.get_topic_names_and_types())
