"""``sero render``: an offscreen video (GIF) of one deterministic episode of a checkpoint.

Offscreen rendering needs ``MUJOCO_GL=egl`` (or osmesa) in the environment before MuJoCo is
imported; the ``sero`` command sets it by default.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from sero_ros.core.agent import load_for_task
from sero_ros.tasks import get_task


class RenderError(OSError):
    """Offscreen rendering does not work in this environment (MUJOCO_GL, its GL library): an
    OSError, which the ``sero`` command reports as ``sero: error: ...`` with exit status 2."""


def check_offscreen() -> None:
    """RenderError naming MUJOCO_GL unless MuJoCo can make an offscreen renderer here: checked
    before the checkpoint and the episode, which a failing first frame would otherwise follow."""
    with warnings.catch_warnings(record=True) as warned:   # glfw says why only in warnings
        warnings.simplefilter("always")
        try:
            import mujoco   # reads MUJOCO_GL, and refuses a value it does not know

            mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), height=8, width=8).close()
            return
        except Exception as error:  # noqa: BLE001 - each GL backend fails in its own way (RuntimeError, FatalError, ...)
            failure = error
    why = str(warned[0].message) if warned else f"{type(failure).__name__}: {failure}"
    raise RenderError(f"offscreen rendering does not work with MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r} "
                      f"({why.strip()}); set MUJOCO_GL=egl (a GPU's or Mesa's EGL) or MUJOCO_GL=osmesa "
                      "(software, needs libOSMesa)")


def render_episode(checkpoint: Path, task_name: str, variant: str, out: Path, steps: int = 300,
                   every: int = 2, width: int = 320, height: int = 240, seed: int = 0) -> dict:
    """Run the checkpoint's mean action for ``steps`` steps and save every ``every``-th frame.

    Returns the episode's return (the env's reward: OOD states score 0 in the OOD task),
    whether the robot was in-distribution at the end, and the frame count.
    """
    import imageio.v2 as imageio

    check_offscreen()
    from sim_bridge.envs import make_env

    task = get_task(task_name)
    agent, _ = load_for_task(checkpoint, task_name, sigma_max_required=False)
    env = make_env(task_name, variant, render_mode="rgb_array", width=width, height=height)
    obs, info = env.reset(seed=seed)
    frames = [env.render()]
    total = 0.0
    for step in range(steps):
        obs, reward, terminated, truncated, info = env.step(agent.act(obs, deterministic=True))
        total += reward
        if step % every == every - 1:
            frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    frame_s = every * task.spec.dt
    imageio.mimsave(out, [np.asarray(f) for f in frames], duration=frame_s, loop=0)
    return {"out": str(out), "frames": len(frames), "return": total,
            "in_distribution_at_end": bool(info["in_distribution"])}
