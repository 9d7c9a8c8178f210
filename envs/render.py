"""Offscreen pictures of lanes of the MJX env through C MuJoCo's renderer.

MuJoCo picks its GL backend when it is first imported, so set it before that: on a
CPU machine ``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`` (Debian: ``apt-get install
libosmesa6``), on a GPU machine ``MUJOCO_GL=egl``. The ``duskill-mjx`` CLI does this
itself (osmesa when no display and nothing is set).

Cameras (:data:`CAMERAS`): ``objects``, a free camera from across the table that frames
the four objects with the arm behind them; ``front`` and ``top``, the scene file's.
"""

from __future__ import annotations

import copy
import os
from typing import Optional, Sequence

import numpy as np

from duskill_base import progress

CAMERAS = ("objects", "front", "top")
"""The views :func:`render_frames` takes: ``objects`` (a free camera looking at the objects
from across the table, the arm behind them), and the scene file's ``front`` and ``top``."""

# The ``objects`` view: the objects span x in [-0.5, 0.45] and y in [0.55, 1.0] (the door
# on the left, the puck on the right as the robot sees them); seen along -y from above
# the far edge of the table, the arm stands behind them instead of in front.
_OBJECTS_VIEW = dict(lookat=(-0.05, 0.76, 0.05), distance=1.45, azimuth=-90.0, elevation=-58.0)


def _camera(camera: str):
    """The ``camera`` argument of ``mujoco.Renderer.update_scene`` for a view's name."""
    import mujoco

    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; known: {', '.join(CAMERAS)}")
    if camera != "objects":
        return camera
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = _OBJECTS_VIEW["lookat"]
    cam.distance = _OBJECTS_VIEW["distance"]
    cam.azimuth = _OBJECTS_VIEW["azimuth"]
    cam.elevation = _OBJECTS_VIEW["elevation"]
    return cam


def _lane_mj_model(env, bases: np.ndarray, height: int = 0, width: int = 0):
    """A copy of ``env.mj_model`` with the object bases at ``bases`` (3, 3), the rows
    :meth:`envs.MultiStageEnv.lane_model` sets in the MJX model of the lane, and an
    offscreen buffer of at least ``height`` x ``width``."""
    model = copy.copy(env.mj_model)  # MjModel's copy is a deep copy: env's model stays
    model.body_pos[env._ids.base_bodies] = bases
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    return model


def _check_gl() -> None:
    """Raises RuntimeError where MuJoCo's GL backend cannot work: GLFW (MuJoCo's choice
    when MUJOCO_GL was unset at its import) with no display, which would abort the process
    instead of raising."""
    import mujoco

    backend = getattr(getattr(mujoco, "GLContext", None), "__module__", "")
    if backend.startswith("mujoco.glfw") and not os.environ.get("DISPLAY") \
            and not os.environ.get("WAYLAND_DISPLAY"):
        raise RuntimeError("mujoco was imported with its GLFW backend and there is no display; "
                           "set MUJOCO_GL=egl or MUJOCO_GL=osmesa before mujoco is imported")


def _check_size(height: int, width: int) -> None:
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an int >= 1 (pixels), got {v!r}")


def _draw_path(scene, path: np.ndarray, rgba=(1.0, 0.85, 0.1, 1.0), width: float = 0.006):
    """Adds the polyline ``path`` (P, 3), NaN rows skipped, to a ``mujoco.MjvScene`` as
    thin capsules (as many as the scene has room for)."""
    import mujoco

    points = np.asarray(path, np.float64)
    points = points[np.all(np.isfinite(points), axis=1)]
    color = np.asarray(rgba, np.float32)
    for a, b in zip(points[:-1], points[1:]):
        if scene.ngeom >= scene.maxgeom:
            break
        if np.allclose(a, b):
            continue
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3),
                            np.eye(3).ravel(), color)
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, width, a, b)
        scene.ngeom += 1


def render_frames(env, states: Sequence, camera: str = "objects", height: int = 480,
                  width: int = 640, paths: Optional[Sequence] = None) -> list[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of single-lane ``brax State``s of ``env`` seen from
    ``camera`` (one of :data:`CAMERAS`). ``paths``: per state None or a (P, 3) polyline
    (e.g. the hand's path through an episode) drawn into the scene."""
    import mujoco

    from envs.multistage import base_positions

    _check_size(height, width)
    view = _camera(camera)
    if not states:
        return []
    layouts = [np.asarray(base_positions(s.pipeline_state.task.layout)) for s in states]
    model = _lane_mj_model(env, layouts[0], height, width)
    # a fresh MjData filled with the state's positions: mjx.get_data (mujoco-mjx 3.17)
    # hands back data whose inertia warning is already raised (DOF 13, the door hinge),
    # which C MuJoCo then prints, though the same qpos in a fresh MjData raises none
    data = mujoco.MjData(model)
    frames = []
    _check_gl()
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:  # mujoco raises FatalError or ImportError by backend
        raise RuntimeError(
            f"cannot create an offscreen GL context ({e}); set MUJOCO_GL=osmesa and "
            "PYOPENGL_PLATFORM=osmesa (apt-get install libosmesa6) or MUJOCO_GL=egl before "
            "mujoco is imported") from e
    paths = list(paths) if paths is not None else [None] * len(states)
    if len(paths) != len(states):
        raise ValueError(f"paths: {len(paths)} for {len(states)} states")
    with renderer:
        for state, bases, path in zip(states, layouts, paths):
            model.body_pos[env._ids.base_bodies] = bases  # states may come from other lanes
            src = state.pipeline_state.data
            data.qpos[:] = np.asarray(src.qpos)
            data.qvel[:] = np.asarray(src.qvel)
            data.mocap_pos[:] = np.asarray(src.mocap_pos)
            data.mocap_quat[:] = np.asarray(src.mocap_quat)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=view)
            if path is not None:
                _draw_path(renderer.scene, path)
            frames.append(renderer.render().copy())
    return frames


def render_trajectory(env, qpos: np.ndarray, mocap_pos: np.ndarray, bases: np.ndarray,
                      camera: str = "objects", height: int = 360,
                      width: int = 480) -> list[np.ndarray]:
    """RGB frames of a recorded lane: qpos (F, nq), mocap_pos (F, nmocap, 3) and the
    lane's object bases (3, 3) (``envs.multistage.base_positions`` of its layout). A
    progress bar counts the frames where stderr is a terminal."""
    import mujoco

    _check_size(height, width)
    view = _camera(camera)
    bases = np.asarray(bases)
    if bases.shape != (3, 3):
        raise ValueError(f"bases must have shape (3, 3) (drawer, button, door), got {bases.shape}")
    model = _lane_mj_model(env, bases, height, width)
    data = mujoco.MjData(model)
    _check_gl()
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:
        raise RuntimeError(f"cannot create an offscreen GL context ({e}); see envs.render") from e
    frames = []
    with renderer:
        for q, m in progress.bar(iterable=zip(qpos, mocap_pos), total=len(qpos),
                                  desc="rendering frames", unit="frame"):
            data.qpos[:] = q
            data.mocap_pos[:] = m
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=view)
            frames.append(renderer.render().copy())
    return frames


def save_gif(frames: Sequence[np.ndarray], path: str, fps: float = 20.0,
             overwrite: bool = False) -> str:
    """Writes frames as an animated GIF atomically; refuses to replace a file unless asked,
    and a path not ending in .gif."""
    from PIL import Image

    if not path.lower().endswith(".gif"):
        raise ValueError(f"save_gif writes GIF files: give a path ending in .gif, got {path!r}")
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}.gif"
    images = [Image.fromarray(f) for f in frames]
    images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)
    return path


def save_png(frame: np.ndarray, path: str, overwrite: bool = False) -> str:
    """Writes an RGB frame as PNG atomically; refuses to replace a file unless asked, and
    a path not ending in .png (the bytes are PNG's)."""
    from PIL import Image

    if not path.lower().endswith(".png"):
        raise ValueError(f"save_png writes PNG files: give a path ending in .png, got {path!r}")
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}.png"
    Image.fromarray(frame).save(tmp)
    os.replace(tmp, path)
    return path


def tile(frames: Sequence[np.ndarray], columns: Optional[int] = None,
         gap: int = 0) -> np.ndarray:
    """Tiles equally sized frames into one image, row-major, ``gap`` white pixels apart."""
    n = len(frames)
    columns = columns or n
    rows = (n + columns - 1) // columns
    h, w, c = frames[0].shape
    out = np.full((rows * h + (rows - 1) * gap, columns * w + (columns - 1) * gap, c), 255,
                  np.uint8)
    for i, f in enumerate(frames):
        r, col = divmod(i, columns)
        y, x = r * (h + gap), col * (w + gap)
        out[y:y + h, x:x + w] = f
    return out


def label(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """``frame`` with ``lines`` of text in a dark box at its top left (PIL's own font,
    scaled to the frame's height where PIL has FreeType)."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(np.ascontiguousarray(frame))
    draw = ImageDraw.Draw(img)
    size = max(10, frame.shape[0] // 20)
    try:
        font = ImageFont.load_default(size=size)
    except (TypeError, ImportError):  # PIL before 10.1, or without FreeType
        font = ImageFont.load_default()
    text = "\n".join(lines)
    pad = max(3, size // 4)
    left, top, right, bottom = draw.multiline_textbbox((2 * pad, 2 * pad), text, font=font,
                                                       spacing=pad)
    draw.rectangle([left - pad, top - pad, right + pad, bottom + pad], fill=(20, 20, 30))
    draw.multiline_text((2 * pad, 2 * pad), text, fill=(255, 255, 255), font=font,
                        spacing=pad)
    return np.asarray(img)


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
