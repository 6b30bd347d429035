"""Short clips of recorded episodes, rendered with MuJoCo's offscreen renderer, for the report.

A recording holds observations, not simulator states; for the MuJoCo locomotion tasks the
observation is qpos without the forward position, then qvel, so each step's pose is put back with
the forward position at 0 (the tracking camera follows the body either way) and rendered. Tasks
whose observation is laid out otherwise get no clip, with the reason said. Rendering needs an
OpenGL context without a display: EGL (MUJOCO_GL=egl, set here unless the user chose otherwise).
"""

from __future__ import annotations

import io
import os

import numpy as np

CLIP_STEPS = 200  # at most this many steps of an episode are shown
STRIDE = 2  # every STRIDE-th step becomes a frame
SIZE = (240, 180)  # pixels: two clips stay near 1 MB of page


class ClipError(RuntimeError):
    """No clip could be rendered; the message says why."""


def render_gif(env_id: str, states: np.ndarray, fps: float) -> bytes:
    """An animated GIF of `states` (one episode's observations, in order) posed in `env_id`."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym
    from PIL import Image

    try:
        env = gym.make(env_id, render_mode="rgb_array", width=SIZE[0], height=SIZE[1])
    except gym.error.Error as err:
        raise ClipError(f"{env_id!r} is not a registered gymnasium task: {err}") from err
    try:
        model = getattr(env.unwrapped, "model", None)
        if model is None or states.shape[1] != model.nq - 1 + model.nv:
            raise ClipError(
                f"{env_id}'s observations are not qpos without the forward position plus qvel: cannot pose it"
            )
        env.reset(seed=0)
        frames = []
        for obs in states[:CLIP_STEPS:STRIDE]:
            qpos = np.r_[0.0, obs[: model.nq - 1]]
            env.unwrapped.set_state(qpos, obs[model.nq - 1 :])
            frames.append(Image.fromarray(env.render()))
    except ClipError:
        raise
    except (RuntimeError, ImportError, OSError, AttributeError) as err:  # no EGL, no driver, no context
        raise ClipError(f"MuJoCo could not render {env_id} offscreen ({type(err).__name__}: {err})") from err
    finally:
        env.close()
    buf = io.BytesIO()
    duration = max(20, round(1000 * STRIDE / fps))
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=duration, loop=0)
    return buf.getvalue()
