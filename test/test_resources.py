"""Shipped files are found in the source tree, and a missing one never raises (pip installs
have no ament environment): the caller's own error then names the expected path."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from sero_ros import resources


def test_shipped_files_in_the_source_tree() -> None:
    assert resources.shipped_checkpoint("half_cheetah").is_file()
    assert resources.shipped_checkpoint("half_cheetah", retrained=True).is_file()
    for task in ("half_cheetah", "hopper", "walker2d", "ant"):
        assert resources.params_file(task).is_file()


def test_a_given_checkpoint_or_else_the_shipped_one() -> None:
    """An option left out (None) and a node's parameter left at its default ('') both mean the shipped one."""
    for none_given in (None, ""):
        assert resources.checkpoint_or_shipped(none_given, "hopper") == resources.shipped_checkpoint("hopper")
    assert resources.checkpoint_or_shipped("runs/x/final.safetensors", "hopper") == Path("runs/x/final.safetensors")


def test_missing_file_without_ament_environment_gives_the_source_path(monkeypatch) -> None:
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    path = resources.shipped_checkpoint("no_such_robot")
    assert path == resources._SOURCE_ROOT / "checkpoints" / "no_such_robot.safetensors"
    assert not path.exists()


def test_a_plain_pip_install_finds_the_files_under_its_prefix(monkeypatch, tmp_path) -> None:
    """A wheel installs the data files to <prefix>/share/sero_ros, and there is no ament index."""
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    monkeypatch.setattr(resources, "_SOURCE_ROOT", tmp_path / "site-packages")
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "prefix"))
    installed = tmp_path / "prefix" / "share" / "sero_ros" / "checkpoints" / "hopper.safetensors"
    installed.parent.mkdir(parents=True)
    installed.write_bytes(b"")
    assert resources.shipped_checkpoint("hopper") == installed
    assert resources.shipped_checkpoint("ant") == tmp_path / "site-packages" / "checkpoints" / "ant.safetensors"


def test_parameter_arguments_are_written_as_yaml_reads_them() -> None:
    assert resources.parameter_arguments({"reset_service": "", "lockstep": False, "rate_hz": 20.0, "seed": 3}) == [
        "-p", "reset_service:=''", "-p", "lockstep:=false", "-p", "rate_hz:=20.0", "-p", "seed:=3"]


def test_every_shipped_checkpoint_loads_for_its_robot_with_sigma_max() -> None:
    """The trained policies in checkpoints/ (issue 4: 300k training steps at least)."""
    from sero_ros.core.checkpoint import load_checkpoint

    from sero_ros.tasks import TASK_NAMES

    shipped = sorted((resources._SOURCE_ROOT / "checkpoints").glob("*.safetensors"))
    assert {path.stem for path in shipped} >= {"half_cheetah", "half_cheetah_retrained", "hopper", "walker2d", "ant"}
    for path in shipped:
        # <task>.safetensors, or <task>_<what>.safetensors (retrained, an earlier policy kept)
        task = next(name for name in TASK_NAMES if path.stem == name or path.stem.startswith(name + "_"))
        header, tensors = load_checkpoint(path, task=task)
        assert tensors["sigma_max"].shape == (header.hidden_size,) and (tensors["sigma_max"] > 0).any(), path
        assert header.training_steps >= 300_000, path


def test_the_simulator_node_and_the_command_line_start_without_torch() -> None:
    """torch takes seconds of CPU to import: sim_bridge_node, `sero --help`, `sero demo`'s own
    process and a checkpoint header's read do not need it, and a stack starts that much sooner."""
    code = ("import sys, sim_bridge.sim_bridge_node, sero_ros.cli, sero_ros.tools.demo, sero_ros.core.checkpoint\n"
            "loaded = [name for name in sys.modules if name == 'torch' or name.startswith('torch.')]\n"
            "assert not loaded, loaded[:5]")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_what_only_acts_or_measures_builds_no_optimiser() -> None:
    """torch's optimiser imports torch._dynamo at its first use, about 2.7 s of CPU: the
    monitor's way of loading a checkpoint (learning=False) acts and measures d^u without one,
    and so does the loop of a policy node whose learner is remote, up to a save."""
    code = ("import sys, tempfile\n"
            "import numpy as np\n"
            "from pathlib import Path\n"
            "from sero_ros.core.agent import Agent\n"
            "from sero_ros.nodes.parameters import POLICY_NODE, defaults, detection_settings\n"
            "from sero_ros.resources import shipped_checkpoint\n"
            "from sero_ros.runtime.assembly import build_recovery\n"
            "from sero_ros.tasks import get_task\n"
            "spec = get_task('hopper').spec\n"
            "agent, _ = Agent.load(shipped_checkpoint('hopper'), 'hopper', spec.obs_size, spec.action_size,"
            " learning=False)\n"
            "obs = np.zeros(spec.obs_size, np.float32)\n"
            "agent.act(obs, True)\n"
            "agent.uncertainty_estimator().state_distance(obs)\n"
            "values = {**defaults(POLICY_NODE, spec), 'task': 'hopper', 'learner': 'remote', 'torch_threads': 1}\n"
            "loop, _ = build_recovery(values, detection_settings(values), send_transition=lambda values: None)\n"
            "loop.online.act(obs, True)\n"
            "loop.online.save(Path(tempfile.mkdtemp()) / 'p.safetensors', 'sero', {})\n"
            "assert 'torch._dynamo' not in sys.modules\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_a_result_names_a_path_below_the_working_directory_relative_to_it(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    assert resources.shown_path(tmp_path / "runs" / "policy.safetensors") == "runs/policy.safetensors"
    assert resources.shown_path(tmp_path.parent / "elsewhere") == str(tmp_path.parent / "elsewhere")
