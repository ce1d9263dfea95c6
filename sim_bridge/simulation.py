"""The MuJoCo simulation of a task's robot.

One definition of the physics, used by the gymnasium envs and by the ROS sim_bridge node:
it loads the robot's model (gymnasium's, for the four robots here), resets to given states
and advances one control step (``frame_skip`` physics steps) per action. It knows nothing
of rewards or episodes; those belong to the task (``sero_ros.tasks``).
"""
from __future__ import annotations

import importlib.resources
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np

from sero_ros.tasks import TaskSpec


class JointIndex(NamedTuple):
    """Where a 1-DOF joint's position and velocity live in ``qpos`` and ``qvel``."""

    name: str
    qpos_index: int
    qvel_index: int


class BaseState(NamedTuple):
    """Pose and twist of a floating base, as nav_msgs/Odometry carries them."""

    position: np.ndarray
    """x, y, z in the world frame."""
    orientation: np.ndarray
    """Unit quaternion (w, x, y, z), body to world."""
    linear_velocity: np.ndarray
    """In the body frame (Odometry's twist is in the child frame)."""
    angular_velocity: np.ndarray
    """In the body frame."""


def model_path(model_file: str) -> Path:
    """Where a task's MuJoCo model is: a bare file name is one of gymnasium's models, inside
    the installed gymnasium package (the four robots here); a name with a directory part is
    a path to a model file of your own (a robot you add, docs/DESIGN.md "Adding a robot")."""
    if Path(model_file).name != model_file:
        path = Path(model_file)
        if not path.is_file():
            raise FileNotFoundError(f"MuJoCo model file {model_file!r} not found")
        return path
    path = Path(str(importlib.resources.files("gymnasium"))) / "envs" / "mujoco" / "assets" / model_file
    if not path.is_file():
        raise FileNotFoundError(f"MuJoCo model {model_file!r} not found in the installed gymnasium ({path})")
    return path


def load_model(model_file: str) -> mujoco.MjModel:
    """Compile a task's model (``model_path``)."""
    spec = mujoco.MjSpec.from_file(str(model_path(model_file)))
    # MuJoCo 4 deprecates <compiler settotalmass> (half_cheetah.xml) and logs a warning to
    # MUJOCO_LOG.TXT in the working directory on every load; apply it the recommended way.
    total_mass = spec.compiler.settotalmass
    spec.compiler.settotalmass = -1.0
    model = spec.compile()
    if total_mass > 0:
        mujoco.mj_setTotalmass(model, total_mass)
        mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


class Simulation:
    """A MuJoCo model and its state, stepped one control period at a time.

    Sim time (``time``) never goes backwards, not even on ``reset``: the ROS bridge
    publishes it on /clock, which must be monotonic.
    """

    def __init__(self, spec: TaskSpec) -> None:
        self.spec = spec
        self.model = load_model(spec.model_file)
        self.data = mujoco.MjData(self.model)
        model_dt = self.model.opt.timestep * spec.frame_skip
        if not math.isclose(model_dt, spec.dt, rel_tol=1e-9):
            raise ValueError(f"task {spec.name!r}: spec.dt={spec.dt} but the model's timestep "
                             f"x frame_skip = {model_dt}")
        m = self.model
        one_dof = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        self.joints: tuple[JointIndex, ...] = tuple(
            JointIndex(m.joint(j).name, int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]))
            for j in range(m.njnt) if int(m.jnt_type[j]) in one_dof)
        """Every 1-DOF joint (hinge or slide, planar root joints included), in qpos order."""
        # The nodes build qpos from a JointState by the task's joint names, in their order.
        model_joints = tuple(joint.name for joint in self.joints)
        if model_joints != tuple(spec.joint_names):
            raise ValueError(f"task {spec.name!r}: joint_names {list(spec.joint_names)} are not the 1-DOF joints of "
                             f"{spec.model_file} in qpos order, {list(model_joints)}")
        if m.nu != spec.action_size:
            raise ValueError(f"task {spec.name!r}: action_size {spec.action_size} but {spec.model_file} has "
                             f"{m.nu} actuators")
        free = [j for j in range(m.njnt) if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)]
        self._free_joint = free[0] if free else None
        # Hopper's and Walker2d's actuators are unnamed: name them by the joint they drive.
        self.actuator_names: tuple[str, ...] = tuple(
            m.actuator(a).name or m.joint(m.actuator_trnid[a, 0]).name for a in range(m.nu))
        """One name per actuator, in the order of the action vector."""
        # The policy acts in the control range (its tanh is scaled to it), and ``step`` clips
        # a command to it: an actuator without one would have every command clipped to 0.
        unlimited = [name for name, limited in zip(self.actuator_names, m.actuator_ctrllimited) if not limited]
        if unlimited:
            raise ValueError(f"task {spec.name!r}: actuator(s) {', '.join(unlimited)} of {spec.model_file} have no "
                             "control range; give each a ctrlrange (the policy's actions are bounded by it)")
        self._renderer: mujoco.Renderer | None = None
        self.reset(self.init_qpos, self.init_qvel)

    # --- state -----------------------------------------------------------------------
    @property
    def qpos(self) -> np.ndarray:
        """Generalised positions (a copy)."""
        return self.data.qpos.copy()

    @property
    def qvel(self) -> np.ndarray:
        """Generalised velocities (a copy)."""
        return self.data.qvel.copy()

    @property
    def time(self) -> float:
        """Simulated seconds since construction."""
        return float(self.data.time)

    @property
    def dt(self) -> float:
        """Seconds of sim time per ``step``."""
        return self.spec.dt

    @property
    def init_qpos(self) -> np.ndarray:
        """The model's rest pose (``qpos0``)."""
        return self.model.qpos0.copy()

    @property
    def init_qvel(self) -> np.ndarray:
        return np.zeros(self.model.nv)

    @property
    def action_low(self) -> np.ndarray:
        return self.model.actuator_ctrlrange[:, 0].copy()

    @property
    def action_high(self) -> np.ndarray:
        return self.model.actuator_ctrlrange[:, 1].copy()

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the 1-DOF joints, in qpos order."""
        return tuple(joint.name for joint in self.joints)

    def joint_positions(self) -> np.ndarray:
        """Position of each joint in ``joints``."""
        return self.data.qpos[[j.qpos_index for j in self.joints]].copy()

    def joint_velocities(self) -> np.ndarray:
        """Velocity of each joint in ``joints``."""
        return self.data.qvel[[j.qvel_index for j in self.joints]].copy()

    def joint_efforts(self) -> np.ndarray:
        """Actuator force or torque at each joint in ``joints`` (0 where none acts)."""
        return self.data.qfrc_actuator[[j.qvel_index for j in self.joints]].copy()

    def floating_base(self) -> BaseState | None:
        """Pose and twist of the free joint's body, or None for a model without one."""
        if self._free_joint is None:
            return None
        qpos_at = self.model.jnt_qposadr[self._free_joint]
        qvel_at = self.model.jnt_dofadr[self._free_joint]
        orientation = self.data.qpos[qpos_at + 3:qpos_at + 7].copy()
        # MuJoCo's free-joint velocity is linear in the world frame, angular in the body frame.
        inverse = np.empty(4)
        mujoco.mju_negQuat(inverse, orientation)
        linear = np.empty(3)
        mujoco.mju_rotVecQuat(linear, self.data.qvel[qvel_at:qvel_at + 3], inverse)
        return BaseState(self.data.qpos[qpos_at:qpos_at + 3].copy(), orientation, linear,
                         self.data.qvel[qvel_at + 3:qvel_at + 6].copy())

    # --- dynamics --------------------------------------------------------------------
    def reset(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put the robot in state (qpos, qvel) with zero control; sim time keeps running."""
        qpos = self.checked("qpos", qpos, self.model.nq)
        qvel = self.checked("qvel", qvel, self.model.nv)
        time = self.data.time
        mujoco.mj_resetData(self.model, self.data)
        self.data.time = time
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)

    def step(self, action: np.ndarray) -> np.ndarray:
        """Apply ``action`` (clipped to the control range) for one control period.

        Returns the action actually applied. ValueError for a wrong length or a
        non-finite value: a bad command must not reach the physics.
        """
        action = self.checked("action", action, self.model.nu)
        applied = np.clip(action, self.model.actuator_ctrlrange[:, 0], self.model.actuator_ctrlrange[:, 1])
        self.data.ctrl[:] = applied
        mujoco.mj_step(self.model, self.data, nstep=self.spec.frame_skip)
        return applied

    def checked(self, what: str, values: Sequence[float], size: int) -> np.ndarray:
        """``values`` as a float64 vector; ValueError, naming ``what`` and the problem, unless it
        has ``size`` values, all finite (a bad command or state must not reach the physics)."""
        array = np.asarray(values, dtype=np.float64)
        if array.shape != (size,):
            raise ValueError(f"{what} for {self.spec.name!r} must have shape ({size},), "
                             f"got shape {array.shape}")
        bad = np.flatnonzero(~np.isfinite(array))
        if bad.size:
            raise ValueError(f"{what} has non-finite values at indices {bad.tolist()}: {array[bad].tolist()}")
        return array

    # --- rendering -------------------------------------------------------------------
    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """RGB image (height, width, 3) from a camera tracking the robot's root body.

        The renderer is created on first use (offscreen: set MUJOCO_GL=egl or osmesa).
        """
        if self._renderer is None or (self._renderer.width, self._renderer.height) != (width, height):
            self.close()
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        camera.trackbodyid = 1  # the root body (torso) of every model here
        camera.distance = 4.0
        camera.elevation = -20.0
        camera.azimuth = 90.0
        self._renderer.update_scene(self.data, camera)
        return self._renderer.render()

    def close(self) -> None:
        """Release the renderer, if one was made."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
