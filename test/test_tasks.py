"""The ROS-free task definitions: numbers from docs/METHOD.md, checked against the models."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco reads it on import; the render test needs it

import subprocess
import sys

import mujoco
import numpy as np
import pytest

from sero_ros.tasks import EPISODE_STEPS, TASK_NAMES, Task, get_task
from sim_bridge.simulation import load_model

OBS_SIZES = {"half_cheetah": 17, "hopper": 11, "walker2d": 17, "ant": 27}
OOD_QPOS = {
    "half_cheetah": [0, -0.5, -2.879790833, 1.047196667, 0, 0, 0, 0, 0],
    "hopper": [-1.27287638, 0.10, -1.745327778, 0, 0, 0],
    "walker2d": [-1.27287638, 0.10, 1.5740085, -0.122172944, 0, -0.7853975, -0.122172944, 0,
                 -0.7853975],
}


def rest_state(task: Task) -> tuple[np.ndarray, np.ndarray]:
    model = load_model(task.spec.model_file)
    return model.qpos0.copy(), np.zeros(model.nv)


def test_names_and_unknown_name() -> None:
    assert TASK_NAMES == ("half_cheetah", "hopper", "walker2d", "ant")
    assert [get_task(name).spec.name for name in TASK_NAMES] == list(TASK_NAMES)
    assert EPISODE_STEPS == 1000
    with pytest.raises(ValueError, match="unknown task 'cheetah'.*half_cheetah, hopper, walker2d, ant"):
        get_task("cheetah")


def test_tasks_import_no_simulator_or_middleware() -> None:
    heavy = "{'mujoco', 'torch', 'rclpy', 'gymnasium'}"
    code = f"import sys, sero_ros.tasks; print(sorted({{m.split('.')[0] for m in sys.modules}} & {heavy}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("name", TASK_NAMES)
def test_spec_matches_the_model(name: str) -> None:
    spec = get_task(name).spec
    model = load_model(spec.model_file)
    assert spec.dt == pytest.approx(model.opt.timestep * spec.frame_skip, rel=1e-12)
    one_dof_types = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    one_dof = [model.joint(j).name for j in range(model.njnt) if int(model.jnt_type[j]) in one_dof_types]
    assert spec.joint_names == tuple(one_dof)
    assert spec.floating_base == (int(model.jnt_type[0]) == int(mujoco.mjtJoint.mjJNT_FREE))
    assert spec.action_size == model.nu


def test_study_coefficients() -> None:
    table = {"half_cheetah": (3, 0.5, 0.1, 0.0, 5), "hopper": (0.5, 0.5, 1e-3, 1.0, 4),
             "walker2d": (1, 0.3, 1e-3, 1.0, 4), "ant": (1, 0.1, 0.5, 1.0, 5)}
    for name, row in table.items():
        s = get_task(name).spec
        assert (s.aux_coef, s.upc_coef, s.ctrl_cost_weight, s.healthy_reward, s.frame_skip) == row


@pytest.mark.parametrize("name", TASK_NAMES)
def test_observation_layout(name: str) -> None:
    task = get_task(name)
    qpos, qvel = rest_state(task)
    qpos = qpos + np.arange(qpos.size) * 0.01
    qvel = np.linspace(-50.0, 50.0, qvel.size)
    obs = task.observation(qpos, qvel)
    assert obs.dtype == np.float32 and obs.shape == (OBS_SIZES[name],) == (task.spec.obs_size,)
    skip = 2 if name == "ant" else 1  # x (and y) are left out
    expected_vel = np.clip(qvel, -10, 10) if name in ("hopper", "walker2d") else qvel
    np.testing.assert_allclose(obs, np.concatenate([qpos[skip:], expected_vel]), rtol=1e-6)


def test_task_reward_by_hand() -> None:
    cheetah = get_task("half_cheetah")
    before, after = np.zeros(9), np.zeros(9)
    after[0] = 0.1  # 0.1 m in dt = 0.05 s: 2 m/s
    reward = cheetah.task_reward(before, after, np.zeros(9), np.full(6, 0.5))
    assert reward == pytest.approx(2.0 - 0.1 * 6 * 0.25)

    hopper = get_task("hopper")
    before = np.array([0.0, 1.25, 0, 0, 0, 0])
    after = before + [0.008, 0, 0, 0, 0, 0]  # 1 m/s
    action = np.array([1.0, 0.0, -1.0])
    assert hopper.task_reward(before, after, np.zeros(6), action) == pytest.approx(1.0 - 2e-3 + 1.0)
    fallen = after.copy()
    fallen[1] = 0.5  # no alive bonus out of distribution in the Normal task ...
    assert hopper.task_reward(before, fallen, np.zeros(6), action) == pytest.approx(1.0 - 2e-3)
    # ... and always in the OOD task, as the study's OOD tasks pay it
    assert hopper.task_reward(before, fallen, np.zeros(6), action, ood_task=True) == pytest.approx(1.0 - 2e-3 + 1.0)

    ant = get_task("ant")
    before = np.array([0, 0, 0.75, 1, 0, 0, 0] + [0] * 8, dtype=float)
    after = before.copy()
    after[0], after[1] = -0.05, 3.0  # backwards 1 m/s; sideways motion does not count
    assert ant.task_reward(before, after, np.zeros(14), np.ones(8)) == pytest.approx(-1.0 - 0.5 * 8 + 1.0)


def _with(values: np.ndarray, index: int, value: float) -> np.ndarray:
    """A copy of ``values`` with one element changed."""
    values = values.copy()
    values[index] = value
    return values


def test_half_cheetah_predicate() -> None:
    task = get_task("half_cheetah")
    qpos, qvel = rest_state(task)
    assert task.is_in_distribution(_with(qpos, 2, np.pi / 2), qvel)
    assert task.is_in_distribution(_with(qpos, 2, -np.pi / 2), qvel)
    assert not task.is_in_distribution(_with(qpos, 2, np.pi / 2 + 1e-6), qvel)
    assert not task.is_in_distribution(_with(qpos, 2, -3.0), qvel)


def test_hopper_predicate() -> None:
    task = get_task("hopper")
    qpos, qvel = rest_state(task)
    assert task.is_in_distribution(qpos, qvel)
    assert not task.is_in_distribution(_with(qpos, 1, 0.7), qvel)
    assert task.is_in_distribution(_with(qpos, 1, 0.71), qvel)
    assert not task.is_in_distribution(_with(qpos, 2, 0.2), qvel)
    assert task.is_in_distribution(_with(qpos, 2, -0.19), qvel)
    assert not task.is_in_distribution(_with(qpos, 4, 100.0), qvel)
    assert task.is_in_distribution(_with(qpos, 0, 500.0), qvel)  # x is free
    assert not task.is_in_distribution(qpos, _with(qvel, 0, -100.0))
    assert not task.is_in_distribution(_with(qpos, 0, np.nan), qvel)


def test_walker2d_predicate() -> None:
    task = get_task("walker2d")
    qpos, qvel = rest_state(task)
    assert task.is_in_distribution(qpos, qvel)
    for height, ok in [(0.9, False), (0.91, True), (1.99, True), (2.0, False)]:
        assert task.is_in_distribution(_with(qpos, 1, height), qvel) == ok
    for angle, ok in [(0.3, False), (0.29, True), (-0.29, True), (-0.3, False)]:
        assert task.is_in_distribution(_with(qpos, 2, angle), qvel) == ok


def test_ant_predicate() -> None:
    task = get_task("ant")
    qpos, qvel = rest_state(task)
    assert task.is_in_distribution(qpos, qvel)
    for z, ok in [(0.2, True), (0.19, False), (1.5, True), (1.51, False)]:
        assert task.is_in_distribution(_with(qpos, 2, z), qvel) == ok
    for tilt_deg, ok in [(89.0, True), (91.0, False), (180.0, False)]:
        half = np.radians(tilt_deg) / 2
        for axis in ([1, 0, 0], [0, 1, 0]):  # any horizontal axis
            tilted = qpos.copy()
            tilted[3:7] = [np.cos(half), *(np.sin(half) * np.array(axis, dtype=float))]
            assert task.is_in_distribution(tilted, qvel) == ok
            tilted[3:7] *= 2.0  # the sign test holds for an unnormalised quaternion too
            assert task.is_in_distribution(tilted, qvel) == ok
    yawed = qpos.copy()
    yawed[3:7] = [0.0, 0.0, 0.0, 1.0]  # heading turned by pi: still upright
    assert task.is_in_distribution(yawed, qvel)
    assert not task.is_in_distribution(qpos, _with(qvel, 3, np.inf))


@pytest.mark.parametrize("name", TASK_NAMES)
def test_normal_spawn_is_noisy_rest_pose_in_distribution(name: str) -> None:
    task = get_task(name)
    init_qpos, init_qvel = rest_state(task)
    rng = np.random.default_rng(0)
    pos_noise = 0.1 if name in ("half_cheetah", "ant") else 5e-3
    vel_devs = []
    for _ in range(200):
        qpos, qvel = task.normal_spawn(rng, init_qpos, init_qvel)
        assert task.is_in_distribution(qpos, qvel)
        if name == "ant":
            assert np.linalg.norm(qpos[3:7]) == pytest.approx(1.0)
            qpos = np.concatenate([qpos[:3], qpos[7:]])
            init = np.concatenate([init_qpos[:3], init_qpos[7:]])
        else:
            init = init_qpos
        assert np.all(np.abs(qpos - init) <= pos_noise)
        assert np.any(qpos != init)
        vel_devs.append(qvel - init_qvel)
    vel_devs = np.array(vel_devs)
    if name in ("half_cheetah", "ant"):  # N(0, 0.1)
        assert np.std(vel_devs) == pytest.approx(0.1, rel=0.1)
    else:  # U(+-0.005)
        assert np.max(np.abs(vel_devs)) <= 5e-3
        assert np.std(vel_devs) == pytest.approx(5e-3 / np.sqrt(3), rel=0.1)
    a = task.normal_spawn(np.random.default_rng(7), init_qpos, init_qvel)
    b = task.normal_spawn(np.random.default_rng(7), init_qpos, init_qvel)
    np.testing.assert_array_equal(np.concatenate(a), np.concatenate(b))


@pytest.mark.parametrize("name", ["half_cheetah", "hopper", "walker2d"])
def test_planar_ood_spawn_is_the_study_pose(name: str) -> None:
    task = get_task(name)
    init_qpos, init_qvel = rest_state(task)
    qpos, qvel = task.ood_spawn(np.random.default_rng(1), init_qpos, init_qvel)
    np.testing.assert_array_equal(qpos, OOD_QPOS[name])
    assert not task.is_in_distribution(qpos, qvel)
    if name == "half_cheetah":
        assert np.all(qvel != 0) and np.max(np.abs(qvel)) < 1.0
    else:
        np.testing.assert_array_equal(qvel, np.zeros_like(init_qvel))


def test_ant_ood_spawn_is_flipped_rest_pose() -> None:
    task = get_task("ant")
    init_qpos, init_qvel = rest_state(task)
    qpos, qvel = task.ood_spawn(np.random.default_rng(1), init_qpos, init_qvel)
    assert not task.is_in_distribution(qpos, qvel)
    assert qpos[2] == 0.25
    np.testing.assert_allclose(qpos[3:7], [0.0, 1.0, 0.0, 0.0], atol=1e-12)  # pi about world x
    np.testing.assert_array_equal(qpos[7:], init_qpos[7:])
    np.testing.assert_array_equal(qpos[:2], init_qpos[:2])
    np.testing.assert_array_equal(qvel, np.zeros(14))
    # Flipping a yawed torso rotates about the world x axis, not the body's.
    yawed = init_qpos.copy()
    yawed[3:7] = [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]
    flipped, _ = task.ood_spawn(np.random.default_rng(1), yawed, init_qvel)
    np.testing.assert_allclose(flipped[3:7], [0, np.cos(np.pi / 4), -np.sin(np.pi / 4), 0], atol=1e-12)


@pytest.mark.parametrize("rooty, wrapped", [(0.3, 0.3), (np.pi, np.pi), (-np.pi, -np.pi),
                                            (2 * np.pi - 0.1, -0.1), (-2 * np.pi + 0.2, 0.2),
                                            (-2.88 - 1.0, -3.88 + 2 * np.pi)])
def test_half_cheetah_pitch_is_wrapped_once_in_observation_and_predicate(rooty: float, wrapped: float) -> None:
    cheetah = get_task("half_cheetah")
    qpos = np.zeros(9)
    qpos[2] = rooty
    obs = cheetah.observation(qpos, np.zeros(9))
    assert obs[1] == pytest.approx(wrapped, abs=1e-6)  # obs[0] is rootz, obs[1] rooty
    assert cheetah.is_in_distribution(qpos, np.zeros(9)) == (abs(wrapped) <= np.pi / 2)


def test_half_cheetah_turned_over_backwards_counts_as_back_once_upright() -> None:
    # Turning over the other way from the OOD spawn's -2.88 reaches -2 pi: upright again.
    cheetah = get_task("half_cheetah")
    qpos = np.zeros(9)
    qpos[2] = -2 * np.pi + 0.05
    assert cheetah.is_in_distribution(qpos, np.zeros(9))


def test_ood_episode_scores_in_distribution_states_and_terminates_on_leaving_again() -> None:
    from sero_ros.tasks import OodEpisode

    episode = OodEpisode(been_in_distribution=False)   # spawned out of distribution
    assert episode.step(5.0, False) == (0.0, False)     # OOD states score 0, lying is no termination
    assert episode.step(2.0, True) == (2.0, False)      # up: scored
    assert episode.step(3.0, False) == (0.0, True)      # down again: the episode ends
    assert OodEpisode(been_in_distribution=True).step(1.0, False) == (0.0, True)
