"""The Simulation and the SeRO gymnasium envs built on it."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; read when mujoco is imported

from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim_bridge
from sero_ros.tasks import EPISODE_STEPS, TASK_NAMES, get_task
from sim_bridge import ENV_IDS, SeROEnv, Simulation, env_id, make_env, model_path

OBS_SIZES = {"half_cheetah": 17, "hopper": 11, "walker2d": 17, "ant": 27}


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
@pytest.mark.parametrize("id_", ENV_IDS)
def test_registered_env_passes_check_env(id_: str) -> None:
    env = gym.make(id_)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_ids() -> None:
    assert ENV_IDS == ("SeRO/HalfCheetahNormal-v0", "SeRO/HalfCheetahOOD-v0", "SeRO/HopperNormal-v0",
                       "SeRO/HopperOOD-v0", "SeRO/Walker2dNormal-v0", "SeRO/Walker2dOOD-v0",
                       "SeRO/AntNormal-v0", "SeRO/AntOOD-v0")
    env = gym.make("SeRO/Walker2dOOD-v0").unwrapped
    assert isinstance(env, SeROEnv) and env.task.spec.name == "walker2d" and env.variant == "ood"
    assert env_id("ant", "normal") == "SeRO/AntNormal-v0"
    with pytest.raises(ValueError, match="unknown variant 'flipped'.*normal, ood"):
        make_env("hopper", "flipped")


@pytest.mark.parametrize("name", TASK_NAMES)
def test_spaces_follow_the_task_and_model(name: str) -> None:
    env = make_env(name)
    spec = env.task.spec
    assert env.observation_space.shape == (spec.obs_size,)
    assert env.action_space.shape == (spec.action_size,)
    np.testing.assert_array_equal(env.action_space.low, -1.0)  # every ctrlrange here is [-1, 1]
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (OBS_SIZES[name],)
    assert env.sim.dt == pytest.approx(env.sim.model.opt.timestep * spec.frame_skip)
    assert env.sim.joint_names == spec.joint_names


@pytest.mark.parametrize("name", TASK_NAMES)
def test_normal_reset_is_in_distribution_and_ood_reset_is_not(name: str) -> None:
    normal, ood = make_env(name, "normal"), make_env(name, "ood")
    for seed in range(5):
        _, info = normal.reset(seed=seed)
        assert info["in_distribution"] and normal.task.is_in_distribution(normal.sim.qpos, normal.sim.qvel)
        _, info = ood.reset(seed=seed)
        assert not info["in_distribution"]
        assert not ood.task.is_in_distribution(ood.sim.qpos, ood.sim.qvel)
        assert info["task_reward"] == 0.0 and info["x_position"] == ood.sim.qpos[0]


@pytest.mark.parametrize("name", TASK_NAMES)
def test_ood_reward_is_zero_while_ood_but_task_reward_is_reported(name: str) -> None:
    env = make_env(name, "ood")
    env.reset(seed=0)
    action = np.full(env.action_space.shape, 0.5, dtype=np.float32)
    for _ in range(3):
        before = env.sim.qpos
        _, reward, terminated, truncated, info = env.step(action)
        assert not info["in_distribution"] and not terminated and not truncated
        assert reward == 0.0
        expected = env.task.task_reward(before, env.sim.qpos, env.sim.qvel, action, ood_task=True)
        assert info["task_reward"] == pytest.approx(expected) and info["task_reward"] != 0.0
        # The study's OOD tasks pay the alive bonus also out of distribution.
        without_bonus = env.task.task_reward(before, env.sim.qpos, env.sim.qvel, action)
        assert info["task_reward"] - without_bonus == pytest.approx(env.task.spec.healthy_reward)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_ood_episode_ends_when_leaving_again_after_coming_back(name: str) -> None:
    env = make_env(name, "ood")
    env.reset(seed=0)
    ood_state = (env.sim.qpos, env.sim.qvel)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    assert not env.step(zero)[2]  # out of distribution, never been in: goes on

    env.sim.reset(env.sim.init_qpos, env.sim.init_qvel)  # the robot comes back
    _, reward, terminated, _, info = env.step(zero)
    assert info["in_distribution"] and not terminated and reward == info["task_reward"]

    env.sim.reset(*ood_state)  # and leaves again
    _, reward, terminated, truncated, info = env.step(zero)
    assert terminated and not truncated and not info["in_distribution"] and reward == 0.0

    env.reset(seed=1)  # a new episode forgets that the robot had been back
    assert not env.step(zero)[2]


@pytest.mark.parametrize("name", TASK_NAMES)
def test_normal_episode_ends_when_leaving(name: str) -> None:
    env = make_env(name, "normal")
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    _, reward, terminated, _, info = env.step(zero)
    assert not terminated and reward == info["task_reward"]
    env.sim.reset(*env.task.ood_spawn(np.random.default_rng(0), env.sim.init_qpos, env.sim.init_qvel))
    _, reward, terminated, _, info = env.step(zero)
    assert terminated and not info["in_distribution"] and reward == info["task_reward"]


def test_truncation_at_the_time_limit() -> None:
    env = make_env("half_cheetah", "ood")  # stays on its back with zero action: never terminates
    env.reset(seed=0)
    zero = np.zeros(6, dtype=np.float32)
    for step in range(1, EPISODE_STEPS + 1):
        _, _, terminated, truncated, info = env.step(zero)
        assert not terminated and truncated == (step == EPISODE_STEPS)
        assert info["x_position"] == env.sim.qpos[0]


@pytest.mark.parametrize("bad, message", [
    (np.zeros(5), r"action for 'half_cheetah' must have shape \(6,\), got shape \(5,\)"),
    (np.zeros((1, 6)), r"shape \(6,\), got shape \(1, 6\)"),
    ([0, 0, np.nan, 0, 0, np.inf], r"non-finite values at indices \[2, 5\]"),
])
def test_bad_actions_raise_and_leave_the_state_alone(bad: object, message: str) -> None:
    env = make_env("half_cheetah")
    env.reset(seed=0)
    qpos, time = env.sim.qpos, env.sim.time
    with pytest.raises(ValueError, match=message):
        env.step(bad)
    with pytest.raises(ValueError, match=message):
        env.sim.step(bad)
    np.testing.assert_array_equal(env.sim.qpos, qpos)
    assert env.sim.time == time


def test_actions_are_clipped_to_the_control_range() -> None:
    sim = Simulation(get_task("hopper").spec)
    applied = sim.step(np.array([5.0, -0.5, -7.0]))
    np.testing.assert_array_equal(applied, [1.0, -0.5, -1.0])
    np.testing.assert_array_equal(sim.data.ctrl, [1.0, -0.5, -1.0])
    env = make_env("hopper")
    env.reset(seed=0)
    before = env.sim.qpos
    _, reward, *_ = env.step(np.array([5.0, -0.5, -7.0]))
    assert reward == pytest.approx(env.task.task_reward(before, env.sim.qpos, env.sim.qvel, applied))


def test_simulation_loads_gymnasium_models_and_steps_frame_skip_times() -> None:
    assert model_path("ant.xml").parent == Path(gym.__file__).parent / "envs" / "mujoco" / "assets"
    with pytest.raises(FileNotFoundError, match="no_such.xml"):
        model_path("no_such.xml")
    sim = Simulation(get_task("walker2d").spec)
    sim.step(np.zeros(6))
    sim.step(np.zeros(6))
    assert sim.time == pytest.approx(2 * 4 * 0.002)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_model_is_gymnasiums_and_loads_silently(name: str, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # where MuJoCo would write MUJOCO_LOG.TXT
    model = Simulation(get_task(name).spec).model
    assert list(tmp_path.iterdir()) == []
    reference = mujoco.MjModel.from_xml_path(str(model_path(get_task(name).spec.model_file)))
    for field in ("body_mass", "body_inertia", "body_subtreemass", "dof_invweight0", "actuator_gear"):
        np.testing.assert_allclose(getattr(model, field), getattr(reference, field), rtol=1e-9, err_msg=field)


# gymnasium's own v5 envs configured as the study's tasks: the same XML (Walker2d-v5 ships
# a newer walker2d_v5.xml), Ant's observation without contact forces and its reward
# without the contact cost. Their health predicates differ from the study's, so the
# comparison stops at the first termination of either env.
GYMNASIUM_REFERENCE = {
    "half_cheetah": ("HalfCheetah-v5", {}),
    "hopper": ("Hopper-v5", {}),
    "walker2d": ("Walker2d-v5", {"xml_file": "walker2d.xml"}),
    "ant": ("Ant-v5", {"include_cfrc_ext_in_observation": False, "contact_cost_weight": 0.0}),
}


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("name", TASK_NAMES)
def test_normal_task_steps_as_gymnasiums_env(name: str) -> None:
    """Same state and actions: our observation and task reward are gymnasium's, step by step."""
    ours = make_env(name, "normal")
    reference_id, kwargs = GYMNASIUM_REFERENCE[name]
    reference = gym.make(reference_id, **kwargs).unwrapped
    rng = np.random.default_rng(0)
    compared = 0
    for episode in range(5):
        ours.reset(seed=episode)
        reference.reset(seed=episode)
        reference.set_state(ours.unwrapped.sim.qpos, ours.unwrapped.sim.qvel)
        for _ in range(300):
            action = rng.uniform(-0.5, 0.5, ours.action_space.shape)
            x_before = reference.data.qpos[0]
            obs, reward, terminated, truncated, _ = ours.step(action)
            reference_obs, reference_reward, reference_terminated, _, info = reference.step(action)
            if terminated or reference_terminated or truncated:
                break
            # Ant-v5 takes the forward velocity from the torso's body xpos, which mj_step
            # computes before its last integration, a sub-step behind qpos (up to 0.07 per
            # step here); the study's tasks and the planar v5 envs use qpos. Same footing:
            reference_reward += (reference.data.qpos[0] - x_before) / reference.dt - info["x_velocity"]
            np.testing.assert_allclose(obs, reference_obs, atol=1e-5)
            assert reward == pytest.approx(reference_reward, abs=1e-9)
            compared += 1
    assert compared >= 50  # enough steps before the random actions topple the robot


def test_reset_sets_the_state_and_keeps_the_clock() -> None:
    sim = Simulation(get_task("half_cheetah").spec)
    sim.step(np.ones(6))
    time = sim.time
    qpos, qvel = np.linspace(0, 0.8, 9), np.linspace(-1, 1, 9)
    sim.reset(qpos, qvel)
    np.testing.assert_array_equal(sim.qpos, qpos)
    np.testing.assert_array_equal(sim.qvel, qvel)
    assert sim.time == time > 0.0  # /clock must not jump back
    np.testing.assert_array_equal(sim.data.ctrl, 0.0)
    returned = sim.qpos
    returned[0] = 99.0  # a copy, not a view of the physics
    assert sim.qpos[0] == qpos[0]
    with pytest.raises(ValueError, match=r"qvel for 'half_cheetah' must have shape \(9,\)"):
        sim.reset(qpos, np.zeros(8))


def test_joint_table_and_efforts_for_the_bridge() -> None:
    sim = Simulation(get_task("ant").spec)
    assert sim.joints[0] == ("hip_1", 7, 6) and sim.joints[-1] == ("ankle_4", 14, 13)
    assert sim.actuator_names[:2] == ("hip_4", "ankle_4")  # ant.xml lists the 4th leg first
    action = np.zeros(8)
    action[0] = 0.5  # the hip_4 motor, gear 150
    sim.step(action)
    efforts = dict(zip(sim.joint_names, sim.joint_efforts()))
    assert efforts["hip_4"] == pytest.approx(75.0)
    assert sum(abs(v) for k, v in efforts.items() if k != "hip_4") == 0.0
    np.testing.assert_array_equal(sim.data.actuator_force, action)
    np.testing.assert_array_equal(sim.joint_positions(), sim.qpos[7:])
    np.testing.assert_array_equal(sim.joint_velocities(), sim.qvel[6:])


def test_floating_base_twist_is_in_the_body_frame() -> None:
    assert Simulation(get_task("hopper").spec).floating_base() is None
    sim = Simulation(get_task("ant").spec)
    qpos, qvel = sim.init_qpos, sim.init_qvel
    qpos[:3] = [1.0, 2.0, 0.6]
    qpos[3:7] = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]  # heading +y
    qvel[:6] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.3]  # moving along world +x: the body's -y
    sim.reset(qpos, qvel)
    base = sim.floating_base()
    np.testing.assert_array_equal(base.position, [1.0, 2.0, 0.6])
    np.testing.assert_allclose(base.orientation, qpos[3:7])
    np.testing.assert_allclose(base.linear_velocity, [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(base.angular_velocity, [0.0, 0.0, 0.3])


def _can_render() -> bool:
    try:
        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
        return True
    except Exception:  # no usable GL backend on this machine
        return False


@pytest.mark.skipif(not _can_render(), reason="no offscreen OpenGL (set MUJOCO_GL=egl or osmesa)")
def test_rgb_array_rendering() -> None:
    env = gym.make("SeRO/HopperNormal-v0", render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8 and image.std() > 0
    small = make_env("ant", render_mode="rgb_array", width=64, height=48)
    small.reset(seed=0)
    assert small.render().shape == (48, 64, 3)
    env.close()
    small.close()


def test_rendering_is_optional() -> None:
    env = make_env("half_cheetah")
    env.reset(seed=0)
    assert env.render() is None and env.sim._renderer is None
    with pytest.raises(ValueError, match="unsupported render_mode 'human'"):
        make_env("half_cheetah", render_mode="human")


def test_package_exports() -> None:
    assert sim_bridge.SeROEnv is SeROEnv and isinstance(make_env("ant"), SeROEnv)
