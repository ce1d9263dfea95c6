"""A robot of one's own, added as docs/DESIGN.md "Adding a robot" says: a task module with its
own MJCF file, registered in the task registry, goes through both offline phases."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sero_ros import tasks
from sero_ros.core.checkpoint import read_header
from sero_ros.offline import RunOptions, retrain, train
from sero_ros.run_dir import last_progress
from sero_ros.tasks import Task, TaskSpec
from sim_bridge import Simulation, make_env, model_path

SLIDER_XML = """<mujoco><option timestep="0.01"/><worldbody><body name="cart">
<joint name="slide" type="slide" axis="1 0 0" damping="1"/><geom type="box" size="0.1 0.1 0.1" mass="1"/>
</body></worldbody><actuator><motor joint="slide" gear="1" ctrlrange="-1 1"/></actuator></mujoco>"""


def slider_spec(model_file: Path) -> TaskSpec:
    return TaskSpec(name="slider", env_prefix="Slider", model_file=str(model_file), frame_skip=2, dt=0.02,
                    joint_names=("slide",), floating_base=False, obs_size=2, action_size=1,
                    ctrl_cost_weight=0.1, healthy_reward=1.0, aux_coef=1.0, upc_coef=0.5)


def slider_task(model_file: Path) -> type[Task]:
    class Slider(Task):
        """A cart on a rail: in distribution while within 0.5 m of the origin."""

        spec = slider_spec(model_file)

        def observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
            return np.concatenate([qpos, qvel]).astype(np.float32)

        def is_in_distribution(self, qpos: np.ndarray, qvel: np.ndarray) -> bool:
            return bool(abs(qpos[0]) < 0.5)

        def forward_position(self, qpos: np.ndarray) -> float:
            return 0.0   # no forward reward: the task is to stay near the origin (the alive bonus)

        def normal_spawn(self, rng, init_qpos, init_qvel):
            return init_qpos + rng.uniform(-0.05, 0.05, size=init_qpos.shape), init_qvel.copy()

        def ood_spawn(self, rng, init_qpos, init_qvel):
            return np.array([0.8]), np.zeros_like(init_qvel)

    return Slider


def test_a_task_model_given_as_a_path_is_a_model_of_ones_own(tmp_path: Path) -> None:
    model_file = tmp_path / "slider.xml"
    model_file.write_text(SLIDER_XML)
    assert model_path(str(model_file)) == model_file
    sim = Simulation(slider_spec(model_file))
    assert [joint.name for joint in sim.joints] == ["slide"]
    with pytest.raises(FileNotFoundError, match="no_such_dir/slider.xml"):
        model_path("no_such_dir/slider.xml")
    # The nodes build qpos from the task's joint names: a list that is not the model's is refused.
    with pytest.raises(ValueError, match=r"joint_names \['rail'\] are not the 1-DOF joints .*\['slide'\]"):
        Simulation(dataclasses.replace(slider_spec(model_file), joint_names=("rail",)))
    with pytest.raises(ValueError, match="action_size 2 but .* has 1 actuators"):
        Simulation(dataclasses.replace(slider_spec(model_file), action_size=2))
    # An actuator without a control range would have every command clipped to 0: refused.
    model_file.write_text(SLIDER_XML.replace(' ctrlrange="-1 1"', ""))
    with pytest.raises(ValueError, match="actuator.* slide .*no control range"):
        Simulation(slider_spec(model_file))


@pytest.fixture
def slider(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    model_file = tmp_path / "slider.xml"
    model_file.write_text(SLIDER_XML)
    monkeypatch.setitem(tasks._TASKS, "slider", slider_task(model_file))   # step 2 of the guide
    return "slider"


def test_an_added_robot_trains_and_retrains_offline(slider: str, tmp_path: Path) -> None:
    env = make_env(slider, "ood")
    obs, info = env.reset(seed=0)
    assert obs.tolist() == [pytest.approx(0.8), 0.0] and not info["in_distribution"]
    assert env.action_space.low.tolist() == [-1.0] and env.action_space.high.tolist() == [1.0]

    trained = train(RunOptions(task=slider, steps=400, random_steps=200, out_dir=tmp_path / "train",
                               eval_every=400, eval_episodes=1, batch_size=32, progress=False),
                    hidden_size=16, mc_samples=4)
    header = read_header(trained)
    assert (header.task, header.obs_size, header.action_size) == ("slider", 2, 1)
    # In the Normal task the cart starts in distribution and is paid the alive bonus each step.
    assert float(last_progress(tmp_path / "train")["eval_return_mean"]) > 0

    retrained = retrain(RunOptions(task=slider, steps=300, random_steps=100, out_dir=tmp_path / "retrain",
                                   eval_every=300, eval_episodes=1, batch_size=32, progress=False),
                        trained, "sero")
    assert read_header(retrained).task == "slider"
    row = last_progress(tmp_path / "retrain")
    assert int(row["step"]) == 300 and int(row["updates"]) == 200
