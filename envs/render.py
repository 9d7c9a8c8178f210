"""Offscreen pictures of lanes of the MJX env through C MuJoCo's renderer.

MuJoCo picks its GL backend when it is first imported, so set it before that: on a
CPU machine ``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`` (Debian: ``apt-get install
libosmesa6``), on a GPU machine ``MUJOCO_GL=egl``. The ``duskill-mjx`` CLI does this
itself (osmesa when no display and nothing is set).
"""

from __future__ import annotations

import os
from typing import Optional, Sequence

import numpy as np


def render_frames(env, states: Sequence, camera: str = "front", height: int = 480,
                  width: int = 640) -> list[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of single-lane ``brax State``s of ``env``."""
    import mujoco
    from mujoco import mjx

    model = env.mj_model
    frames = []
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:  # mujoco raises FatalError or ImportError by backend
        raise RuntimeError(
            f"cannot create an offscreen GL context ({e}); set MUJOCO_GL=osmesa and "
            "PYOPENGL_PLATFORM=osmesa (apt-get install libosmesa6) or MUJOCO_GL=egl before "
            "mujoco is imported") from e
    with renderer:
        for state in states:
            data = mjx.get_data(model, state.pipeline_state.data)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    return frames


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
