"""A tool's own rclpy node on the stack's domain (the demo's status, a bench's probe, a
test's client): its own context and executor, so it never touches the global one, and no
signal handlers, so Ctrl-C stays with the tool."""
from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from typing import Any

from sero_ros.resources import MAX_ROS_DOMAIN_ID
from sero_ros.tools.processes import DEMO_DOMAIN_IDS


class GraphProbe:
    """An rclpy node on ``domain_id``; subclasses add the subscriptions they need."""

    def __init__(self, domain_id: int, name: str) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.domain_id = domain_id
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._clients: dict[tuple[type, str], Any] = {}

    def spin_once(self, timeout_s: float) -> None:
        """One round of callbacks (subclasses check for a stop request here)."""
        self.executor.spin_once(timeout_sec=timeout_s)

    def spin_for(self, seconds: float) -> None:
        """Process callbacks for ``seconds`` (also to show that something does not happen)."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            self.spin_once(min(0.02, left))

    def spin_until(self, condition: Callable[[], bool], timeout: float, what: str,
                   check: Callable[[], None] = lambda: None) -> None:
        """Process callbacks until ``condition()``; ``check()`` runs each round (e.g. that the
        nodes still run); TimeoutError naming ``what``."""
        deadline = time.monotonic() + timeout
        while not condition():
            check()
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {what} within {timeout:g} s")
            self.spin_once(0.02)

    def client(self, srv_type: type, name: str) -> Any:
        """This probe's client of service ``name`` (made once and kept). Made ahead of a call
        that must come at a given moment, it has found the service by then: matching a new
        client takes a while on a busy machine, and a lock-step simulator runs on meanwhile."""
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        return self._clients[key]

    def call(self, srv_type: type, name: str, request: Any = None, timeout: float = 10.0) -> Any:
        """Call a service and return its response; TimeoutError if it is absent or silent."""
        client = self.client(srv_type, name)
        self.spin_until(client.service_is_ready, timeout, f"service {client.srv_name}")
        future = client.call_async(srv_type.Request() if request is None else request)
        self.spin_until(future.done, timeout, f"response from {client.srv_name}")
        return future.result()

    def set_parameter(self, node: str, name: str, value: float, timeout: float = 10.0) -> str | None:
        """Set a float parameter of ``node`` at run time; None when done, else why not."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        value_msg = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(value))
        try:
            response = self.call(SetParameters, parameter_service(node),
                                 SetParameters.Request(parameters=[Parameter(name=name, value=value_msg)]), timeout)
        except TimeoutError as error:
            return str(error)
        result = response.results[0]
        return None if result.successful else result.reason

    def others_heard(self) -> bool:
        """Whether any node but this one is on the domain."""
        return len(self.node.get_node_names()) > 1

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def parameter_service(node: str) -> str:
    """The set_parameters service of ``node`` (every rclpy node has one)."""
    return f"{node}/set_parameters"


def quiet_domain_probe(make: Callable[[int], GraphProbe], key: str, attempts: int = 12,
                       probe_s: float = 0.3) -> GraphProbe:
    """``make(domain_id)`` on a domain where nobody else is heard within ``probe_s`` (others'
    tests, a demo), outside the demo's own domains. Ids are tried in a sequence that starts from ``key`` (e.g. the tool's name
    and process id), so two tools started together do not try the same ids."""
    start = zlib.crc32(key.encode())
    ids = [domain for domain in range(1, MAX_ROS_DOMAIN_ID + 1) if domain not in DEMO_DOMAIN_IDS]
    for attempt in range(attempts):
        probe = make(ids[(start + attempt * 37) % len(ids)])
        probe.spin_for(probe_s)
        if not probe.others_heard():
            return probe
        probe.close()
    raise RuntimeError(f"no quiet ROS domain found ({attempts} tried); choose one with ROS_DOMAIN_ID "
                       "or --domain-id")
