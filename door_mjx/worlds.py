"""World parameters: every randomized quantity of a door world, as a pytree of arrays.

A world is a deterministic function of (task, world index, base seed): `sample_world(task, index, seed)`.
Training draws indices in [0, worlds_per_task); evaluation uses a disjoint, held-out pool (see
`eval_world_index`). Ranges follow the reference scene (docs/REFERENCE.md, section 2); the handle shape (grip, stem, plate)
stands in for the reference's 3000 knob meshes per type, which are not available.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from door_mjx import tasks as tasks_lib

# Held-out evaluation worlds live in their own index range, so no training draw can ever pick one.
EVAL_INDEX_OFFSET = 1_000_000


@dataclasses.dataclass(frozen=True)
class WorldRanges:
    """Uniform ranges [low, high) of the drawn world parameters (reference values by default)."""

    door_height: tuple[float, float] = (2.0, 2.5)
    door_thickness: tuple[float, float] = (0.020, 0.030)
    door_stiffness: tuple[float, float] = (0.10, 0.20)
    door_damping: tuple[float, float] = (1.0, 2.0)
    lever_stiffness: tuple[float, float] = (1.0, 1.5)
    lever_damping: tuple[float, float] = (1.0, 2.0)
    lever_range: tuple[float, float] = (1.309, 1.379)
    knob_friction: tuple[float, float] = (0.5, 1.0)
    pull_shift_y: tuple[float, float] = (-0.05, 0.15)
    knob_shift_z: tuple[float, float] = (-0.15, 0.15)
    # Handle shape: the stand-in for the knob mesh dataset.
    pull_grip_half_length: tuple[float, float] = (0.06, 0.10)
    lever_grip_length: tuple[float, float] = (0.12, 0.16)
    grip_radius: tuple[float, float] = (0.008, 0.014)
    stem_length: tuple[float, float] = (0.05, 0.08)
    stem_radius: tuple[float, float] = (0.006, 0.009)
    plate_half_width: tuple[float, float] = (0.02, 0.04)
    plate_half_height: tuple[float, float] = (0.03, 0.08)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            lo, hi = getattr(self, f.name)
            if not lo <= hi:
                raise ValueError(f"WorldRanges.{f.name}: low {lo} > high {hi}")
        if self.stem_length[0] - self.grip_radius[1] < 0.03:
            raise ValueError("stem_length must leave a gap of >= 3 cm behind the grip for the hook finger")


@struct.dataclass
class WorldParams:
    task: jax.Array  # int32
    handle: jax.Array  # int32, tasks.PULL or tasks.LEVER
    hinge_side: jax.Array  # +1 right, -1 left
    opening: jax.Array  # +1 pull, -1 push
    door_range: jax.Array  # (2,)
    door_height: jax.Array
    door_thickness: jax.Array
    door_stiffness: jax.Array
    door_damping: jax.Array
    lever_stiffness: jax.Array
    lever_damping: jax.Array
    lever_range: jax.Array
    knob_friction: jax.Array
    knob_shift_y: jax.Array  # toward the hinge, along the door
    knob_shift_z: jax.Array
    grip_half_length: jax.Array  # pull: half the bar; lever: half the grip
    grip_radius: jax.Array
    stem_length: jax.Array
    stem_radius: jax.Array
    plate_half_width: jax.Array
    plate_half_height: jax.Array


def world_key(task, index, seed) -> jax.Array:
    key = jax.random.PRNGKey(seed)
    return jax.random.fold_in(jax.random.fold_in(key, task), index)


def sample_knob_shift(key, handle, ranges: WorldRanges = WorldRanges()):
    """Knob position on the door: pull knobs shift in y and z, lever knobs in z only."""
    ky, kz = jax.random.split(key)
    shift_y = jax.random.uniform(ky, (), minval=ranges.pull_shift_y[0], maxval=ranges.pull_shift_y[1])
    shift_z = jax.random.uniform(kz, (), minval=ranges.knob_shift_z[0], maxval=ranges.knob_shift_z[1])
    return jnp.where(handle == tasks_lib.LEVER, 0.0, shift_y), shift_z


def sample_world(task, index, seed, ranges: WorldRanges = WorldRanges()) -> WorldParams:
    """World `index` of task `task` for base seed `seed`; all three may be traced integers."""
    task = jnp.asarray(task, jnp.int32)
    table = tasks_lib.task_table()
    keys = iter(jax.random.split(world_key(task, index, seed), 20))

    def u(rng):
        return jax.random.uniform(next(keys), (), minval=rng[0], maxval=rng[1])

    handle = table["handle"][task]
    is_lever = handle == tasks_lib.LEVER
    shift_y, shift_z = sample_knob_shift(next(keys), handle, ranges)
    pull_half, lever_len = u(ranges.pull_grip_half_length), u(ranges.lever_grip_length)
    return WorldParams(
        task=task,
        handle=handle,
        hinge_side=table["hinge_side"][task],
        opening=table["opening"][task],
        door_range=table["door_range"][task],
        door_height=u(ranges.door_height),
        door_thickness=u(ranges.door_thickness),
        door_stiffness=u(ranges.door_stiffness),
        door_damping=u(ranges.door_damping),
        lever_stiffness=u(ranges.lever_stiffness),
        lever_damping=u(ranges.lever_damping),
        lever_range=u(ranges.lever_range),
        knob_friction=u(ranges.knob_friction),
        knob_shift_y=shift_y,
        knob_shift_z=shift_z,
        grip_half_length=jnp.where(is_lever, 0.5 * lever_len, pull_half),
        grip_radius=u(ranges.grip_radius),
        stem_length=u(ranges.stem_length),
        stem_radius=u(ranges.stem_radius),
        plate_half_width=u(ranges.plate_half_width),
        plate_half_height=u(ranges.plate_half_height),
    )


def eval_world_index(i):
    """Index of the i-th held-out evaluation world (disjoint from every training index)."""
    return EVAL_INDEX_OFFSET + i


def sample_worlds(task, indices, seed, ranges: WorldRanges = WorldRanges()) -> WorldParams:
    """A batch of worlds of one task (leading axis = len(indices))."""
    return jax.vmap(lambda i: sample_world(task, i, seed, ranges))(jnp.asarray(indices))
