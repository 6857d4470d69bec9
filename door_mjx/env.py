"""The door-opening environment: pure `reset` / `step` functions over MJX, batched with `jax.vmap`.

Each env carries its own world (`WorldParams`) in its state; the mjx.Model it steps is the base model with
that world's fields written in (scene.apply_world_mjx), so a vmapped batch of envs is a batch of models
that differ only in data. The task id is data too: one compiled program serves all six tasks.

Semantics follow the reference (docs/REFERENCE.md, section 2): a floating hook with 6 motors, a 15-dim observation, the
DoorGym reward terms, 0.08 s per policy step, 128 policy steps per episode, success when the door has
reached |angle| >= 0.2 rad at any policy step. The reference computes each env step's reward from the state
before that step and keeps only the last of the 4 repeated env steps; here the reward is read at the same
moment, 3/4 into the policy step (`reward_substep`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from door_mjx.mjx_import import import_mjx

mjx = import_mjx()  # quietly: see door_mjx.mjx_import

from door_mjx import cpu_backend, kinematics  # noqa: E402
from door_mjx import scene as scene_lib
from door_mjx import tasks as tasks_lib
from door_mjx import worlds as worlds_lib

OBS_DIM = 15
ACTION_DIM = 6
BACKENDS = ("auto", "mjx", "mujoco")


@struct.dataclass
class CpuPhysics:
    """The MuJoCo C backend's per-env state: the simulation is rebuilt from (qpos, qvel) at every step."""

    qpos: jax.Array
    qvel: jax.Array


@dataclasses.dataclass(frozen=True)
class RewardWeights:
    """DoorGym's reward terms; the reference's weights are the defaults."""

    distance: float = 1.0
    log_distance: float = 1.0
    log_eps: float = 0.005
    constant: float = 5.0
    orientation: float = 1.0
    door_angle: float = 30.0
    control: float = 1.0
    lever_angle: float = 50.0

    def __post_init__(self):
        if self.log_eps <= 0:
            raise ValueError(f"RewardWeights.log_eps must be > 0, got {self.log_eps}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    physics: scene_lib.PhysicsConfig = scene_lib.PhysicsConfig()
    reward: RewardWeights = RewardWeights()
    ranges: worlds_lib.WorldRanges = worlds_lib.WorldRanges()
    episode_length: int = 128  # policy steps
    success_angle: float = 0.2  # rad
    worlds_per_task: int = 3000
    world_seed: int = 0
    knob_per_episode: bool = True  # redraw the knob position at every training reset, as the reference
    reset_noise: float = 0.3  # slides and z/y hinges
    max_qvel: float = 100.0  # beyond this the physics is treated as diverged and the env is reset
    backend: str = "auto"  # "mjx" (MJX-JAX), "mujoco" (MuJoCo C via a callback), "auto": mujoco on CPU
    threads: int = 0  # MuJoCo C threads (0: all cores)

    def __post_init__(self):
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.worlds_per_task < 1:
            raise ValueError(f"worlds_per_task must be >= 1, got {self.worlds_per_task}")
        if not 0 < self.success_angle < 1.57:
            raise ValueError(f"success_angle must be in (0, 1.57), got {self.success_angle}")
        if self.reset_noise < 0 or self.max_qvel <= 0:
            raise ValueError("reset_noise must be >= 0 and max_qvel > 0")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")

    def resolved_backend(self) -> str:
        if self.backend != "auto":
            return self.backend
        return "mujoco" if jax.default_backend() == "cpu" else "mjx"

    @property
    def reward_substep(self) -> int:
        return max(1, (3 * self.physics.substeps) // 4)


@struct.dataclass
class EnvState:
    data: mjx.Data | CpuPhysics  # by backend; both have .qpos and .qvel
    world: worlds_lib.WorldParams
    obs: jax.Array
    reward: jax.Array
    done: jax.Array  # episode ended at this step (always by the time limit)
    steps: jax.Array  # policy steps taken in this episode
    success: jax.Array  # |door angle| has reached success_angle in this episode
    key: jax.Array
    metrics: dict


class DoorEnv:
    """Holds the compiled-once scene; `reset` and `step` are pure functions of their arguments."""

    def __init__(self, config: EnvConfig = EnvConfig(), native: bool | None = None):
        """``native`` (MuJoCo C backend): the native FFI step (True), the callback (False), or the native
        step where it builds (None, the default); the numbers are the same (door_mjx.cpu_backend)."""
        self.config = config
        self.backend = config.resolved_backend()
        self.mj_model, self.ids = scene_lib.build_model(config.physics)
        self.base_model = mjx.put_model(self.mj_model)
        self._cpu = None
        if self.backend == "mujoco":
            self._cpu = cpu_backend.BatchedMujocoPhysics(self.mj_model, self.ids, config.physics,
                                                         config.reward_substep, config.threads, native=native)

    # -- pieces -----------------------------------------------------------------------------------------
    @property
    def native_step(self) -> bool:
        """Whether the MuJoCo C backend steps through the native FFI call (False: the callback, or MJX)."""
        return self._cpu is not None and self._cpu.native is not None

    @property
    def observation_size(self) -> int:
        return OBS_DIM

    @property
    def action_size(self) -> int:
        return ACTION_DIM

    def model_for(self, world: worlds_lib.WorldParams):
        return scene_lib.apply_world_mjx(self.base_model, world, self.ids, self.config.physics)

    def world(self, task, index, knob_key=None) -> worlds_lib.WorldParams:
        w = worlds_lib.sample_world(task, index, self.config.world_seed, self.config.ranges)
        if knob_key is not None:
            sy, sz = worlds_lib.sample_knob_shift(knob_key, w.handle, self.config.ranges)
            w = w.replace(knob_shift_y=sy, knob_shift_z=sz)
        return w

    def frames(self, qpos, world) -> kinematics.Frames:
        return kinematics.frames(qpos, world, self.ids, self.config.physics)

    def door_angle(self, data):
        return data.qpos[self.ids.door_qpos]

    def lever_angle(self, data):
        return data.qpos[self.ids.handle_qpos]

    def observe(self, qpos, qvel, world):
        f = self.frames(qpos, world)
        return jnp.concatenate([qpos[:6], qvel[:6], f.fingertip - f.target])

    def distance(self, qpos, world):
        f = self.frames(qpos, world)
        return jnp.linalg.norm(f.fingertip - f.target)

    def reward(self, qpos, world, action):
        """DoorGym's reward terms at configuration qpos (the orientation term compares the hook's and the
        knob's Euler angles with the roll zeroed, as the reference)."""
        w = self.config.reward
        f = self.frames(qpos, world)
        dist = jnp.linalg.norm(f.fingertip - f.target)
        e_diff = (kinematics.euler_xyz(f.hook_rot) - kinematics.euler_xyz(f.handle_rot)).at[0].set(0.0)
        lever = jnp.where(world.handle == tasks_lib.LEVER, jnp.abs(qpos[self.ids.handle_qpos]), 0.0)
        return (-w.distance * dist - w.log_distance * jnp.log(dist**2 + w.log_eps) - w.constant
                - w.orientation * jnp.linalg.norm(e_diff) + w.door_angle * jnp.abs(qpos[self.ids.door_qpos])
                - w.control * jnp.mean(action**2) + w.lever_angle * lever)

    # -- API --------------------------------------------------------------------------------------------
    def reset(self, key, task, world_index=None) -> EnvState:
        """A new episode of task `task` on world `world_index` (drawn at random from the training pool
        when None). Evaluation passes a held-out index from `worlds.eval_world_index`."""
        cfg = self.config
        key, k_world, k_knob = jax.random.split(key, 3)
        if world_index is None:
            world_index = jax.random.randint(k_world, (), 0, cfg.worlds_per_task)
            world = self.world(task, world_index, k_knob if cfg.knob_per_episode else None)
        else:
            world = self.world(task, world_index)
        return self._initial_state(key, world)

    def step(self, state: EnvState, action) -> EnvState:
        """One policy step (physics.substeps physics steps with the action held)."""
        cfg = self.config
        action = jnp.clip(action, -1.0, 1.0)
        data, q_reward, diverged = self._physics(state.data, state.world, action)
        reward = self.reward(q_reward, state.world, action).astype(jnp.float32)
        obs = self.observe(data.qpos, data.qvel, state.world)
        ok = (~diverged & jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
              & jnp.all(jnp.abs(data.qvel) < cfg.max_qvel) & jnp.isfinite(reward) & jnp.all(jnp.isfinite(obs)))
        steps = state.steps + 1
        success = jnp.maximum(state.success, (jnp.abs(self.door_angle(data)) >= cfg.success_angle).astype(jnp.float32))
        done = (steps >= cfg.episode_length).astype(jnp.float32)
        new = state.replace(data=data, obs=obs, reward=reward, done=done, steps=steps, success=success)
        # Diverged physics: start this env over on the same world and count it; the learner sees the
        # fresh observation and zero reward, never a NaN.
        key, k_reset = jax.random.split(state.key)
        fresh = self._initial_state(k_reset, state.world)
        fresh = fresh.replace(done=done, steps=steps, metrics=new.metrics)
        new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, fresh)
        metrics = {"door_angle": self.door_angle(new.data), "lever_angle": self.lever_angle(new.data),
                   "success": new.success, "nonfinite_resets": 1.0 - ok.astype(jnp.float32),
                   "distance": self.distance(new.data.qpos, new.world)}
        return new.replace(key=key, metrics=metrics)

    def _physics(self, data, world, action):
        """One policy step of physics: (new physics state, qpos at the reward substep, diverged flag)."""
        cfg = self.config
        if self.backend == "mujoco":
            q_reward, qpos, qvel, diverged = self._cpu.step(world, data.qpos, data.qvel, action)
            return CpuPhysics(qpos=qpos, qvel=qvel), q_reward, diverged
        model = self.model_for(world)

        def substep(d, _):
            return mjx.step(model, d), None

        data = data.replace(ctrl=action)
        data, _ = jax.lax.scan(substep, data, None, length=cfg.reward_substep)
        q_reward = data.qpos
        data, _ = jax.lax.scan(substep, data, None, length=cfg.physics.substeps - cfg.reward_substep)
        return data, q_reward, jnp.zeros((), bool)

    def _initial_state(self, key, world) -> EnvState:
        """Robot at its start pose plus the reference's noise, door and lever closed, zero velocity."""
        key, k_pos, k_roll = jax.random.split(key, 3)
        n = self.config.reset_noise
        noise = jax.random.uniform(k_pos, (5,), minval=-n, maxval=n)
        roll = jax.random.uniform(k_roll, (), minval=0.0, maxval=3.13)
        qpos = jnp.zeros(self.mj_model.nq).at[:5].set(noise).at[5].set(roll)
        qvel = jnp.zeros(self.mj_model.nv)
        if self.backend == "mujoco":
            data = CpuPhysics(qpos=qpos, qvel=qvel)
        else:
            model = self.model_for(world)
            data = mjx.forward(model, mjx.make_data(model).replace(qpos=qpos))
        zero = jnp.zeros(())
        metrics = {"door_angle": zero, "lever_angle": zero, "success": zero, "nonfinite_resets": zero,
                   "distance": self.distance(qpos, world)}
        return EnvState(data=data, world=world, obs=self.observe(qpos, qvel, world), reward=zero, done=zero,
                        steps=jnp.zeros((), jnp.int32), success=zero, key=key, metrics=metrics)

    def auto_reset_step(self, state: EnvState, action, task) -> tuple[EnvState, jax.Array]:
        """`step`, then start a new training episode (new world) where the episode ended.

        Returns the new state and the observation that ended the episode (the bootstrap input for a
        time-limit truncation), which the reset replaces in `state.obs`. `reward`, `done` and `metrics`
        (success included) describe the step taken, so an ended episode's success is `metrics["success"]`;
        `state.success` already belongs to the new episode."""
        new = self.step(state, action)
        key, k = jax.random.split(new.key)
        fresh = self.reset(k, task)
        final_obs = new.obs
        done = new.done > 0
        keep = ("reward", "done", "metrics")
        merged = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh.replace(key=key),
                              new.replace(key=key))
        merged = merged.replace(**{k_: getattr(new, k_) for k_ in keep})
        return merged, final_obs
