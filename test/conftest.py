"""Shared fixtures for tests that run ROS nodes as processes (see ``ros_helpers``).

- ``ros``: the module's ``RosClient``, on a ROS domain of its own.
- ``ros_domain()``: one more ``RosClient`` on another domain of its own, to run a
  second system beside the first without cross-talk.
- ``launch(module, ros=None, **params)``: starts ``python -m module --ros-args -p k:=v ...``
  on the domain of ``ros`` (default: the module's) and returns its ``NodeProcess``.
Everything is closed, and every process still running stopped, when the module ends.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "serial: a wall-clock deadline of the product (e.g. a node ends within "
                                       "2 s of SIGINT); `make test` runs these after the others, alone")

from ros_helpers import RosClient, free_domain_client
from sero_ros.resources import parameter_arguments
from sero_ros.tools.processes import NodeProcess


@pytest.fixture(scope="module")
def ros_domain() -> Iterator[Callable[[], RosClient]]:
    clients: list[RosClient] = []

    def open_client() -> RosClient:
        clients.append(free_domain_client())
        return clients[-1]

    yield open_client
    for client in clients:
        client.close()


@pytest.fixture(scope="module")
def ros(ros_domain: Callable[[], RosClient]) -> RosClient:
    return ros_domain()


@pytest.fixture(scope="module")
def launch(ros: RosClient) -> Iterator[Callable[..., NodeProcess]]:
    processes: list[NodeProcess] = []

    def start(module: str, ros: RosClient = ros, arguments: tuple[str, ...] = (),
              ros_arguments: tuple[str, ...] = (), **params: Any) -> NodeProcess:
        processes.append(NodeProcess(module, [*parameter_arguments(params), *ros_arguments], ros.domain_id,
                                     arguments=arguments))
        return processes[-1]

    yield start
    for process in processes:  # all at once: each takes a moment to shut down
        process.interrupt()
    for process in processes:
        process.close()
