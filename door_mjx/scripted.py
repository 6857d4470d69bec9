"""A scripted opener with privileged state: the proof that every door of every task can be opened.

It reads the handle's pose and shape from the simulation (what a learner never sees) and runs four phases,
carried in a small controller state:
  0. turn the hook to face the door (yaw = door angle, pitch 0, roll 0: finger down) and bring the finger
     above the gap between the grip and the door;
  1. lower it into the gap, the hook bar resting just above the grip;
  2. (lever doors) press the grip down with the hook bar until the lever has turned past the latch;
  3. pull (pull doors) or push (push doors) along the door's normal, still pressing a lever down.
Each phase is a PD controller on the hook's joints, saturated at the motors' [-1, 1].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from door_mjx import tasks as tasks_lib

FINGER_ROOT = jnp.array([-0.155, 0.0, 0.0])  # where the finger leaves the hook bar, hook frame


@struct.dataclass
class ScriptState:
    phase: jax.Array  # int32


def init_script() -> ScriptState:
    return ScriptState(phase=jnp.zeros((), jnp.int32))


def _yaw_rot(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def scripted_action(env, state, script: ScriptState, clear_margin: float = 0.03, press_lever=True):
    """(action, new script state) for one env (vmap it over a batch). `press_lever` may be traced."""
    ids, d, w = env.ids, state.data, state.world
    is_lever = w.handle == tasks_lib.LEVER
    door_angle = d.qpos[ids.door_qpos]
    lever_angle = d.qpos[ids.handle_qpos]
    f = env.frames(d.qpos, w)
    door_rot = f.door_rot  # door frame: x out of the closed door toward the robot, z up
    origin = f.handle_pos  # lever pivot on the door's front face
    s = w.hinge_side

    # Targets for the finger root, in the door frame at the handle's origin.
    x_gap = 0.5 * (w.stem_length - w.grip_radius)
    y_t = jnp.where(is_lever, s * (2 * w.grip_half_length - 0.025), 0.0)
    grip_top = jnp.where(is_lever, w.grip_radius, w.grip_half_length + w.grip_radius)
    z_rest = grip_top + 0.006 + 0.004
    phase = script.phase
    local = jnp.stack([
        jnp.where(phase == 3, x_gap + 0.25 * w.opening, x_gap),
        y_t,
        jnp.select([phase == 0, (phase >= 2) & is_lever], [z_rest + 0.07, jnp.where(press_lever, z_rest - 0.15, z_rest)], z_rest),
    ])
    target_root = origin + door_rot @ local

    # Hook orientation target and the body position that puts the finger root on its target.
    yaw_t, pitch_t, roll_t = door_angle, 0.0, 0.02
    body_target = target_root - _yaw_rot(yaw_t) @ FINGER_ROOT
    pos = f.hook_pos
    root = pos + f.hook_rot @ FINGER_ROOT

    kp, kd, kpr, kdr = 8.0, 4.0, 5.0, 3.0
    lin = kp * (body_target - pos) - kd * d.qvel[:3]
    ang_t = jnp.stack([yaw_t, pitch_t, roll_t])
    ang = kpr * (ang_t - d.qpos[3:6]) - kdr * d.qvel[3:6]
    action = jnp.clip(jnp.concatenate([lin, ang]), -1.0, 1.0)

    # Phase transitions: reached the pre-grasp point; lowered into the gap; lever past the latch.
    err = jnp.linalg.norm(root - target_root)
    ang_ok = jnp.all(jnp.abs(ang_t - d.qpos[3:6]) < 0.08)
    slow = jnp.linalg.norm(d.qvel[:3]) < 0.15
    lowered = jnp.abs(door_rot.T @ (root - origin) - local)[2] < 0.006
    clear = jnp.abs(lever_angle) > env.config.physics.latch_clear_angle + clear_margin
    nxt = jnp.select(
        [(phase == 0) & (err < 0.012) & ang_ok & slow,
         (phase == 1) & lowered & slow,
         (phase == 2) & (clear | ~is_lever | ~jnp.asarray(press_lever))],
        [1, 2, 3], phase)
    return action, ScriptState(phase=nxt.astype(jnp.int32))


def scripted_episode(env, key, task, world_index, press_lever=True):
    """One episode under the scripted opener. With press_lever=False the hook bar only rests on a lever and
    the hook pulls or pushes the handle straight away (the latch test). Returns (final env state, per-step trace)."""
    state = env.reset(key, task, world_index)

    def body(carry, _):
        s, sc = carry
        a, sc = scripted_action(env, s, sc, press_lever=press_lever)
        s = env.step(s, a)
        return (s, sc), {"action": a, "phase": sc.phase, "door_angle": s.metrics["door_angle"],
                         "lever_angle": s.metrics["lever_angle"], "success": s.success}

    (state, _), trace = jax.lax.scan(body, (state, init_script()), None, length=env.config.episode_length)
    return state, trace
