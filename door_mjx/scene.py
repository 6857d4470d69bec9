"""The door scene: one MJCF topology for all six tasks, with the world written into model fields as data.

Why one topology: hinge side, opening direction and handle type are positions, orientations, ranges and
stiffnesses, so a batch of `mjx.Model`s that differ only in those fields (an `in_axes` tree over the batch)
covers every task and world without a recompile.

Why primitives and explicit pairs: MJX evaluates every enabled geom pair on every step, whether it touches
or not, so its cost is set by the contact slots it allocates. Every geom here has contype = conaffinity = 0,
and only the pairs that can touch are listed: the hook (palm, bar, finger) against the handle (grip, stem)
and the door panel, and the lever's latch against the two strike plates of the frame. Everything else
(frame posts, wall, hand block, base plate) is visual.

The lever's latch: a capsule on the lever body reaching 3.3 cm past the door's latch edge into a slot
between two strike plates (one in front of it, one behind), so the door cannot swing either way while the
latch sits in the slot. Pressing the lever grip down turns the lever about x and lifts the latch tip; once
the lever has turned by `latch_clear_angle` the latch clears the plates' top and the door is free. Pull
doors have the same bodies and joints; their latch is a small capsule hidden inside the door that cannot
reach the plates, and their handle joint is held in a 1 mrad range.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from door_mjx import tasks as tasks_lib
from door_mjx.worlds import WorldParams

ROBOT_START = (1.0, 0.0, 1.2)
KNOB_HEIGHT = 1.2  # world z of the nominal knob; the frame's origin is 1 m below it
DOOR_WIDTH = 1.0
KNOB_FROM_HINGE = 0.85
DOOR_DENSITY = 300.0
LATCH_RADIUS = 0.0075
LATCH_OVERHANG = 0.0333  # past the latch edge, as the reference's 0.1833 m half-length from a knob 0.15 m in
STRIKE_GAP = 0.002  # between the door's latch edge and the plates, in y; and between latch and plate, in x
STRIKE_DEPTH = 0.05  # plates' extent in y beyond the latch edge
STRIKE_BELOW = 0.25  # plates reach this far below the latch, so pushing the lever up never frees the door
LEVER_TARGET_FRACTION = 0.75  # the lever's observed target point, as a fraction of the grip from the pivot
PULL_LOCK_RANGE = 0.001
HOOK_TIP = (-0.155, 0.0, -0.045)  # fingertip site in the hook's frame: 0.155 m in -x, at the finger's end

Z_TO_X = (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)
Z_TO_Y = (math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Integration settings. One policy step is `timestep * substeps` seconds (0.08 s as the reference)."""

    timestep: float = 0.01
    substeps: int = 8
    iterations: int = 4
    ls_iterations: int = 6
    latch_clear_angle: float = 0.10  # rad of lever turn at which the latch clears the strike plates

    def __post_init__(self):
        if self.timestep <= 0 or self.substeps < 1:
            raise ValueError(f"timestep must be > 0 and substeps >= 1, got {self.timestep}, {self.substeps}")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError("solver iterations and ls_iterations must be >= 1")
        if not 0.02 <= self.latch_clear_angle <= 1.0:
            raise ValueError(f"latch_clear_angle must be in [0.02, 1.0] rad, got {self.latch_clear_angle}")

    @property
    def policy_dt(self) -> float:
        return self.timestep * self.substeps


def strike_top(latch_clear_angle: float) -> float:
    """Height of the plates' top above the latch axis for a given clearing angle.

    The latch's lowest point over the plates (which start STRIKE_GAP beyond the latch edge, 0.15 m from the
    pivot) rises as (0.15 + gap) tan(phi) - r / cos(phi) when the lever turns by phi.
    """
    d = 0.15 + STRIKE_GAP
    phi = latch_clear_angle
    return d * math.tan(phi) - LATCH_RADIUS / math.cos(phi)


def _nominal_world() -> dict:
    # A lever world with non-zero offsets everywhere, so that MuJoCo does not mark any data-driven geom or
    # body as "same frame as its parent" (MJX would then ignore the positions written later).
    return dict(door_height=2.25, door_thickness=0.025, stem_length=0.06, grip_radius=0.01,
                grip_half_length=0.07, stem_radius=0.007, plate_half_width=0.03, plate_half_height=0.05)


def build_mjcf(physics: PhysicsConfig = PhysicsConfig()) -> str:
    w = _nominal_world()
    t, h, sl = w["door_thickness"], w["door_height"], w["stem_length"]
    d = physics
    top = strike_top(d.latch_clear_angle)
    sz = STRIKE_BELOW + top
    q = lambda v: " ".join(f"{x:.7g}" for x in v)  # noqa: E731
    return f"""
<mujoco model="door_mjx">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{d.timestep}" integrator="implicitfast" gravity="0 0 0" iterations="{d.iterations}"
          ls_iterations="{d.ls_iterations}" solver="Newton">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" condim="3"/>
    <joint armature="1" damping="0.1"/>
  </default>
  <worldbody>
    <light pos="2 0 4" dir="-0.5 0 -1"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 0" rgba="0.8 0.8 0.8 1"/>
    <geom name="wall_hinge" type="box" size="0.05 1 1.4" pos="-0.07 1.9 1.4" rgba="0.6 0.6 0.55 1"/>
    <geom name="wall_latch" type="box" size="0.05 1 1.4" pos="-0.07 -1.25 1.4" rgba="0.6 0.6 0.55 1"/>
    <geom name="post_hinge" type="box" size="0.04 0.04 1.3" pos="0 0.9 1.3" rgba="0.4 0.3 0.2 1"/>
    <geom name="post_latch" type="box" size="0.04 0.04 1.3" pos="0 -0.23 1.3" rgba="0.4 0.3 0.2 1"/>
    <geom name="strike_front" type="box" size="0.01 {STRIKE_DEPTH / 2} {sz / 2}"
          pos="{LATCH_RADIUS + STRIKE_GAP + 0.01} -0.177 {KNOB_HEIGHT + (top - STRIKE_BELOW) / 2}" rgba="0.3 0.3 0.3 1"/>
    <geom name="strike_back" type="box" size="0.01 {STRIKE_DEPTH / 2} {sz / 2}"
          pos="{-(LATCH_RADIUS + STRIKE_GAP + 0.01)} -0.177 {KNOB_HEIGHT + (top - STRIKE_BELOW) / 2}" rgba="0.3 0.3 0.3 1"/>
    <body name="hook" pos="{q(ROBOT_START)}">
      <inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>
      <joint name="slide_x" type="slide" axis="1 0 0" range="-3 3"/>
      <joint name="slide_y" type="slide" axis="0 1 0" range="-3 3"/>
      <joint name="slide_z" type="slide" axis="0 0 1" range="-3 3"/>
      <joint name="hinge_z" type="hinge" axis="0 0 1" range="-1.57 1.57"/>
      <joint name="hinge_y" type="hinge" axis="0 1 0" range="-1.57 1.57"/>
      <joint name="hinge_x" type="hinge" axis="1 0 0" range="0 3.13"/>
      <geom name="hand" type="box" size="0.0475 0.0485 0.0665" rgba="0.2 0.4 0.8 1"/>
      <geom name="palm" type="capsule" size="0.02" fromto="-0.045 0 -0.03 -0.045 0 0.03" rgba="0.2 0.4 0.8 1"/>
      <geom name="hookbar" type="capsule" size="0.006" fromto="-0.045 0 0 -0.155 0 0" rgba="0.9 0.9 0.9 1"/>
      <geom name="finger" type="capsule" size="0.006" fromto="-0.155 0 0 {q(HOOK_TIP)}" rgba="0.9 0.9 0.9 1"/>
      <site name="fingertip" pos="{q(HOOK_TIP)}" size="0.005"/>
    </body>
    <body name="door" pos="0 {KNOB_FROM_HINGE} {KNOB_HEIGHT}">
      <inertial pos="0 -0.5 {h / 2 - 1.0}" mass="{h * DOOR_WIDTH * t * DOOR_DENSITY}" diaginertia="1 1 1"/>
      <joint name="door_hinge" type="hinge" axis="0 0 1" range="0 1.57" stiffness="0.15" damping="1.5"
             armature="0.0001"/>
      <geom name="panel" type="box" size="{t / 2} 0.5 {h / 2}" pos="0 -0.5 {h / 2 - 1.0}" rgba="0.55 0.35 0.2 1"/>
      <geom name="plate" type="box" size="0.003 0.03 0.05" pos="{t / 2 + 0.003} -0.85 0.01" rgba="0.7 0.7 0.7 1"/>
      <body name="handle" pos="{t / 2} -0.85 0.01">
        <inertial pos="0.03 0.02 0" mass="0.3" diaginertia="0.002 0.002 0.002"/>
        <joint name="handle_hinge" type="hinge" axis="1 0 0" range="-1.3 1.3" stiffness="1.25" damping="1.5"
               armature="0.005"/>
        <geom name="stem" type="capsule" size="0.007 {sl / 2}" pos="{sl / 2} 0 0" quat="{q(Z_TO_X)}"
              rgba="0.75 0.75 0.75 1"/>
        <geom name="grip" type="capsule" size="0.01 0.07" pos="{sl} 0.07 0" quat="{q(Z_TO_Y)}" rgba="0.8 0.8 0.8 1"/>
        <geom name="latch" type="capsule" size="{LATCH_RADIUS} 0.09" pos="{-t / 2} -0.09 0" quat="{q(Z_TO_Y)}"
              rgba="0.5 0.5 0.5 1"/>
        <site name="knob_target" pos="{sl} 0.1 0" size="0.005"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <pair name="finger_grip" geom1="finger" geom2="grip"/>
    <pair name="finger_stem" geom1="finger" geom2="stem"/>
    <pair name="finger_panel" geom1="finger" geom2="panel"/>
    <pair name="bar_grip" geom1="hookbar" geom2="grip"/>
    <pair name="bar_stem" geom1="hookbar" geom2="stem"/>
    <pair name="bar_panel" geom1="hookbar" geom2="panel"/>
    <pair name="palm_panel" geom1="palm" geom2="panel"/>
    <pair name="palm_grip" geom1="palm" geom2="grip"/>
    <pair name="latch_front" geom1="latch" geom2="strike_front" friction="0.2 0.2 0.005 0.0001 0.0001"/>
    <pair name="latch_back" geom1="latch" geom2="strike_back" friction="0.2 0.2 0.005 0.0001 0.0001"/>
  </contact>
  <actuator>
    <motor name="m_x" joint="slide_x" gear="2" ctrlrange="-1 1"/>
    <motor name="m_y" joint="slide_y" gear="2" ctrlrange="-1 1"/>
    <motor name="m_z" joint="slide_z" gear="2" ctrlrange="-1 1"/>
    <motor name="m_rz" joint="hinge_z" gear="2" ctrlrange="-1 1"/>
    <motor name="m_ry" joint="hinge_y" gear="2" ctrlrange="-1 1"/>
    <motor name="m_rx" joint="hinge_x" gear="2" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


HOOK_PAIRS_WITH_KNOB = ("finger_grip", "finger_stem", "bar_grip", "bar_stem", "palm_grip")


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Indices into the model's arrays, resolved once from names."""

    door_body: int
    handle_body: int
    hook_body: int
    door_jnt: int
    handle_jnt: int
    door_qpos: int
    handle_qpos: int
    door_dof: int
    handle_dof: int
    panel: int
    plate: int
    stem: int
    grip: int
    latch: int
    strike_front: int
    strike_back: int
    fingertip_site: int
    target_site: int
    knob_pairs: tuple[int, ...]

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> "SceneIds":
        def idx(kind, name):
            i = mujoco.mj_name2id(m, kind, name)
            if i < 0:
                raise ValueError(f"scene has no {kind} named {name!r}")
            return i

        B, J, G, S, P = (mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_GEOM,
                         mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_PAIR)
        dj, hj = idx(J, "door_hinge"), idx(J, "handle_hinge")
        return cls(
            door_body=idx(B, "door"), handle_body=idx(B, "handle"), hook_body=idx(B, "hook"),
            door_jnt=dj, handle_jnt=hj,
            door_qpos=int(m.jnt_qposadr[dj]), handle_qpos=int(m.jnt_qposadr[hj]),
            door_dof=int(m.jnt_dofadr[dj]), handle_dof=int(m.jnt_dofadr[hj]),
            panel=idx(G, "panel"), plate=idx(G, "plate"), stem=idx(G, "stem"), grip=idx(G, "grip"),
            latch=idx(G, "latch"), strike_front=idx(G, "strike_front"), strike_back=idx(G, "strike_back"),
            fingertip_site=idx(S, "fingertip"), target_site=idx(S, "knob_target"),
            knob_pairs=tuple(idx(P, n) for n in HOOK_PAIRS_WITH_KNOB),
        )


def build_model(physics: PhysicsConfig = PhysicsConfig()) -> tuple[mujoco.MjModel, SceneIds]:
    m = mujoco.MjModel.from_xml_string(build_mjcf(physics))
    return m, SceneIds.from_model(m)


def world_fields(world: WorldParams, ids: SceneIds, physics: PhysicsConfig, xp=jnp) -> dict:
    """The model fields that a world sets: {field: [(index, value), ...]}.

    `xp` is jax.numpy (traced, for MJX) or numpy (for MuJoCo C models); the values are the same either way.
    The world's leaves may carry leading batch axes (numpy, many worlds at once: `apply_worlds_mujoco`);
    each value then carries them too, in front of its own shape. The arithmetic is elementwise float32
    either way, so a batch gives each world's numbers exactly.
    """
    f = lambda x: xp.asarray(x, dtype=xp.float32)  # noqa: E731
    s = world.hinge_side
    is_lever = world.handle == tasks_lib.LEVER
    t, h = world.door_thickness, world.door_height
    sl, gr, gh = world.stem_length, world.grip_radius, world.grip_half_length
    knob_y = -s * (KNOB_FROM_HINGE - world.knob_shift_y)  # door frame
    knob_z = world.knob_shift_z
    mass = h * DOOR_WIDTH * t * DOOR_DENSITY
    zero = f(0.0) * t
    stack = lambda *v: xp.stack(xp.broadcast_arrays(*[f(x) for x in v]), axis=-1)  # noqa: E731

    sel = lambda c, a, b: xp.where(c, a, b)  # noqa: E731  (a per-world number)
    vsel = lambda c, a, b: xp.where(c[..., None], a, b)  # noqa: E731  (a per-world vector: its last axis)

    grip_pos = vsel(is_lever, stack(sl, s * gh, zero), stack(sl, zero, zero))
    grip_quat = vsel(is_lever, f(Z_TO_Y), f((1.0, 0.0, 0.0, 0.0)))
    target_pos = vsel(is_lever, stack(sl, s * 2 * gh * LEVER_TARGET_FRACTION, zero), stack(sl, zero, zero))
    latch_half = sel(is_lever, 0.5 * (0.15 + world.knob_shift_y + LATCH_OVERHANG), f(0.001))
    latch_r = sel(is_lever, f(LATCH_RADIUS), f(0.004))
    latch_pos = stack(-t / 2, -s * latch_half, zero)
    top = strike_top(physics.latch_clear_angle)
    strike_y = -s * (0.15 + STRIKE_GAP + STRIKE_DEPTH / 2)  # world; lever knobs do not shift in y
    strike_z = KNOB_HEIGHT + knob_z + (top - STRIKE_BELOW) / 2
    strike_x = LATCH_RADIUS + STRIKE_GAP + 0.01
    lever_range = vsel(is_lever, stack(-world.lever_range, world.lever_range),
                       f((-PULL_LOCK_RANGE, PULL_LOCK_RANGE)))
    pair_friction = stack(world.knob_friction, world.knob_friction, 0.005, 0.0001, 0.0001)
    return {
        "body_pos": [(ids.door_body, stack(zero, s * KNOB_FROM_HINGE, KNOB_HEIGHT + zero)),
                     (ids.handle_body, stack(t / 2, knob_y, knob_z))],
        "body_ipos": [(ids.door_body, stack(zero, -s * DOOR_WIDTH / 2, h / 2 - 1.0))],
        "body_mass": [(ids.door_body, f(mass))],
        "body_inertia": [(ids.door_body, stack(mass / 12 * (DOOR_WIDTH**2 + h**2), mass / 12 * (t**2 + h**2),
                                               mass / 12 * (t**2 + DOOR_WIDTH**2)))],
        "jnt_range": [(ids.door_jnt, f(world.door_range)), (ids.handle_jnt, lever_range)],
        "jnt_stiffness": [(ids.door_jnt, f(world.door_stiffness)),
                          (ids.handle_jnt, sel(is_lever, f(world.lever_stiffness), f(1.0)))],
        "dof_damping": [(ids.door_dof, f(world.door_damping)), (ids.handle_dof, f(world.lever_damping))],
        "geom_size": [(ids.panel, stack(t / 2, DOOR_WIDTH / 2, h / 2)),
                      (ids.plate, stack(0.003 + zero, world.plate_half_width, world.plate_half_height)),
                      (ids.stem, stack(world.stem_radius, sl / 2, zero)),
                      (ids.grip, stack(gr, gh, zero)),
                      (ids.latch, stack(latch_r, latch_half, zero))],
        "geom_pos": [(ids.panel, stack(zero, -s * DOOR_WIDTH / 2, h / 2 - 1.0)),
                     (ids.plate, stack(t / 2 + 0.003, knob_y, knob_z)),
                     (ids.stem, stack(sl / 2, zero, zero)),
                     (ids.grip, grip_pos),
                     (ids.latch, latch_pos),
                     (ids.strike_front, stack(strike_x + zero, strike_y, strike_z)),
                     (ids.strike_back, stack(-strike_x + zero, strike_y, strike_z))],
        "geom_quat": [(ids.grip, grip_quat)],
        "site_pos": [(ids.target_site, target_pos)],
        "pair_friction": [(p, pair_friction) for p in ids.knob_pairs],
    }


def apply_world_mjx(model, world: WorldParams, ids: SceneIds, physics: PhysicsConfig):
    """An mjx.Model for one world (vmap this over a batch of worlds for per-env models)."""
    updates = {}
    for name, entries in world_fields(world, ids, physics, jnp).items():
        arr = getattr(model, name)
        for i, v in entries:
            arr = arr.at[i].set(v.astype(arr.dtype))
        updates[name] = arr
    return model.replace(**updates)


def apply_world_mujoco(m: mujoco.MjModel, world: WorldParams, ids: SceneIds, physics: PhysicsConfig):
    """Write one world into a MuJoCo C model in place (the world given as numpy scalars)."""
    apply_worlds_mujoco([m], jax.tree.map(lambda x: np.asarray(x)[None], world), ids, physics)
    return m


def apply_worlds_mujoco(models: list[mujoco.MjModel], worlds: WorldParams, ids: SceneIds,
                        physics: PhysicsConfig):
    """Write world j (numpy leaves with a leading axis of len(models)) into models[j], in place.

    One `world_fields` over the whole batch: the CPU backend rewrites every env's model at a synchronized
    episode end, and the per-world numpy work (a few dozen tiny arrays) cost more than the writes."""
    fields = world_fields(worlds, ids, physics, np)
    for name, entries in fields.items():
        for j, m in enumerate(models):
            arr = getattr(m, name)
            for i, v in entries:
                arr[i] = v[j]


def contact_slots(mx) -> int:
    """Contact slots MJX allocates for this model (every explicit pair, every step)."""
    from door_mjx.mjx_import import import_mjx

    return int(import_mjx().make_data(mx)._impl.ncon)
