"""Node processes for the tools and the tests: each node its own process, as ``ros2 run``
starts it, and the stack's nodes (the three, or four with a learner_node) started and stopped
in order.

One launcher for ``sero demo``, ``sero bench ros|soak`` and the process tests.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from sero_ros.resources import MAX_ROS_DOMAIN_ID, NODE_MODULES

# Fast DDS announces a new participant a few times at startup and then every 3 s; on a busy
# machine the first announcements are often missed and a node is found seconds late. The
# tools' and tests' processes announce every 0.2 s, unless the user has a profile of their own.
# The long lease keeps a participant on the graph while a bench holds the policy stopped.
# A reliable writer's heartbeat (Fast DDS: every 3 s) is what gets a lost sample repaired, and
# the samples after it wait for it; a process held stopped (``sero bench ros``) loses what is
# sent to it meanwhile (learner_node's acknowledgements and progress to a frozen policy_node:
# measured, a 1-3 s stall after every thaw, none at 0.1 s). The tools' writers beat every 0.1 s.
_FAST_DISCOVERY_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="sero_ros_tools" is_default_profile="true">
    <rtps><builtin><discovery_config>
      <leaseDuration><sec>60</sec><nanosec>0</nanosec></leaseDuration>
      <leaseAnnouncement><sec>0</sec><nanosec>200000000</nanosec></leaseAnnouncement>
    </discovery_config></builtin></rtps>
  </participant>
  <data_writer profile_name="sero_ros_tools_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""

STOP_TIMEOUT_S = 15.0
STOPS_AFTER = {"learner_node": "policy_node"}
"""A node that gets its SIGINT only once the named one has exited: learner_node takes (and saves)
every transition the policy sent before it stopped."""
DEMO_DOMAIN_IDS = range(100, 200)
"""Where ``sero demo`` runs when ROS_DOMAIN_ID is unset (100 + its pid % 100). Benches and the
tests keep out of it: a probe for a quiet domain can miss a busy machine's demo, whose nodes
announce themselves only every few seconds."""


def use_fast_discovery(directory: Path) -> None:
    """Fast discovery for this process and the nodes it starts (they inherit the variable),
    unless the user has a Fast DDS profile. Fast DDS reads it at this process's first participant."""
    if "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ:
        profile = Path(directory) / "fastdds_profile.xml"
        profile.write_text(_FAST_DISCOVERY_PROFILE)
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)


def domain_from_environment(default: int) -> int:
    """The user's ROS_DOMAIN_ID, as every ROS tool takes it, else ``default``. An empty
    ROS_DOMAIN_ID counts as unset, as in ROS (rcl); anything else that is not an id is refused."""
    text = os.environ.get("ROS_DOMAIN_ID", "")
    if not text:
        return default
    if not (text.isascii() and text.isdigit() and int(text) <= MAX_ROS_DOMAIN_ID):
        raise ValueError(f"ROS_DOMAIN_ID={text!r} is not a ROS domain id (an integer from 0 to "
                         f"{MAX_ROS_DOMAIN_ID}); set another or unset it")
    return int(text)


class NodeProcess:
    """A node as its own process: ``python -m <module> [arguments] --ros-args <ros_arguments>``.

    stdout and stderr go to ``log_path`` (a pipe could fill up and block the node), else to a
    temporary file that ``close()`` removes. ``own_session``: a Ctrl-C in the terminal then
    reaches only the tool, which stops its nodes in order. ``environment``: variables added to
    this process's. ``cpus``: the CPUs it (and every thread it starts) may run on (Linux).
    """

    def __init__(self, module: str, ros_arguments: list[str], domain_id: int, *, log_path: Path | None = None,
                 arguments: tuple[str, ...] = (), own_session: bool = False,
                 environment: dict[str, str] | None = None, cpus: frozenset[int] | None = None) -> None:
        self.module = module
        self._temporary_log = log_path is None
        if log_path is None:
            descriptor, name = tempfile.mkstemp(prefix="sero_ros_node_", suffix=".log")
            os.close(descriptor)
            log_path = Path(name)
        self.log_path = Path(log_path)
        env = {**os.environ, **(environment or {}), "ROS_DOMAIN_ID": str(domain_id), "PYTHONUNBUFFERED": "1"}
        with open(self.log_path, "ab") as log:
            self.process = subprocess.Popen([sys.executable, "-m", module, *arguments, "--ros-args", *ros_arguments],
                                            stdout=log, stderr=subprocess.STDOUT, env=env,
                                            start_new_session=own_session,
                                            preexec_fn=None if cpus is None else lambda: os.sched_setaffinity(0, cpus))

    @property
    def pid(self) -> int:
        return self.process.pid

    def running(self) -> bool:
        return self.process.poll() is None

    def exit_code(self) -> int | None:
        return self.process.poll()

    def output(self) -> str:
        with open(self.log_path, encoding="utf-8", errors="replace") as log:
            return log.read()

    def tail(self, lines: int = 15) -> str:
        return "\n".join(self.output().splitlines()[-lines:])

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
                               f"{signal.Signals(sig).name}:\n{self.tail()}") from None

    def wait(self, timeout: float) -> int:
        """Exit code of a node that ends by itself (e.g. on bad parameters)."""
        return self.process.wait(timeout)

    def cpu_seconds(self) -> float:
        """User + system CPU time of the process (all its threads) so far (Linux /proc)."""
        try:
            with open(f"/proc/{self.pid}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
        except (OSError, IndexError, ValueError):
            return math.nan

    def close(self) -> None:
        """Stop the node if still running (SIGINT, then SIGKILL); a temporary log is removed."""
        if self.running():
            try:
                self.stop(signal.SIGINT, timeout=3.0)
            except TimeoutError:
                pass
        if self._temporary_log:
            self.log_path.unlink(missing_ok=True)


class NodeExited(RuntimeError):
    """A node of the stack stopped by itself; the message names it, its exit code and log."""


class Stack:
    """The nodes of ``arguments`` as processes, started in ``resources.NODE_MODULES`` order:
    sim_bridge_node, ood_monitor_node, learner_node (when given: policy_node's ``learner:
    remote``), policy_node.

    ``arguments``: each node's ``--ros-args`` (by node name; ValueError for a name
    NODE_MODULES lacks); logs ``<log_dir>/<prefix><node>.log``; ``cpus``: CPUs by node name
    (NodeProcess's), for the nodes it names.
    """

    def __init__(self, arguments: dict[str, list[str]], domain_id: int, log_dir: Path, prefix: str = "",
                 environment: dict[str, str] | None = None, cpus: dict[str, frozenset[int]] | None = None):
        unknown = sorted(set(arguments) - set(NODE_MODULES))
        if unknown:
            raise ValueError(f"no stack node {', '.join(map(repr, unknown))} (known: {', '.join(NODE_MODULES)})")
        self.nodes: dict[str, NodeProcess] = {}
        self._paused: set[str] = set()
        try:
            for name, module in NODE_MODULES.items():
                if name not in arguments:
                    continue
                self.nodes[name] = NodeProcess(module, arguments[name], domain_id,
                                               log_path=Path(log_dir) / f"{prefix}{name}.log", own_session=True,
                                               environment=environment, cpus=(cpus or {}).get(name))
        except BaseException:
            self.stop()
            raise

    def crashed(self) -> list[str]:
        """The nodes that have stopped by themselves."""
        return [name for name, node in self.nodes.items() if not node.running()]

    def check(self, during: str = "") -> None:
        """NodeExited naming the first node that has stopped, with the end of its log."""
        for name in self.crashed():
            node = self.nodes[name]
            raise NodeExited(f"{name} exited with code {node.exit_code()}{' during ' + during if during else ''} "
                             f"(log {node.log_path}):\n{node.tail()}")

    def pause(self, name: str) -> None:
        """SIGSTOP one node (a bench holds the policy while it measures the others)."""
        self.nodes[name].interrupt(signal.SIGSTOP)
        self._paused.add(name)

    def resume(self, name: str) -> None:
        self.nodes[name].interrupt(signal.SIGCONT)
        self._paused.discard(name)

    def cpu_seconds(self) -> dict[str, float]:
        return {name: node.cpu_seconds() for name, node in self.nodes.items()}

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> dict[str, int]:
        """SIGINT in reverse start order, policy first (it saves while the simulator still runs),
        then wait for all; a node of ``STOPS_AFTER`` (learner_node) gets its SIGINT once the node
        it serves has exited. A node that hangs is killed (exit code -9). Codes in start order;
        stopping a stopped stack gives the same codes."""
        for name in list(self._paused):
            self.resume(name)
        deferred = {name: STOPS_AFTER[name] for name in self.nodes if STOPS_AFTER.get(name) in self.nodes}
        for name in reversed(list(self.nodes)):
            if name not in deferred:
                self.nodes[name].interrupt(signal.SIGINT)
        codes: dict[str, int] = {}

        def wait(name: str) -> None:
            if name not in codes:
                try:
                    codes[name] = self.nodes[name].stop(signal.SIGINT, timeout)
                except TimeoutError:
                    codes[name] = -signal.SIGKILL

        for name, after in deferred.items():
            wait(after)
            wait(name)
        for name in self.nodes:
            wait(name)
        return {name: codes[name] for name in self.nodes}
