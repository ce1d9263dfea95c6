"""The calibrated decision rule in the running stack: the shipped HalfCheetah policy on its
shipped params, never pushed, stays in task mode episode after episode; a push is detected
by the policy itself (and flagged by the monitor) within the rule's delay."""
from __future__ import annotations

import re
from pathlib import Path

import yaml
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger

from sero_helpers import wait_diagnostics
from sero_ros.nodes.node_support import EVERY_STATE_QOS
from sero_ros.nodes.ros_conversions import LATCHED_QOS
from sero_ros.tasks import get_task

PARAMS = Path(__file__).resolve().parent.parent / "params" / "half_cheetah.yaml"
START_TIMEOUT = 60.0
EPISODES = 3


def test_never_pushed_stays_in_task_mode_and_a_push_is_detected_within_the_delay(
        ros_domain, launch, tmp_path) -> None:
    client = ros_domain()
    modes = client.inbox(String, "/sero/mode", LATCHED_QOS)
    flags = client.inbox(Bool, "/sero/is_ood", EVERY_STATE_QOS)
    diagnostics = client.inbox(DiagnosticArray, "/diagnostics", 100)
    files = ("--params-file", str(PARAMS))
    sim = launch("sim_bridge.sim_bridge_node", ros=client, ros_arguments=files)
    monitor = launch("sero_ros.nodes.ood_monitor_node", ros=client, ros_arguments=files)
    policy = launch("sero_ros.nodes.policy_node", ros=client, ros_arguments=files,
                    save_path=str(tmp_path / "online.safetensors"), save_on_shutdown=False, diagnostics_period_s=0.25)
    try:
        running = wait_diagnostics(diagnostics, "policy_node", lambda v, _: int(v["episodes"]) >= EPISODES,
                                   timeout=START_TIMEOUT + 120.0)
    except TimeoutError:
        raise TimeoutError("\n".join(p.output() for p in (sim, monitor, policy))) from None
    assert [msg.data for msg in modes.messages] == ["task"], "normal running switched to retraining"
    assert running["switches"] == "0" and not any(msg.data for msg in flags.messages), running
    assert int(running["truncations"]) >= EPISODES, running   # whole episodes, to the time limit

    rule = yaml.safe_load(PARAMS.read_text())["policy_node"]["ros__parameters"]
    flagged_before = len(flags)
    pushed = client.call(Trigger, "/sim/push_ood")
    assert pushed.success
    modes.wait(lambda msg: msg.data == "retraining", timeout=10.0)
    flags.wait(lambda msg: msg.data, after=flagged_before, timeout=10.0)   # the monitor's rule too
    # In sim time, from the pushed state to the one the switch came on: within the detection
    # target (0.25 s), and at most the rule's confirm + smoothing states (d^u of the flipped
    # robot is 1 from the first state on).
    pushed_at = float(re.search(r"at sim time ([0-9.]+) s", pushed.message).group(1))
    client.spin_until(lambda: "at the state stamped" in policy.output(), 5.0, "the switch in the log")
    switched_at = float(re.search(r"at the state stamped ([0-9.]+) s", policy.output()).group(1))
    dt = get_task("half_cheetah").spec.dt
    delay = switched_at - pushed_at
    assert 0.0 <= delay <= 0.25 + 1e-6, (pushed_at, switched_at)
    assert round(delay / dt) + 1 <= rule["ood_confirm_states"] + rule["ood_smoothing_states"], delay
