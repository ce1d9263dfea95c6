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

import atexit
import itertools
import os
import signal
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions

from sero_ros.nodes.ros_conversions import STATE_QOS
from sero_ros.resources import parameter_arguments

Message = TypeVar("Message")

# Fast DDS announces a new participant a few times at startup and then every 3 s; on this
# machine the startup announcements are often missed, so a node started by a test was
# discovered up to 3 s late. Tests announce every 0.2 s instead: this process and the nodes
# it starts (they inherit the environment) load this default profile.
_FAST_DISCOVERY_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="sero_ros_tests" is_default_profile="true">
    <rtps><builtin><discovery_config>
      <leaseAnnouncement><sec>0</sec><nanosec>200000000</nanosec></leaseAnnouncement>
    </discovery_config></builtin></rtps>
  </participant>
</profiles>
"""
if "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ:
    _profile = tempfile.NamedTemporaryFile("w", prefix="sero_ros_fastdds_", suffix=".xml", delete=False)
    _profile.write(_FAST_DISCOVERY_PROFILE)
    _profile.close()
    atexit.register(os.unlink, _profile.name)
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = _profile.name

_MAX_DOMAIN_ID = 232  # the highest id Fast DDS's default port mapping allows
_next_domain = itertools.count(zlib.crc32(str(os.getpid()).encode()))


def free_domain_client(name: str = "test_client", probe_s: float = 0.2, attempts: int = 10) -> RosClient:
    """A RosClient on a ROS domain of its own: ids are handed out in turn from a start
    that depends on this process's id (no two clients of one test run share one), and an
    id on which other nodes are already heard within ``probe_s`` (someone else's tests on
    this machine) is skipped."""
    for _ in range(attempts):
        domain_id = 1 + next(_next_domain) % _MAX_DOMAIN_ID
        client = RosClient(domain_id, f"{name}_{domain_id}")  # rosout wants one name per node
        client.spin_for(probe_s)
        if len(client.node.get_node_names()) <= 1:
            return client
        client.close()
    raise RuntimeError(f"no quiet ROS domain found in {attempts} tries")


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


class RosClient:
    """The test's side of the graph: its own rclpy context, node and executor on one domain."""

    def __init__(self, domain_id: int, name: str = "test_client") -> None:
        self.domain_id = domain_id
        self.context = Context()
        # No signal handlers: Ctrl-C must still stop pytest.
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._publishers: dict[str, Publisher] = {}

    def spin_until(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        """Process callbacks until ``condition()`` is true; TimeoutError naming ``what``."""
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {what} within {timeout} s")
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        """Process callbacks for ``seconds`` (to show that something does not happen)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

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

    def call(self, srv_type: type, name: str, request: Any = None, timeout: float = 10.0) -> Any:
        """Call a service and return its response; TimeoutError if it is absent or silent."""
        client = self.node.create_client(srv_type, name)
        try:
            self.spin_until(client.service_is_ready, timeout, f"service {name}")
            future = client.call_async(srv_type.Request() if request is None else request)
            self.spin_until(future.done, timeout, f"response from {name}")
            return future.result()
        finally:
            self.node.destroy_client(client)

    def topic_types(self) -> dict[str, list[str]]:
        return dict(self.node.get_topic_names_and_types())

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


class NodeProcess:
    """A node run as its own process, like ``ros2 run``: ``python -m <module> --ros-args -p ...``.

    stdout and stderr go to a log file (a pipe could fill up and block the node); the node
    appends to it and ``output()`` reads it through a file description of its own.
    """

    def __init__(self, module: str, params: dict[str, Any], domain_id: int, arguments: tuple[str, ...] = (),
                 ros_arguments: tuple[str, ...] = ()) -> None:
        """``arguments`` go before --ros-args, ``ros_arguments`` (e.g. --params-file F) after it."""
        self.module = module
        command = [sys.executable, "-m", module, *arguments, "--ros-args", *parameter_arguments(params),
                   *ros_arguments]
        descriptor, self._log_path = tempfile.mkstemp(prefix="sero_ros_node_", suffix=".log")
        os.close(descriptor)
        env = {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "PYTHONUNBUFFERED": "1"}
        with open(self._log_path, "ab") as log:
            self.process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)

    @property
    def pid(self) -> int:
        return self.process.pid

    def running(self) -> bool:
        return self.process.poll() is None

    def output(self) -> str:
        with open(self._log_path, encoding="utf-8", errors="replace") as log:
            return log.read()

    def interrupt(self, sig: int = signal.SIGINT) -> None:
        """Send ``sig`` (if still running) without waiting."""
        if self.running():
            self.process.send_signal(sig)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 5.0) -> int:
        """Send ``sig`` and return the exit code; kills it and raises TimeoutError if it hangs."""
        self.interrupt(sig)
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise TimeoutError(f"{self.module} did not exit within {timeout} s of "
                               f"{signal.Signals(sig).name}:\n{self.output()}") from None

    def wait(self, timeout: float) -> int:
        """Exit code of a node that ends by itself (e.g. on bad parameters)."""
        return self.process.wait(timeout)

    def close(self) -> None:
        """Stop the node if still running (SIGINT, then SIGKILL) and drop its log."""
        if self.running():
            try:
                self.stop(signal.SIGINT, timeout=3.0)
            except TimeoutError:
                pass
        os.unlink(self._log_path)
