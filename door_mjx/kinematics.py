"""Forward kinematics of the door scene from (qpos, world), in closed form.

The scene's chains are short (the hook: three slides and three hinges at one body origin; the door: a
hinge, then the handle's hinge), so every frame the observation, the reward and the scripted opener need is
a few rotations of qpos. Both physics backends return only qpos and qvel; computing the frames here, in
JAX, gives them identical observation and reward functions and no second physics call.
`tests/test_backends.py` checks these frames against MuJoCo's own kinematics.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from door_mjx import scene as scene_lib


@struct.dataclass
class Frames:
    hook_pos: jnp.ndarray
    hook_rot: jnp.ndarray
    fingertip: jnp.ndarray
    door_rot: jnp.ndarray
    handle_pos: jnp.ndarray
    handle_rot: jnp.ndarray
    target: jnp.ndarray


def rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_xyz(r):
    """(roll, pitch, yaw) of R = Rz(yaw) Ry(pitch) Rx(roll), the convention of the reference's euler."""
    roll = jnp.arctan2(r[2, 1], r[2, 2])
    pitch = jnp.arcsin(jnp.clip(-r[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(r[1, 0], r[0, 0])
    return jnp.stack([roll, pitch, yaw])


def frames(qpos, world, ids: scene_lib.SceneIds, physics: scene_lib.PhysicsConfig) -> Frames:
    fields = scene_lib.world_fields(world, ids, physics, jnp)
    body_pos = dict(fields["body_pos"])
    target_local = dict(fields["site_pos"])[ids.target_site]

    hook_pos = jnp.asarray(scene_lib.ROBOT_START) + qpos[:3]
    hook_rot = rot_z(qpos[3]) @ rot_y(qpos[4]) @ rot_x(qpos[5])
    fingertip = hook_pos + hook_rot @ jnp.asarray(scene_lib.HOOK_TIP)

    door_rot = rot_z(qpos[ids.door_qpos])
    handle_pos = body_pos[ids.door_body] + door_rot @ body_pos[ids.handle_body]
    handle_rot = door_rot @ rot_x(qpos[ids.handle_qpos])
    target = handle_pos + handle_rot @ target_local
    return Frames(hook_pos=hook_pos, hook_rot=hook_rot, fingertip=fingertip, door_rot=door_rot,
                  handle_pos=handle_pos, handle_rot=handle_rot, target=target)
