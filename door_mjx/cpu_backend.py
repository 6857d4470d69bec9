"""MuJoCo C physics inside a compiled JAX program: `jax.pure_callback` into a batched `mujoco.rollout`.

Why: on CPU, MJX-JAX pays for every contact slot on every step and runs many small XLA kernels; MuJoCo C
pays only for active contacts. The env's `step` calls `BatchedMujocoPhysics.step` for one env; under
`jax.vmap` (a batch of envs, and seeds on top) the callback receives the whole batch at once
(`vmap_method="broadcast_all"`), flattens the leading axes and steps every env in one multithreaded
rollout.

Each env slot of the flattened batch has its own MjModel, a copy of the scene's model with that env's
world written in (`scene.apply_world_mujoco`, the same fields and values as the MJX models). A world is
rewritten only when the world parameters of that slot changed since the last call (a reset), so a step
writes almost nothing on the host. With the seeds sharded over several local devices each device calls
in with its own envs: a slot then keeps one copy per device (`_sync_worlds`).

Determinism: each env's rollout starts from its (qpos, qvel) with a zero solver warm start, so results do
not depend on which thread ran which env. MuJoCo C resets a simulation itself when its accelerations blow
up; the env's finiteness and speed checks then see a restarted (finite) state, not a NaN.
"""

from __future__ import annotations

import os
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from door_mjx import scene as scene_lib

_START_TIME = 1.0  # rollouts start here; a time below it means MuJoCo reset the simulation


class BatchedMujocoPhysics:
    def __init__(self, mj_model: mujoco.MjModel, ids: scene_lib.SceneIds, physics: scene_lib.PhysicsConfig,
                 reward_substep: int, threads: int = 0, ways: int | None = None):
        self.base = mj_model
        self.ids = ids
        self.physics = physics
        self.reward_substep = reward_substep
        self.threads = threads if threads > 0 else (os.cpu_count() or 1)
        self._models: list[list[mujoco.MjModel]] = []  # [way][slot]
        self._worlds: np.ndarray | None = None  # [way, slot, world numbers]
        self._calls = 0
        self._ways = ways  # model copies per slot; None: one per local device, fixed at the first step
        self._datas = [mujoco.MjData(mj_model) for _ in range(self.threads)]
        # One persistent thread pool per physics object (mujoco.rollout's own persistent pool is global).
        self._rollout = mj_rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        self._lock = threading.Lock()
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = mujoco.mj_stateSize(mj_model, self._spec)
        self._qpos_idx, self._qvel_idx = self._state_layout()

    def _state_layout(self):
        # Where qpos and qvel sit inside MuJoCo's full-physics state vector, read off MuJoCo itself.
        d = mujoco.MjData(self.base)
        d.qpos[:] = 1000 + np.arange(self.base.nq)
        d.qvel[:] = 2000 + np.arange(self.base.nv)
        d.time = 999.0
        s = np.zeros(self._nstate)
        mujoco.mj_getState(self.base, d, s, self._spec)
        self._time_idx = int(np.flatnonzero(s == 999.0)[0])
        qpos_idx = np.array([int(np.flatnonzero(s == 1000 + i)[0]) for i in range(self.base.nq)])
        qvel_idx = np.array([int(np.flatnonzero(s == 2000 + i)[0]) for i in range(self.base.nv)])
        return qpos_idx, qvel_idx

    def _sync_worlds(self, leaves: list[np.ndarray], n: int) -> list[mujoco.MjModel]:
        """The MjModel for each of the ``n`` slots, holding the world the slot holds now.

        Each slot keeps ``ways`` model copies (one per local device): when the seed axis is sharded
        (hnppo_jax.layout), every device calls this with its own envs in the same slots, and one copy per
        slot would rewrite every world on every step. A slot reuses the copy that already holds its world,
        else rewrites its least recently used one. On one device (one way) this is the plain cache."""
        flat = np.concatenate([x.reshape(n, -1).astype(np.float64) for x in leaves], axis=1)
        if self._worlds is None:
            self.ways = self._ways or max(1, jax.local_device_count())
            self._models = [[] for _ in range(self.ways)]
            self._worlds = np.full((self.ways, 0, flat.shape[1]), np.nan)
            self._last_used = np.zeros((self.ways, 0), np.int64)
        have = self._worlds.shape[1]
        if have < n:
            for way in self._models:
                way.extend(self.base.__copy__() for _ in range(n - have))
            self._worlds = np.concatenate([self._worlds, np.full((self.ways, n - have, flat.shape[1]), np.nan)], 1)
            self._last_used = np.concatenate([self._last_used, np.zeros((self.ways, n - have), np.int64)], 1)
        self._calls += 1
        slots = np.arange(n)
        match = np.all(self._worlds[:, :n] == flat[None], axis=2)  # [ways, n]
        hit = match.any(0)
        way = np.where(hit, np.argmax(match, 0), np.argmin(self._last_used[:, :n], 0))
        changed = np.flatnonzero(~hit)
        if changed.size:
            per_env = [x.reshape(n, *x.shape[x.ndim - nd:]) for x, nd in zip(leaves, self._leaf_ndim)]
            for i in changed:
                world = jax.tree_util.tree_unflatten(self._treedef, [x[i] for x in per_env])
                scene_lib.apply_world_mujoco(self._models[way[i]][i], world, self.ids, self.physics)
            self._worlds[way[changed], changed] = flat[changed]
        self._last_used[way, slots] = self._calls
        return [self._models[w][i] for i, w in enumerate(way)]

    def _host_step(self, world_leaves, qpos, qvel, ctrl):
        with self._lock:
            lead = qpos.shape[:-1]
            n = int(np.prod(lead)) if lead else 1
            leaves = [np.asarray(x) for x in world_leaves]
            models = self._sync_worlds(leaves, n)
            state = np.zeros((n, self._nstate))
            state[:, self._time_idx] = _START_TIME
            state[:, self._qpos_idx] = np.asarray(qpos, np.float64).reshape(n, -1)
            state[:, self._qvel_idx] = np.asarray(qvel, np.float64).reshape(n, -1)
            control = np.repeat(np.asarray(ctrl, np.float64).reshape(n, 1, -1), self.physics.substeps, axis=1)
            nstep = self.physics.substeps
            out = np.empty((n, nstep, self._nstate))
            self._rollout.rollout(models, self._datas, state, control,
                                  control_spec=mujoco.mjtState.mjSTATE_CTRL.value, skip_checks=True, nstep=nstep,
                                  initial_warmstart=np.zeros((n, self.base.nv)), state=out,
                                  sensordata=np.empty((n, nstep, self.base.nsensordata)))
            # MuJoCo C resets a simulation whose state went bad (time restarts at 0): report it as diverged.
            bad_input = ~(np.isfinite(qpos).reshape(n, -1).all(1) & np.isfinite(qvel).reshape(n, -1).all(1))
            diverged = bad_input | np.any(out[:, :, self._time_idx] < _START_TIME, axis=1)
            q_reward = out[:, self.reward_substep - 1][:, self._qpos_idx]
            q_final = out[:, -1][:, self._qpos_idx]
            v_final = out[:, -1][:, self._qvel_idx]
            f32 = lambda a, k: a.astype(np.float32).reshape(*lead, k)  # noqa: E731
            return (f32(q_reward, self.base.nq), f32(q_final, self.base.nq), f32(v_final, self.base.nv),
                    diverged.reshape(lead))

    def step(self, world, qpos, qvel, ctrl):
        """(qpos at the reward substep, final qpos, final qvel, diverged) after one policy step of one env."""
        leaves, treedef = jax.tree_util.tree_flatten(world)
        self._treedef = treedef
        self._leaf_ndim = [jnp.ndim(x) for x in leaves]
        nq, nv = self.base.nq, self.base.nv
        shapes = (jax.ShapeDtypeStruct((nq,), jnp.float32), jax.ShapeDtypeStruct((nq,), jnp.float32),
                  jax.ShapeDtypeStruct((nv,), jnp.float32), jax.ShapeDtypeStruct((), jnp.bool_))
        return jax.pure_callback(self._host_step, shapes, leaves, qpos, qvel, ctrl, vmap_method="broadcast_all")
