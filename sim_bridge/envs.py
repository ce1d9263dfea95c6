"""The SeRO gymnasium envs: each task's Normal and OOD variant on the shared Simulation.

Importing this module registers ``SeRO/<Robot>Normal-v0`` and ``SeRO/<Robot>OOD-v0`` for
every task (e.g. ``gymnasium.make("SeRO/HalfCheetahOOD-v0")`` after ``import sim_bridge``).

- Normal: reward r^e; terminated when the state leaves the task's distribution.
- OOD: spawned out of distribution; reward r^e in-distribution and 0 outside it;
  terminated only when the robot, having been in-distribution in this episode, leaves again.
Both truncate after ``EPISODE_STEPS`` steps. ``info`` always has ``task_reward`` (raw r^e of
the step, also in OOD states; 0.0 on reset), ``in_distribution`` and ``x_position``.
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sero_ros.tasks import EPISODE_STEPS, TASK_NAMES, VARIANTS, OodEpisode, Task, get_task
from sim_bridge.simulation import Simulation

_ID_SUFFIX = {"normal": "Normal", "ood": "OOD"}


def env_id(task_name: str, variant: str) -> str:
    """The registered gymnasium id, e.g. ``env_id("hopper", "ood") == "SeRO/HopperOOD-v0"``."""
    return f"SeRO/{get_task(task_name).spec.env_prefix}{_ID_SUFFIX[_checked_variant(variant)]}-v0"


def _checked_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid variants: {', '.join(VARIANTS)}")
    return variant


def spawn(task: Task, sim: Simulation, variant: str, rng: np.random.Generator) -> None:
    """Reset ``sim`` to an initial state of ``variant`` drawn from ``rng``.

    The one place that starts an episode: the envs' ``reset`` and sim_bridge_node's
    /sim/reset both call it, so the same seed gives the same initial state in both.
    """
    draw = task.normal_spawn if _checked_variant(variant) == "normal" else task.ood_spawn
    sim.reset(*draw(rng, sim.init_qpos, sim.init_qvel))


class SeROEnv(gym.Env[np.ndarray, np.ndarray]):
    """A task's Normal or OOD variant as a gymnasium env (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, task: str | Task, variant: str = "normal", render_mode: str | None = None,
                 width: int = 320, height: int = 240) -> None:
        self.task = get_task(task) if isinstance(task, str) else task
        self.variant = _checked_variant(variant)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}; supported: rgb_array")
        self.render_mode = render_mode
        self.width, self.height = width, height
        self.sim = Simulation(self.task.spec)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.task.spec.dt)}
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.task.spec.obs_size,), np.float32)
        self.action_space = spaces.Box(self.sim.action_low.astype(np.float32),
                                       self.sim.action_high.astype(np.float32), dtype=np.float32)
        self._steps = 0
        self._ood_episode = OodEpisode(been_in_distribution=False)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        spawn(self.task, self.sim, self.variant, self.np_random)
        self._steps = 0
        qpos, qvel = self.sim.qpos, self.sim.qvel
        in_distribution = self.task.is_in_distribution(qpos, qvel)
        self._ood_episode = OodEpisode(been_in_distribution=in_distribution)
        return self.task.observation(qpos, qvel), self._info(qpos, 0.0, in_distribution)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        qpos_before = self.sim.qpos
        applied = self.sim.step(action)
        qpos, qvel = self.sim.qpos, self.sim.qvel
        task_reward = self.task.task_reward(qpos_before, qpos, qvel, applied, ood_task=self.variant == "ood")
        in_distribution = self.task.is_in_distribution(qpos, qvel)
        self._steps += 1
        if self.variant == "normal":
            reward, terminated = task_reward, not in_distribution
        else:
            reward, terminated = self._ood_episode.step(task_reward, in_distribution)
        truncated = self._steps >= EPISODE_STEPS
        return (self.task.observation(qpos, qvel), reward, terminated, truncated,
                self._info(qpos, task_reward, in_distribution))

    def _info(self, qpos: np.ndarray, task_reward: float, in_distribution: bool) -> dict[str, Any]:
        return {"task_reward": task_reward, "in_distribution": in_distribution,
                "x_position": self.task.forward_position(qpos)}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return self.sim.render(self.width, self.height)

    def close(self) -> None:
        self.sim.close()


def make_env(task_name: str, variant: str = "normal", **kwargs: Any) -> SeROEnv:
    """A new env without gymnasium's wrappers (the fast path for training loops)."""
    return SeROEnv(task_name, variant, **kwargs)


ENV_IDS: tuple[str, ...] = tuple(env_id(name, variant) for name in TASK_NAMES for variant in VARIANTS)
"""Every registered id, Normal then OOD for each task in ``TASK_NAMES`` order."""

for _name in TASK_NAMES:
    for _variant in VARIANTS:
        gym.register(id=env_id(_name, _variant), entry_point=f"{__name__}:SeROEnv",
                     kwargs={"task": _name, "variant": _variant})
