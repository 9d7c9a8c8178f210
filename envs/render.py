"""Offscreen pictures of lanes of the MJX env through C MuJoCo's renderer.

MuJoCo picks its GL backend when it is first imported, so set it before that: on a
CPU machine ``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`` (Debian: ``apt-get install
libosmesa6``), on a GPU machine ``MUJOCO_GL=egl``. The ``duskill-mjx`` CLI does this
itself (osmesa when no display and nothing is set).
"""

from __future__ import annotations

import copy
import os
from typing import Optional, Sequence

import numpy as np


def _lane_mj_model(env, bases: np.ndarray):
    """A copy of ``env.mj_model`` with the object bases at ``bases`` (3, 3), the rows
    :meth:`envs.MultiStageEnv.lane_model` sets in the MJX model of the lane."""
    model = copy.copy(env.mj_model)  # MjModel's copy is a deep copy: env's model stays
    model.body_pos[env._ids.base_bodies] = bases
    return model


def render_frames(env, states: Sequence, camera: str = "front", height: int = 480,
                  width: int = 640) -> list[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of single-lane ``brax State``s of ``env``."""
    import mujoco

    from envs.multistage import base_positions

    if not states:
        return []
    layouts = [np.asarray(base_positions(s.pipeline_state.task.layout)) for s in states]
    model = _lane_mj_model(env, layouts[0])
    # a fresh MjData filled with the state's positions: mjx.get_data (mujoco-mjx 3.17)
    # hands back data whose inertia warning is already raised (DOF 13, the door hinge),
    # which C MuJoCo then prints, though the same qpos in a fresh MjData raises none
    data = mujoco.MjData(model)
    frames = []
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:  # mujoco raises FatalError or ImportError by backend
        raise RuntimeError(
            f"cannot create an offscreen GL context ({e}); set MUJOCO_GL=osmesa and "
            "PYOPENGL_PLATFORM=osmesa (apt-get install libosmesa6) or MUJOCO_GL=egl before "
            "mujoco is imported") from e
    with renderer:
        for state, bases in zip(states, layouts):
            model.body_pos[env._ids.base_bodies] = bases  # states may come from other lanes
            src = state.pipeline_state.data
            data.qpos[:] = np.asarray(src.qpos)
            data.qvel[:] = np.asarray(src.qvel)
            data.mocap_pos[:] = np.asarray(src.mocap_pos)
            data.mocap_quat[:] = np.asarray(src.mocap_quat)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    return frames


def render_trajectory(env, qpos: np.ndarray, mocap_pos: np.ndarray, bases: np.ndarray,
                      camera: str = "front", height: int = 360,
                      width: int = 480) -> list[np.ndarray]:
    """RGB frames of a recorded lane: qpos (F, nq), mocap_pos (F, nmocap, 3) and the
    lane's object bases (3, 3) (``envs.multistage.base_positions`` of its layout)."""
    import mujoco

    bases = np.asarray(bases)
    if bases.shape != (3, 3):
        raise ValueError(f"bases must have shape (3, 3) (drawer, button, door), got {bases.shape}")
    model = _lane_mj_model(env, bases)
    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:
        raise RuntimeError(f"cannot create an offscreen GL context ({e}); see envs.render") from e
    frames = []
    with renderer:
        for q, m in zip(qpos, mocap_pos):
            data.qpos[:] = q
            data.mocap_pos[:] = m
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    return frames


def save_gif(frames: Sequence[np.ndarray], path: str, fps: float = 20.0,
             overwrite: bool = False) -> str:
    """Writes frames as an animated GIF atomically; refuses to replace a file unless asked."""
    from PIL import Image

    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --overwrite) to replace it")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}.gif"
    images = [Image.fromarray(f) for f in frames]
    images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)
    return path


def save_png(frame: np.ndarray, path: str, overwrite: bool = False) -> str:
    """Writes an RGB frame as PNG atomically; refuses to replace a file unless asked."""
    from PIL import Image

    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --overwrite) to replace it")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}.png"
    Image.fromarray(frame).save(tmp)
    os.replace(tmp, path)
    return path


def tile(frames: Sequence[np.ndarray], columns: Optional[int] = None) -> np.ndarray:
    """Tiles equally sized frames into one image, row-major."""
    n = len(frames)
    columns = columns or n
    rows = (n + columns - 1) // columns
    h, w, c = frames[0].shape
    out = np.zeros((rows * h, columns * w, c), np.uint8)
    for i, f in enumerate(frames):
        r, col = divmod(i, columns)
        out[r * h:(r + 1) * h, col * w:(col + 1) * w] = f
    return out


def schematic_frame(env, state, height: int = 360, width: int = 480) -> np.ndarray:
    """A top-down schematic (PIL only, no GL) of one lane: the fallback picture.

    Table in brown, puck blue with its goal region green, drawer handle and button cap
    dark, door panel and handle, hand as a yellow dot; x to the right, y up.
    """
    from PIL import Image, ImageDraw

    from envs.multistage import OBS_SLICES

    obs = np.asarray(state.obs)
    task = state.pipeline_state.task
    img = Image.new("RGB", (width, height), (200, 205, 215))
    draw = ImageDraw.Draw(img)
    x0, x1, y0, y1 = -0.65, 0.65, 0.30, 1.10
    sx = lambda x: (x - x0) / (x1 - x0) * width
    sy = lambda y: height - (y - y0) / (y1 - y0) * height

    def disc(p, r, fill):
        draw.ellipse([sx(p[0] - r), sy(p[1] + r), sx(p[0] + r), sy(p[1] - r)], fill=fill)

    draw.rectangle([sx(-0.65), sy(1.10), sx(0.65), sy(0.30)], fill=(150, 115, 85))
    goal = np.asarray(task.layout.puck_goal)
    disc(goal, 0.07, (60, 170, 60))
    disc(obs[OBS_SLICES["puck_pos"]], 0.035, (30, 70, 220))
    for name, color in (("drawer_handle_pos", (40, 40, 40)), ("button_cap_pos", (220, 30, 30))):
        p = obs[OBS_SLICES[name]]
        draw.rectangle([sx(p[0] - 0.05), sy(p[1] + 0.012), sx(p[0] + 0.05), sy(p[1] - 0.012)],
                       fill=color)
    hinge = np.asarray(task.layout.door_base)
    handle = obs[OBS_SLICES["door_handle_pos"]]
    draw.line([sx(hinge[0]), sy(hinge[1]), sx(handle[0]), sy(handle[1])], fill=(120, 80, 40),
              width=6)
    disc(handle, 0.012, (40, 40, 40))
    disc(obs[OBS_SLICES["hand"]], 0.02, (250, 220, 0))
    draw.text((6, 6), "schematic (no GL backend for MuJoCo's renderer)", fill=(0, 0, 0))
    return np.asarray(img)
