"""``sero demo``: the whole stack on the shipped defaults, as three ROS processes.

sim_bridge_node serves the robot, ood_monitor_node publishes d^u, policy_node controls it.
After a few seconds of running the task, the demo calls /sim/push_ood (the robot is
flipped); the policy notices the rise of d^u by itself and starts retraining online. A
status line shows mode, d^u, episode return and updates/s until the duration is over;
then every node is stopped with SIGINT (the policy saves its checkpoint) and the demo says
where the logs and the checkpoint are.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from sero_ros.core.checkpoint import read_header
from sero_ros.resources import (MAX_ROS_DOMAIN_ID, STACK_NODES as NODES, parameter_arguments, params_file,
                                shipped_checkpoint)

STOP_TIMEOUT_S = 10.0
STARTUP_TIMEOUT_S = 60.0


class DemoError(Exception):
    """A demo that cannot start; the message says why."""


@dataclass
class DemoOptions:
    task: str = "half_cheetah"
    checkpoint: Path | None = None
    duration_s: float = 90.0
    push_after_s: float | None = 8.0
    """Seconds of normal running before the robot is flipped (None: never)."""
    retraining: bool = True
    """False: the policy only acts (e.g. to watch a retrained checkpoint run)."""
    out_dir: Path | None = None
    domain_id: int | None = None


class _Status:
    """The demo's view of the graph: latest mode, d^u and the policy's diagnostics."""

    def __init__(self, domain_id: int):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Float32, String

        from sero_ros.nodes.ros_conversions import (DIAGNOSTICS_TOPIC, LATCHED_QOS, MODE_TOPIC, PUSH_OOD_SERVICE,
                                                     STATE_QOS, UNCERTAINTY_TOPIC)

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("sero_demo", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.mode = "?"
        self.uncertainty = float("nan")
        self.policy: dict[str, str] = {}
        self.switches: list[tuple[float, str]] = []
        self.node.create_subscription(String, MODE_TOPIC, self._on_mode, LATCHED_QOS)
        self.node.create_subscription(Float32, UNCERTAINTY_TOPIC, self._on_distance, STATE_QOS)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, 10)
        from std_srvs.srv import Trigger

        self.push_client = self.node.create_client(Trigger, PUSH_OOD_SERVICE)

    def _on_mode(self, msg) -> None:
        if msg.data != self.mode:
            self.switches.append((time.monotonic(), msg.data))
        self.mode = msg.data

    def _on_distance(self, msg) -> None:
        self.uncertainty = msg.data

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if "policy" in status.name:
                self.policy = {kv.key: kv.value for kv in status.values}

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, deadline - time.monotonic())))

    def push_ood(self, timeout_s: float = 5.0) -> str:
        from std_srvs.srv import Trigger

        if not self.push_client.wait_for_service(timeout_sec=timeout_s):
            return f"{self.push_client.srv_name} is not available"
        future = self.push_client.call_async(Trigger.Request())
        deadline = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return future.result().message if future.done() else f"{self.push_client.srv_name} did not answer"

    def line(self, elapsed: float) -> str:
        p = self.policy
        return (f"t={elapsed:5.1f}s  mode={self.mode:<10} d^u={self.uncertainty:5.3f}  "
                f"episode_return={float(p.get('episode_return', 'nan')):8.1f}  "
                f"updates={p.get('updates', '?'):>6}  updates/s={float(p.get('updates_per_s', 'nan')):6.1f}  "
                f"buffer={p.get('buffer_size', '?')}")

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


def _start(name: str, module: str, arguments: list[str], env: dict, log_dir: Path) -> subprocess.Popen:
    log = (log_dir / f"{name}.log").open("w")
    return subprocess.Popen([sys.executable, "-m", module, "--ros-args", *arguments], env=env,
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def _stop(processes: dict[str, subprocess.Popen]) -> dict[str, int]:
    """SIGINT every node (policy first, so it saves while the sim still runs), then wait."""
    codes = {}
    for name in reversed(list(processes)):
        if processes[name].poll() is None:
            processes[name].send_signal(signal.SIGINT)
    for name, process in processes.items():
        try:
            codes[name] = process.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            codes[name] = process.wait()
    return codes


def _domain_id(options: DemoOptions) -> int:
    """``options.domain_id``, else the user's ROS_DOMAIN_ID (as every ROS tool), else one of
    the demo's own. An empty ROS_DOMAIN_ID counts as unset, as in ROS (rcl)."""
    if options.domain_id is not None:
        return options.domain_id
    text = os.environ.get("ROS_DOMAIN_ID", "")
    if not text:
        return 100 + os.getpid() % 100
    if not (text.isascii() and text.isdigit() and int(text) <= MAX_ROS_DOMAIN_ID):
        raise DemoError(f"ROS_DOMAIN_ID={text!r} is not a ROS domain id (an integer from 0 to "
                        f"{MAX_ROS_DOMAIN_ID}); set another or unset it")
    return int(text)


def run_demo(options: DemoOptions) -> int:
    checkpoint = (options.checkpoint or shipped_checkpoint(options.task)).resolve()
    header = read_header(checkpoint)  # fails early, with the reason, on a bad checkpoint
    params = params_file(options.task)
    if not params.is_file():
        raise FileNotFoundError(f"parameter file not found: {params}")
    domain_id = _domain_id(options)
    out_dir = (options.out_dir or Path("runs") / f"demo-{options.task}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED="1")
    saved_policy = out_dir / "policy.safetensors"
    print(f"sero demo: {options.task}, checkpoint {checkpoint} ({header.training_steps} training steps), "
          f"ROS_DOMAIN_ID={domain_id}, logs in {out_dir}")
    common = ["--params-file", str(params)]
    parameters = {
        "sim_bridge": {"spawn": "normal", "lockstep": True},
        "ood_monitor_node": {"checkpoint": checkpoint},
        "policy_node": {"checkpoint": checkpoint, "save_path": saved_policy,
                        "retraining_enabled": options.retraining},
    }
    arguments = {name: common + parameter_arguments({"task": options.task, **values})
                 for name, values in parameters.items()}
    status = _Status(domain_id)
    processes: dict[str, subprocess.Popen] = {}
    interactive = sys.stdout.isatty()
    started = time.monotonic()
    try:
        for name, module in NODES:
            processes[name] = _start(name, module, arguments[name], env, out_dir)
        # The clock starts once the policy is up (loading torch and the checkpoint takes a while).
        while status.mode == "?" and time.monotonic() - started < STARTUP_TIMEOUT_S:
            status.spin_for(0.25)
            if any(process.poll() is not None for process in processes.values()):
                break
        if status.mode == "?":
            print(f"sero demo: the policy did not come up within {STARTUP_TIMEOUT_S:.0f} s; "
                  f"see {out_dir}/policy_node.log")
        print(f"sero demo: stack up after {time.monotonic() - started:.1f} s")
        started = time.monotonic()
        pushed = options.push_after_s is None
        last_print = 0.0
        while (elapsed := time.monotonic() - started) < options.duration_s:
            status.spin_for(0.25)
            crashed = [name for name, process in processes.items() if process.poll() is not None]
            if crashed:
                print(f"\nsero demo: {', '.join(crashed)} stopped unexpectedly; see {out_dir}/<node>.log")
                return 1
            if not pushed and elapsed >= options.push_after_s:
                print(("\n" if interactive else "") + f"sero demo: flipping the robot: {status.push_ood()}")
                pushed = True
            if interactive:
                print("\r" + status.line(elapsed), end="", flush=True)
            elif elapsed - last_print >= 5.0:
                print(status.line(elapsed), flush=True)
                last_print = elapsed
        print()
    except KeyboardInterrupt:
        print("\nsero demo: interrupted, stopping the nodes")
    finally:
        codes = _stop(processes)
        status.close()
    for when, mode in status.switches:
        print(f"  mode -> {mode} at t={when - started:.1f}s")
    if status.mode == "retraining":
        # Recovery by retraining takes far longer than the default run (docs/RESULTS.md).
        print(f"sero demo: still retraining after {status.policy.get('buffer_size', '?')} stored transitions; "
              "give it longer with --duration, or watch the shipped retrained policy get up with --recovered "
              "(make demo DEMO_ARGS=--recovered)")
    failed = {name: code for name, code in codes.items() if code != 0}
    print(f"sero demo: nodes stopped ({'all cleanly' if not failed else f'exit codes {failed}'}); "
          f"logs: {out_dir}; policy checkpoint: "
          f"{saved_policy if saved_policy.exists() else 'none' if not options.retraining else 'not written (see policy_node.log)'}")
    return 0 if not failed else 1
