"""`sero demo` (what `make demo` runs): the three nodes come up with the shipped checkpoint,
the flipped robot switches the policy to retraining by itself, and everything stops cleanly."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from sero_ros import cli
from sero_ros.core.agent import Agent
from sero_ros.runtime.episode_log import read_episode_log
from sero_ros.resources import shipped_checkpoint
from sero_ros.tasks import get_task
from sero_ros.tools import demo as demo_tool
from sero_ros.tools.demo import DemoOptions


@pytest.mark.parametrize("learner", ["local", "remote"])
def test_demo_flips_the_robot_and_the_policy_starts_retraining(tmp_path: Path, ros, learner: str) -> None:
    """Ctrl-C once the acting policy has taken updated weights (its status line counts them):
    a loaded machine once stopped a fixed 15 s run before the remote learner's first update
    reached the policy, and then there is rightly nothing to save."""
    assert shipped_checkpoint("half_cheetah").is_file()
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros.domain_id))
    demo = subprocess.Popen([sys.executable, "-m", "sero_ros.cli", "demo", "--duration", "150",
                             "--push-after", "3", "--out", str(tmp_path), "--learner", learner],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output = _interrupt_when(demo, lambda line: "mode=retraining" in line
                             and int(line.split("updates=")[1].split()[0]) > 0)
    assert demo.returncode == 130, output   # interrupted before its --duration
    assert "flipping the robot: pushed" in output, output
    # The switch comes from the policy's own d^u after the push, not from a spike before it.
    switches = [line for line in output.splitlines() if line.strip().startswith("mode ->")]
    assert switches[-1].strip().startswith("mode -> retraining"), output
    assert "nodes stopped (all cleanly)" in output, output
    assert "still retraining after" in output and "--recovered" in output, output   # what to try next
    assert "Traceback" not in output
    assert (tmp_path / "policy.safetensors").is_file(), output
    for node in ("sim_bridge", "ood_monitor_node", "policy_node") + (("learner_node",) if learner == "remote" else ()):
        assert (tmp_path / f"{node}.log").is_file()
    # remote: the learning state is learner_node's, saved beside the policy's checkpoint
    assert (tmp_path / "learner.safetensors").is_file() == (learner == "remote")


def test_recovered_demo_turns_the_flipped_robot_over_without_learning(tmp_path: Path, ros) -> None:
    """--recovered: the shipped retrained policy, retraining off. Flipped at once, it gets up
    and runs: its first (1000-step, task-mode) episode scores like running, not like lying
    upside down (the trained policy scores about 0 there). Ctrl-C once that episode is in the
    log: a loaded machine (two test workers beside training runs) once took more than 20 s for
    the first 1000 lock-step steps, and the demo's --duration would be waited out in full."""
    assert shipped_checkpoint("half_cheetah", retrained=True).is_file()
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros.domain_id))
    demo = subprocess.Popen([sys.executable, "-m", "sero_ros.cli", "demo", "--recovered", "--duration", "150",
                             "--push-after", "0", "--out", str(tmp_path)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = tmp_path / "policy_node.log"
    deadline = time.monotonic() + 150
    while "episode 1 (task)" not in (log.read_text() if log.exists() else ""):
        assert demo.poll() is None and time.monotonic() < deadline, demo.communicate()[0]
        time.sleep(0.5)
    demo.send_signal(signal.SIGINT)
    output, _ = demo.communicate(timeout=60)
    assert demo.returncode == 130, output
    assert "half_cheetah_retrained.safetensors" in output and "flipping the robot: pushed" in output, output
    assert not any(line.strip().startswith("mode -> retraining") for line in output.splitlines()), output
    returns = [float(line.rsplit("return ", 1)[1]) for line in log.read_text().splitlines()
               if "episode 1 (task)" in line]
    assert returns and returns[0] > 3000.0, log.read_text()[-2000:]


def _interrupt_when(demo: subprocess.Popen, stop: Callable[[str], bool]) -> str:
    """The demo's output, sent SIGINT at the first line of its live status for which ``stop``
    holds; a demo that hangs is killed after 240 s (it fails its test, not the suite)."""
    watchdog = threading.Timer(240.0, demo.kill)
    watchdog.start()
    lines = []
    try:
        for line in demo.stdout:
            lines.append(line)
            if stop(line):
                demo.send_signal(signal.SIGINT)
                break
        return "".join(lines) + demo.communicate(timeout=60)[0]
    finally:
        watchdog.cancel()


def _demo(arguments: list[str], tmp_path: Path, ros, **kwargs) -> subprocess.Popen:
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros.domain_id))
    return subprocess.Popen([sys.executable, "-m", "sero_ros.cli", "demo", "--until-recovered", "--out",
                             str(tmp_path), *arguments], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kwargs)


def test_until_recovered_the_whole_cycle_by_itself(tmp_path: Path, ros) -> None:
    """The cycle over ROS with nobody's help: a Normal episode, the flip, the policy's own
    switch to retraining (the calibrated rule), the robot up again, the switch back to task
    by the own criterion, and a whole task-mode episode at 90 % of the Normal return. At a cost
    CI affords: pi is the shipped retrained policy, which turns the flipped robot over within a
    few seconds; everything else is the shipped params."""
    demo = _demo(["--checkpoint", str(shipped_checkpoint("half_cheetah", retrained=True)), "--random-steps", "0",
                  "--max-steps", "20000", "--json"], tmp_path, ros)
    output, _ = demo.communicate(timeout=240)
    assert demo.returncode == 0, output
    summary = json.loads(output.strip().splitlines()[-1])
    assert summary["recovered"] is True and summary["outcome"] == "recovered", summary
    assert 0 < summary["steps_to_detect"] <= 20   # the calibrated rule (params/half_cheetah.yaml): a few states
    assert summary["steps_to_detect"] < summary["steps_to_in_distribution"] < summary["steps_to_task"]
    assert summary["final_task_return"] >= 0.9 * summary["normal_return"] > 0
    assert summary["switches_to_retraining"] == 1 and summary["settings"]["random_steps"] == 0
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    log = (tmp_path / "policy_node.log").read_text()
    assert "task -> retraining (d^u" in log and "-> task (in-distribution (own criterion)" in log, log
    rows = read_episode_log(tmp_path / "episodes.csv")
    # Whole task-mode episodes until the one the switch cut (a lock-step simulator without
    # learning runs an episode in a few seconds: the flip may come an episode or two late).
    cut = next(i for i, r in enumerate(rows) if r.end == "switched")
    assert cut >= 1 and all((r.start_mode, r.end) == ("task", "truncated") for r in rows[:cut]), rows
    assert rows[cut].start_mode == "task" and rows[cut + 1].start_mode == "retraining"
    # The recovered episode, then at most the next one, cut by the stop (end "stopped").
    recovered = rows[-2] if rows[-1].end == "stopped" else rows[-1]
    assert recovered.whole_task_mode and recovered.steps == 1000 and recovered.end == "truncated", rows[-2:]
    # the switch back was kept: the robot stayed in distribution to that episode's end
    back = next(r for r in rows if r.switch_to_task_step >= 0)
    assert back.left_distribution_step == -1 and recovered.left_distribution_step == -1, rows
    assert summary["switch_backs_not_kept"] == 0 and summary["flips_again"] == 0
    assert (tmp_path / "episodes.png").stat().st_size > 0
    assert summary["gif_frames"] > 20 and (tmp_path / "recovery.gif").stat().st_size > 0
    assert "Traceback" not in output


def test_until_recovered_stopped_with_ctrl_c_leaves_a_checkpoint_and_a_summary(tmp_path: Path, ros) -> None:
    """The trained (not retrained) policy retrains from the flip on, with the explicit criterion
    (SeRO); SIGINT once the learner is updating (its status line's updates/s, not a fixed wait,
    which a loaded machine can outlast): the nodes stop, the policy's save loads, and the
    summary says what was reached."""
    demo = _demo(["--random-steps", "0", "--criterion", "explicit"], tmp_path, ros)
    log = tmp_path / "policy_node.log"
    output = _interrupt_when(demo, lambda line: "mode=retraining" in line
                             and float(line.split("updates/s=")[1].split()[0]) > 0)
    assert demo.returncode == 0, output
    assert "interrupted" in output and "not recovered" in output and "nodes stopped (all cleanly)" in output, output
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "interrupted" and summary["recovered"] is False
    # The steps of the retraining episode cut by the stop count (policy_node logs it, "stopped").
    seen = max(int(line.split("steps after flip=")[1].split()[0]) for line in output.splitlines()
               if "steps after flip=" in line)
    assert summary["steps_since_push"] >= seen > summary["steps_to_detect"], (summary["steps_since_push"], seen)
    assert read_episode_log(tmp_path / "episodes.csv")[-1].end == "stopped"
    assert summary["steps_to_detect"] is not None and summary["settings"]["criterion"] == "explicit"
    assert "method sero (" in log.read_text(), log.read_text()[-2000:]   # not sero-oc, the params file's
    saved = tmp_path / "policy.safetensors"
    assert summary["checkpoint"] == str(saved)
    spec = get_task("half_cheetah").spec
    agent, header = Agent.load(saved, "half_cheetah", spec.obs_size, spec.action_size)
    assert header.updates > 0 and agent.policy_org is not None
    assert "Traceback" not in output

    # Continued with the command that started it: only --max-steps may change.
    resumed = _demo(["--random-steps", "0", "--resume"], tmp_path, ros)
    output, _ = resumed.communicate(timeout=60)
    assert resumed.returncode == 2 and "has criterion 'explicit', this command 'own'" in output, output
    rows_before = len(read_episode_log(tmp_path / "episodes.csv"))
    limit = summary["steps_since_push"] + 1   # the first episode of the continued run ends it
    resumed = _demo(["--random-steps", "0", "--criterion", "explicit", "--resume", "--max-steps", str(limit),
                     "--json"], tmp_path, ros)
    output, _ = resumed.communicate(timeout=240)
    assert resumed.returncode == 3, output   # max steps reached, not recovered
    assert f"continuing the run in {tmp_path} from {summary['steps_since_push']} steps after the flip" in output
    continued = json.loads(output.strip().splitlines()[-1])
    assert continued["outcome"] == f"max steps ({limit}) reached" and continued["steps_since_push"] >= limit
    assert [r["at_row"] for r in continued["resumes"]] == [rows_before]
    assert continued["steps_to_detect"] == summary["steps_to_detect"]          # the run's own milestones
    assert continued["push_stamp_s"] == summary["push_stamp_s"] and continued["wall_s"] > summary["wall_s"]
    assert continued["settings"] == {**summary["settings"], "max_steps": limit}
    rows = read_episode_log(tmp_path / "episodes.csv")
    assert rows[rows_before].start_mode == "retraining"   # back from the OOD spawn, retraining
    assert "resumed:" in (tmp_path / "policy_node.log").read_text()   # from its own save, replay and all
    _, header_after = Agent.load(saved, "half_cheetah", spec.obs_size, spec.action_size)
    assert header_after.updates > header.updates
    assert "Traceback" not in output


# -- the demo's flow around its nodes, with the stack and the graph scripted (no ROS) ------------------
class _ScriptedStatus:
    """The demo's view of the graph: the policy acts once ``up`` is set; ``spin_for`` runs ``on_spin``."""

    def __init__(self, domain_id: int, task: str, keep_s: float = 0.0):
        self.mode, self.policy, self.switches = "?", {}, []
        self.on_spin: Callable[[], None] = lambda: None

    def up(self, remote: bool) -> bool:
        return self.mode != "?"

    def spin_for(self, seconds: float) -> None:
        time.sleep(0.01)
        self.on_spin()

    def line(self, elapsed: float) -> str:
        return f"t={elapsed:.1f}s  mode={self.mode}"

    def push_ood(self) -> str:
        return "pushed"

    def close(self) -> None:
        pass


class _ScriptedStack:
    def __init__(self, arguments: dict, domain_id: int, log_dir: Path):
        self.nodes, self.crashes = list(arguments), []

    def crashed(self) -> list[str]:
        return self.crashes

    def stop(self) -> dict[str, int]:
        return dict.fromkeys(self.nodes, 0)


@pytest.fixture
def scripted(monkeypatch: pytest.MonkeyPatch) -> Callable[..., tuple[_ScriptedStatus, _ScriptedStack]]:
    """``scripted(stack=..., status=...)``: what the next run_demo gets, each set up by a function
    of it; without the fixture's call a run_demo that starts the nodes fails its test."""
    def refuse(*args, **kwargs):
        raise AssertionError("the demo started the nodes")
    monkeypatch.setattr(demo_tool, "Stack", refuse)
    monkeypatch.setattr(demo_tool, "_Status", _ScriptedStatus)
    monkeypatch.setenv("ROS_DOMAIN_ID", "0")

    def script(stack: Callable[[_ScriptedStack], None] = lambda stack: None,
               status: Callable[[_ScriptedStatus], None] = lambda status: None) -> None:
        def started(*args) -> _ScriptedStack:
            made = _ScriptedStack(*args)
            stack(made)
            return made

        def watching(*args, **kwargs) -> _ScriptedStatus:
            made = _ScriptedStatus(*args, **kwargs)
            status(made)
            return made
        monkeypatch.setattr(demo_tool, "Stack", started)
        monkeypatch.setattr(demo_tool, "_Status", watching)
    return script


def _interrupt_after(spins: int) -> Callable[[], None]:
    """An ``on_spin`` that stops the demo as Ctrl-C does (its loops raise KeyboardInterrupt)
    once ``spins`` spins are done."""
    done = 0

    def spin() -> None:
        nonlocal done
        done += 1
        if done > spins:
            raise KeyboardInterrupt
    return spin


def test_a_stack_that_crashes_while_starting_is_said_so(tmp_path: Path, scripted, capsys) -> None:
    """Not "the policy did not come up within 60 s" (it had stopped), then "stopped unexpectedly"."""
    scripted(stack=lambda stack: stack.crashes.append("policy_node"))
    assert demo_tool.run_demo(DemoOptions(out_dir=tmp_path)) == 1
    output = capsys.readouterr().out
    assert f"policy_node stopped while starting; see {tmp_path}/<node>.log" in output, output
    assert "did not come up" not in output and "nodes stopped" in output, output


@pytest.mark.parametrize("until_recovered", [False, True])
def test_a_demo_interrupted_while_starting_exits_130(tmp_path: Path, scripted, until_recovered: bool,
                                                     capsys) -> None:
    scripted(status=lambda status: setattr(status, "on_spin", _interrupt_after(3)))
    assert demo_tool.run_demo(DemoOptions(out_dir=tmp_path, until_recovered=until_recovered)) == 130
    assert "interrupted while starting" in capsys.readouterr().out


def test_a_short_demo_exits_0_after_its_duration_and_130_when_interrupted_before(tmp_path: Path, scripted,
                                                                                capsys) -> None:
    """Once 0 either way (and 130 while starting): an interrupted demo is 130 at any moment."""
    def acting(status: _ScriptedStatus) -> None:
        status.mode = "task"
    scripted(status=acting)
    assert demo_tool.run_demo(DemoOptions(out_dir=tmp_path / "whole", duration_s=0.2, push_after_s=0.1)) == 0
    assert "flipping the robot: pushed" in capsys.readouterr().out

    def acting_then_interrupted(status: _ScriptedStatus) -> None:
        status.mode = "task"
        status.on_spin = _interrupt_after(3)
    scripted(status=acting_then_interrupted)
    assert demo_tool.run_demo(DemoOptions(out_dir=tmp_path / "cut", duration_s=60.0)) == 130
    output = capsys.readouterr().out
    assert "interrupted, stopping the nodes" in output and "nodes stopped (all cleanly)" in output, output


@pytest.mark.parametrize("until_recovered", [False, True])
@pytest.mark.parametrize("held", ["episodes.csv", "summary.json", "policy.safetensors", "learner.safetensors"])
def test_a_new_demo_refuses_an_out_that_holds_a_run(tmp_path: Path, scripted, held: str,
                                                    until_recovered: bool) -> None:
    """A plain demo once overwrote an --until-recovered run's learner (which --resume then went on
    from) and its logs; the files are left as they were."""
    (tmp_path / held).write_text("the run's")
    refusal = rf"{re.escape(str(tmp_path))} already holds a run \({held}\), which a new one would overwrite: .*--out"
    with pytest.raises(demo_tool.DemoError, match=refusal):
        demo_tool.run_demo(DemoOptions(out_dir=tmp_path, until_recovered=until_recovered))
    assert os.listdir(tmp_path) == [held] and (tmp_path / held).read_text() == "the run's"


def test_resume_of_a_directory_that_does_not_exist_is_refused_without_making_it(tmp_path: Path, scripted) -> None:
    out = tmp_path / "no_run_here"
    with pytest.raises(demo_tool.DemoError, match="holds no run"):
        demo_tool.run_demo(DemoOptions(out_dir=out, until_recovered=True, resume=True))
    assert not out.exists()


def test_a_checkpoint_of_another_task_is_refused_naming_both(tmp_path: Path, scripted, capsys) -> None:
    """Once found out by policy_node, which stopped: "did not come up within 60 s", exit 1."""
    ant = shipped_checkpoint("ant")
    assert cli.main(["demo", "--task", "hopper", "--checkpoint", str(ant), "--out", str(tmp_path / "run")]) == 2
    assert capsys.readouterr().err == (f"sero: error: {ant.resolve()}: checkpoint is for task 'ant', "
                                       "not 'hopper'\n")
    assert not (tmp_path / "run").exists()
