"""The whole cycle over ROS, by itself: the robot runs its task, is pushed over, policy_node
notices (the calibrated decision rule), retrains, the robot gets back up, and policy_node
returns to task control on its own criterion. At a cost CI affords: the policy is the
shipped retrained HalfCheetah policy, which turns the flipped robot over within a few
seconds, so the retraining phase here is short; the rest is the shipped params."""
from __future__ import annotations

from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import String
from std_srvs.srv import Trigger

from sero_helpers import wait_diagnostics
from sero_ros.nodes.ros_conversions import LATCHED_QOS
from sero_ros.resources import shipped_checkpoint

PARAMS = Path(__file__).resolve().parent.parent / "params" / "half_cheetah.yaml"
START_TIMEOUT = 60.0
EXIT_S = 2.0


def test_pushed_detected_retrained_back_up_and_back_to_task_by_itself(ros_domain, launch, tmp_path) -> None:
    client = ros_domain()
    modes = client.inbox(String, "/sero/mode", LATCHED_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 200)
    files = ("--params-file", str(PARAMS))
    checkpoint = str(shipped_checkpoint("half_cheetah", retrained=True))
    processes = [
        launch("sim_bridge.sim_bridge_node", ros=client, ros_arguments=files),
        launch("sero_ros.nodes.ood_monitor_node", ros=client, ros_arguments=files, checkpoint=checkpoint),
        launch("sero_ros.nodes.policy_node", ros=client, ros_arguments=files, checkpoint=checkpoint,
               in_distribution_exit_s=EXIT_S, save_path=str(tmp_path / "online.safetensors"),
               save_on_shutdown=False, diagnostics_period_s=0.25)]
    try:
        wait_diagnostics(diagnostics, "policy_node", lambda v, _: int(v["commands"]) > 100, timeout=START_TIMEOUT)
    except TimeoutError:
        raise TimeoutError("\n".join(p.output() for p in processes)) from None
    assert [msg.data for msg in modes.messages] == ["task"]
    assert client.call(Trigger, "/sim/push_ood").success
    modes.wait(lambda msg: msg.data == "retraining", timeout=10.0)             # noticed by itself
    try:
        modes.wait(lambda msg: msg.data == "task", after=2, timeout=120.0)      # and back by itself
    except TimeoutError:
        raise TimeoutError(processes[2].output()) from None
    assert [msg.data for msg in modes.messages] == ["task", "retraining", "task"]
    policy = processes[2]
    client.spin_until(lambda: "-> task (in-distribution (own criterion)" in policy.output(), 5.0, "the switch back")
    assert "task -> retraining (d^u" in policy.output()
    values = wait_diagnostics(diagnostics, "policy_node", lambda v, _: v["mode"] == "task", after=len(diagnostics))
    assert int(values["transitions"]) > 0 and values["switches"] == "2", values
