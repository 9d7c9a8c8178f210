"""The scene of the multi-stage env: its static configuration, the MuJoCo model, the
per-lane object layout drawn at reset, and the settled start posture of the arm.

Everything here is host-side setup or a pure function of a PRNG key; the stage machine
is in :mod:`envs.stages`, the observation in :mod:`envs.observation`.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs import domains as dom

ASSET_PATH = os.path.join(os.path.dirname(__file__), "assets", "multistage.xml")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static configuration of the environment (changing it recompiles).

    Physics: one env step is ``n_substeps`` MJX steps of ``timestep`` seconds; the
    default 2 x 0.00625 s keeps Meta-World's 12.5 ms control period (0.0025 s x 5)
    with fewer solver calls. The weld's time constant (0.02 s) stays >= 2 timesteps.
    """

    timestep: float = 0.00625
    n_substeps: int = 2
    solver_iterations: int = 4
    ls_iterations: int = 8
    episode_length: int = 3000  # env steps (37.5 s): the slowest domain (speed, omega 0) fits
    action_scale: float = 0.01  # metres of mocap motion per unit action per step
    hand_low: tuple[float, float, float] = (-0.5, 0.40, 0.02)
    hand_high: tuple[float, float, float] = (0.5, 0.95, 0.35)
    hand_init: tuple[float, float, float] = (0.0, 0.6, 0.2)
    drawer_open: float = 0.15  # metres the drawer starts pulled out
    success_puck: float = 0.07  # Meta-World plate-slide: puck-goal distance
    success_drawer: float = 0.065  # Meta-World drawer-close: handle-goal distance
    success_button: float = 0.02  # Meta-World button-press: |dy| to the pressed position
    success_door: float = 0.08  # Meta-World door-open: |dx| of the handle to its goal
    button_travel: float = 0.05  # cap travel to its fully pressed position
    door_goal_angle: float = -1.2  # rad; the door's goal is its handle at this angle
    speed_tolerance: float = 0.15  # fraction over the cap tolerated before a breach
    speed_grace_steps: int = 10  # first steps of a stage not checked: the hand needs them
    # to slow down from the previous stage's speed (the arm lags its mocap target with a
    # ~45 ms time constant: 0.54 m/s at omega 8 decays to below omega 0's 0.115 m/s cap in
    # 6 steps, measured) and the previous stage's objects may still push it (a swinging door)
    domain: dom.DomainConfig = dom.DomainConfig()

    def __post_init__(self):
        if not isinstance(self.domain, dom.DomainConfig):
            raise TypeError(f"EnvConfig.domain must be a DomainConfig, got {self.domain!r}")
        if self.timestep <= 0 or self.n_substeps < 1:
            raise ValueError(f"EnvConfig needs timestep > 0 and n_substeps >= 1, got "
                             f"{self.timestep!r}, {self.n_substeps!r}")
        if self.solver_iterations < 1 or self.ls_iterations < 1:
            raise ValueError("EnvConfig.solver_iterations and ls_iterations must be >= 1")
        if self.episode_length < 1:
            raise ValueError(f"EnvConfig.episode_length must be >= 1, got {self.episode_length}")
        if any(lo >= hi for lo, hi in zip(self.hand_low, self.hand_high)):
            raise ValueError(f"EnvConfig.hand_low {self.hand_low} must be below hand_high {self.hand_high}")

    @property
    def dt(self) -> float:
        """Control period: seconds per env step."""
        return self.timestep * self.n_substeps


def default_config() -> EnvConfig:
    return EnvConfig()


@struct.dataclass
class Layout:
    """Per-lane object placement drawn at reset (world frame, metres).

    Attributes:
      puck_goal: (3,) centre of the puck's goal region.
      drawer_base, button_base, door_base: (3,) positions of the object bases (the
        ``body_pos`` of the bodies named so, see :meth:`MultiStageEnv.lane_model`).
    """

    puck_goal: jax.Array
    drawer_base: jax.Array
    button_base: jax.Array
    door_base: jax.Array


# Layout randomization at reset: uniform (x, y) between the two corners, world frame;
# the puck goal's x is relative to the puck's, its y absolute.
LAYOUT_RANGES = {
    "puck": ((0.31, 0.54), (0.39, 0.60)),
    "puck_goal": ((-0.03, 0.80), (0.03, 0.84)),
    "drawer_base": ((0.08, 0.88), (0.16, 0.92)),
    "button_base": ((-0.11, 0.91), (-0.03, 0.95)),
    "door_base": ((-0.48, 0.88), (-0.42, 0.92)),
}

# Door geometry in the door body's frame (must match assets/multistage.xml).
DOOR_HANDLE_LOCAL = (0.22, -0.05)
DOOR_HANDLE_Z = 0.15
DOOR_HANDLE_RADIUS = float(np.hypot(*DOOR_HANDLE_LOCAL))
DOOR_GAP_OFFSET = 0.035


BASE_BODIES = ("drawer_base", "button_base", "door_base")
"""The bodies whose ``body_pos`` comes from the lane's :class:`Layout`, in this order."""


def base_positions(layout: Layout) -> jax.Array:
    """(..., 3, 3) positions of :data:`BASE_BODIES` in ``layout`` (any leading axes)."""
    return jnp.stack([layout.drawer_base, layout.button_base, layout.door_base], axis=-2)


def draw_layout(rng: jax.Array) -> tuple[Layout, jax.Array]:
    """(the lane's Layout, the puck's (x, y) start) drawn from ``rng`` (LAYOUT_RANGES)."""
    keys = jax.random.split(rng, 6)
    u = lambda k, lo, hi: jax.random.uniform(k, (len(lo),), minval=jnp.asarray(lo),
                                             maxval=jnp.asarray(hi))
    xy0 = lambda k, r: jnp.concatenate([u(k, *r), jnp.zeros(1)])
    puck_xy = u(keys[0], *LAYOUT_RANGES["puck"])
    goal_xy = jnp.stack([puck_xy[0], 0.0]) + u(keys[1], *LAYOUT_RANGES["puck_goal"])
    layout = Layout(
        puck_goal=jnp.concatenate([goal_xy, jnp.zeros(1)]),
        drawer_base=xy0(keys[2], LAYOUT_RANGES["drawer_base"]),
        button_base=xy0(keys[3], LAYOUT_RANGES["button_base"]),
        door_base=xy0(keys[4], LAYOUT_RANGES["door_base"]),
    )
    return layout, puck_xy


def load_mj_model(config: EnvConfig) -> mujoco.MjModel:
    """The C MuJoCo model with the config's physics options applied."""
    model = mujoco.MjModel.from_xml_path(ASSET_PATH)
    model.opt.timestep = config.timestep
    model.opt.iterations = config.solver_iterations
    model.opt.ls_iterations = config.ls_iterations
    return model


class ModelIds:
    """MuJoCo ids and qpos addresses, looked up once."""

    def __init__(self, m: mujoco.MjModel):
        body = lambda n: m.body(n).id
        site = lambda n: m.site(n).id
        qadr = lambda n: int(m.joint(n).qposadr[0])
        mocap = lambda n: int(m.body(n).mocapid[0])
        self.hand_body = body("hand")
        self.right_finger, self.left_finger = body("right_finger"), body("left_finger")
        self.puck_body, self.drawer_body = body("puck"), body("drawer")
        self.button_body, self.door_body = body("button"), body("door")
        self.tcp_site, self.puck_site = site("tcp"), site("puck")
        self.drawer_site, self.button_site = site("drawer_handle"), site("button_cap")
        self.door_site = site("door_handle")
        self.arm_qadr = np.array([qadr(f"right_j{i}") for i in range(7)])
        self.puck_qadr = np.array([qadr("puck_x"), qadr("puck_y")])
        self.drawer_qadr = qadr("drawer_slide")
        self.button_qadr = qadr("button_slide")
        self.door_qadr = qadr("door_hinge")
        self.mocap_hand, self.mocap_goal = mocap("mocap"), mocap("puck_goal")
        self.base_bodies = np.array([body(n) for n in BASE_BODIES])  # base_positions' rows


# A Sawyer posture near the start pose; the settle below refines it.
_ARM_GUESS = np.array([0.591, -1.264, 1.11, 1.925, -0.309, 1.096, 2.0])


def settled_qpos(m: mujoco.MjModel, ids: ModelIds, hand_init: np.ndarray) -> np.ndarray:
    """Arm posture with the hand at ``hand_init``, settled once in C MuJoCo.

    Meta-World settles the arm for 50 frame skips at every reset; doing it once here and
    starting every lane from the result saves that work in every reset on the device.
    """
    d = mujoco.MjData(m)
    d.qpos[ids.arm_qadr] = _ARM_GUESS
    d.ctrl[:] = [-1.0, 1.0]
    mujoco.mj_forward(m, d)
    start = d.site_xpos[ids.tcp_site].copy()
    n = int(round(3.0 / m.opt.timestep))
    for i in range(n):
        alpha = min(1.0, i / (0.5 * n))
        d.mocap_pos[ids.mocap_hand] = (1 - alpha) * start + alpha * hand_init
        mujoco.mj_step(m, d)
    err = np.linalg.norm(d.site_xpos[ids.tcp_site] - hand_init)
    if err > 1e-3:
        raise RuntimeError(f"arm failed to settle at hand_init {hand_init} (error {err:.4f} m)")
    qpos = d.qpos.copy()
    qpos[ids.puck_qadr] = 0.0
    return qpos
