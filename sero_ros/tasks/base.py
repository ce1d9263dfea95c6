"""What a robot task is, independent of any simulator or middleware.

A task turns the robot's generalised state (MuJoCo-ordered ``qpos`` and ``qvel``) into the
policy's observation, scores a transition with the task reward, says whether a state is
in-distribution (the Normal task's "not terminated" predicate) and gives the Normal and
OOD spawn states. The gymnasium envs in ``sim_bridge`` and the ROS nodes both call these
functions, so offline and online compute the same numbers.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

EPISODE_STEPS = 1000
"""Time limit of every task's episode (a truncation, not a termination)."""
VARIANTS: tuple[str, ...] = ("normal", "ood")
"""The two tasks of each robot: the Normal task and the OOD task (their spawns)."""


@dataclass
class OodEpisode:
    """The study's OOD-task episode rules, for one episode: r^e counts only in-distribution
    states (OOD states score 0), and a robot that has been in-distribution in the episode and
    leaves again ends it (a termination). The gymnasium OOD envs and policy_node's retraining
    (sero_ros.runtime.recovery) both follow them through this class."""

    been_in_distribution: bool
    """Whether the episode's states so far (its first included) were ever in-distribution."""

    def step(self, task_reward: float, in_distribution: bool) -> tuple[float, bool]:
        """The reward of a step that ended in a state ``in_distribution`` or not, and
        whether it terminates the episode."""
        terminated = self.been_in_distribution and not in_distribution
        self.been_in_distribution |= in_distribution
        return (task_reward if in_distribution else 0.0), terminated


@dataclass(frozen=True)
class TaskSpec:
    """Static facts about a robot task."""

    name: str
    """Registry key, also the ``task`` ROS parameter: ``half_cheetah``, ``hopper``, ..."""
    env_prefix: str
    """Prefix of the gymnasium ids: ``SeRO/<env_prefix>Normal-v0``."""
    model_file: str
    """The robot's MuJoCo model: a bare file name is gymnasium's (loaded from the installed
    package, as for the four robots here); a path with a directory part is your own file."""
    frame_skip: int
    """MuJoCo steps per control step."""
    dt: float
    """Control period in seconds: model timestep times frame_skip."""
    joint_names: tuple[str, ...]
    """The 1-DOF joints in qpos order (planar root joints included); the free joint of a
    floating base is not listed."""
    floating_base: bool
    """True when qpos starts with a free joint (x y z qw qx qy qz), carried on /odom."""
    obs_size: int
    action_size: int
    ctrl_cost_weight: float
    healthy_reward: float
    """Alive bonus per step (0 for HalfCheetah): in the Normal task while in-distribution, in
    the OOD task always (``Task.task_reward``)."""
    aux_coef: float
    """The study's lambda for this task (docs/METHOD.md)."""
    upc_coef: float
    """The study's c for this task (docs/METHOD.md)."""
    own_criterion_epsilon: float = 0.4
    """The study's epsilon of the own criterion (SeRO+OC): in-distribution while d^u < epsilon."""
    state_bound: float = 1e6
    """Largest magnitude of a qpos or qvel value taken as a reading of the robot. A larger one
    is a sensor glitch, not physics; and from about 1e17 on, though finite, it overflows the
    float32 products of the networks, so d^u would come out NaN (``Task.checked_observation``)."""


class Task(ABC):
    """A robot task. Subclasses fill ``spec`` and the state-dependent methods.

    Tasks are stateless: every method is a pure function of its arguments.
    """

    spec: TaskSpec

    @abstractmethod
    def observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """The policy's observation (float32, length ``spec.obs_size``)."""

    def checked_observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """``observation`` of a state read from a robot, refused (ValueError naming the values)
        when a value is not finite or beyond ``spec.state_bound``: what the nodes act on."""
        for name, values in (("qpos", np.asarray(qpos, dtype=np.float64)),
                             ("qvel", np.asarray(qvel, dtype=np.float64))):
            bad = np.flatnonzero(~(np.abs(values) <= self.spec.state_bound))   # NaN fails too
            if bad.size:
                shown = ", ".join(f"{name}[{i}]={values[i]:g}" for i in bad[:4])
                raise ValueError(f"state values beyond the bound {self.spec.state_bound:g} or not finite: {shown}"
                                 + (f" and {bad.size - 4} more" if bad.size > 4 else ""))
        return self.observation(qpos, qvel)

    @abstractmethod
    def is_in_distribution(self, qpos: np.ndarray, qvel: np.ndarray) -> bool:
        """True while the Normal task would not terminate in this state."""

    def forward_position(self, qpos: np.ndarray) -> float:
        """The x position whose rate of change is the forward-velocity reward.

        ``qpos[0]`` for every robot here: the planar ``rootx`` slide, or the free joint's x.
        """
        return float(qpos[0])

    def task_reward(self, qpos_before: np.ndarray, qpos_after: np.ndarray,
                    qvel_after: np.ndarray, action: np.ndarray, ood_task: bool = False) -> float:
        """r^e of one control step: forward velocity - control cost + alive bonus.

        The alive bonus is paid while the state after the step is in-distribution in the
        Normal task (gymnasium v5), and on every step in the OOD task (``ood_task``), as in
        the study's OOD tasks. ``action`` is the control actually applied (``Simulation.step``
        returns it, clipped).
        """
        velocity = (self.forward_position(qpos_after) - self.forward_position(qpos_before)) / self.spec.dt
        ctrl_cost = self.spec.ctrl_cost_weight * float(np.sum(np.square(action)))
        alive = (self.spec.healthy_reward if ood_task or self.is_in_distribution(qpos_after, qvel_after)
                 else 0.0)
        return float(velocity - ctrl_cost + alive)

    @abstractmethod
    def normal_spawn(self, rng: np.random.Generator, init_qpos: np.ndarray,
                     init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Initial state of the Normal task: the model's rest pose plus the standard noise."""

    @abstractmethod
    def ood_spawn(self, rng: np.random.Generator, init_qpos: np.ndarray,
                  init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Initial state of the OOD task (upside down / lying on the floor)."""


class PlanarWalker(Task):
    """Hopper and Walker2d: planar robots whose observation clips qvel, whose Normal spawn
    is the rest pose with small uniform noise on both qpos and qvel, and whose OOD spawn is
    a fixed lying pose at rest. Subclasses set ``spec`` and ``ood_qpos``."""

    ood_qpos: np.ndarray
    velocity_clip = 10.0
    spawn_noise = 5e-3

    def observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        return np.concatenate([qpos[1:], np.clip(qvel, -self.velocity_clip, self.velocity_clip)]).astype(np.float32)

    def normal_spawn(self, rng: np.random.Generator, init_qpos: np.ndarray,
                     init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qpos = init_qpos + rng.uniform(-self.spawn_noise, self.spawn_noise, size=init_qpos.shape)
        qvel = init_qvel + rng.uniform(-self.spawn_noise, self.spawn_noise, size=init_qvel.shape)
        return qpos, qvel

    def ood_spawn(self, rng: np.random.Generator, init_qpos: np.ndarray,
                  init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.ood_qpos.copy(), np.zeros_like(init_qvel)
