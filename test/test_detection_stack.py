"""The calibrated decision rule in the running stack, the shipped HalfCheetah policy on its
shipped params: never pushed, it does not switch while the robot is upright, episode after
episode; pushed, the policy itself (and the monitor's flag) detects it within the rule's delay."""
from __future__ import annotations

import re
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger

from sero_helpers import wait_diagnostics
from sero_ros.nodes.node_support import EVERY_STATE_QOS
from sero_ros.nodes.parameters import node_parameters
from sero_ros.nodes.ros_conversions import LATCHED_QOS, stamp_nanoseconds, state_from_msgs
from sero_ros.tasks import get_task

PARAMS = Path(__file__).resolve().parent.parent / "params" / "half_cheetah.yaml"
TASK = get_task("half_cheetah")
START_TIMEOUT = 60.0
EPISODES = 3
SWITCH = re.compile(r"task -> retraining .*?at the state stamped ([0-9.]+) s")


def start_stack(client, launch, tmp_path: Path) -> dict:
    """The three nodes on the shipped params, and the test's inboxes on their topics."""
    inboxes = {"modes": client.inbox(String, "/sero/mode", LATCHED_QOS),
               "flags": client.inbox(Bool, "/sero/is_ood", EVERY_STATE_QOS),
               "diagnostics": client.inbox(DiagnosticArray, "/diagnostics", 100),
               "states": client.inbox(JointState, "/joint_states", EVERY_STATE_QOS)}
    files = ("--params-file", str(PARAMS))
    nodes = {"sim": launch("sim_bridge.sim_bridge_node", ros=client, ros_arguments=files),
             "monitor": launch("sero_ros.nodes.ood_monitor_node", ros=client, ros_arguments=files),
             "policy": launch("sero_ros.nodes.policy_node", ros=client, ros_arguments=files,
                              save_path=str(tmp_path / "online.safetensors"), save_on_shutdown=False,
                              diagnostics_period_s=0.25)}
    return {**inboxes, **nodes}


def wait_policy(stack: dict, predicate, timeout: float = START_TIMEOUT) -> dict[str, str]:
    try:
        return wait_diagnostics(stack["diagnostics"], "policy_node", lambda v, _: predicate(v), timeout=timeout)
    except TimeoutError:
        raise TimeoutError("\n".join(stack[name].output() for name in ("sim", "monitor", "policy"))) from None


def test_never_pushed_no_switch_while_upright(ros_domain, launch, tmp_path) -> None:
    stack = start_stack(ros_domain(), launch, tmp_path)
    running = wait_policy(stack, lambda v: int(v["episodes"]) >= EPISODES, timeout=START_TIMEOUT + 120.0)
    # Never pushed, the rule may still switch: the 300k policy turns itself over now and then
    # (the lock-step run of session 21's machine did, 20 s into its third episode). A switch
    # there is a detection; one at a state the task itself calls in distribution is a false alarm.
    policy_log = stack["policy"].output()
    state_at = {round(stamp_nanoseconds(msg.header.stamp) / 1e9, 3): msg for msg in stack["states"].messages}
    switched = [float(stamp) for stamp in SWITCH.findall(policy_log)]
    upright = [stamp for stamp in switched
               if TASK.is_in_distribution(*state_from_msgs(TASK.spec, state_at[round(stamp, 3)]))]
    assert not upright, f"normal running switched at upright states {upright}; policy_node's log:\n{policy_log[-4000:]}"
    assert running["switches"] == str(len(switched)), running
    assert switched or not any(msg.data for msg in stack["flags"].messages), running
    assert int(running["truncations"]) >= EPISODES, running   # whole episodes, to the time limit


def test_a_push_is_detected_within_the_delay(ros_domain, launch, tmp_path) -> None:
    client = ros_domain()
    stack = start_stack(client, launch, tmp_path)
    wait_policy(stack, lambda v: int(v["states"]) >= 100 and v["mode"] == "task")
    rule = node_parameters(PARAMS, "/policy_node")
    modes, flags = stack["modes"], stack["flags"]
    flagged_before, modes_before = len(flags), len(modes)
    pushed = client.call(Trigger, "/sim/push_ood")
    assert pushed.success
    modes.wait(lambda msg: msg.data == "retraining", after=modes_before, timeout=10.0)
    flags.wait(lambda msg: msg.data, after=flagged_before, timeout=10.0)   # the monitor's rule too
    # In sim time, from the pushed state to the one the switch came on: within the detection
    # target (0.25 s), and at most the rule's confirm + smoothing states (d^u of the flipped
    # robot is 1 from the first state on).
    pushed_at = float(re.search(r"at sim time ([0-9.]+) s", pushed.message).group(1))
    client.spin_until(lambda: SWITCH.search(stack["policy"].output()), 5.0, "the switch in the log")
    switched = [float(stamp) for stamp in SWITCH.findall(stack["policy"].output())]
    assert len(switched) == 1, switched
    delay = switched[0] - pushed_at
    assert 0.0 <= delay <= 0.25 + 1e-6, (pushed_at, switched[0])
    assert round(delay / TASK.spec.dt) + 1 <= rule["ood_confirm_states"] + rule["ood_smoothing_states"], delay
