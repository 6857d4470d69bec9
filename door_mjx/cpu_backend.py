"""MuJoCo C physics inside a compiled JAX program: a native XLA FFI call, or `jax.pure_callback` into a
batched `mujoco.rollout`.

Why: on CPU, MJX-JAX pays for every contact slot on every step and runs many small XLA kernels; MuJoCo C
pays only for active contacts. The env's `step` calls `BatchedMujocoPhysics.step` for one env; under
`jax.vmap` (a batch of envs, and seeds on top) the call receives the whole batch at once
(`vmap_method="broadcast_all"`), flattens the leading axes and steps every env on a few threads.

Two ways in, the same numbers bit for bit (tests/test_backends.py): the native step (door_mjx/native,
compiled on first use) takes XLA's buffers in C and calls Python only when an env's world changed; the
callback runs this module's host step on every policy step. The native step is used where it builds
(1.2x the callback's throughput here: docs/BENCHMARKS.md, "The native step").

Each env slot of the flattened batch has its own MjModel, a copy of the scene's model with that env's
world written in (`scene.apply_worlds_mujoco`, the same fields and values as the MJX models). A world is
rewritten only when the world parameters of that slot changed since the last call (a reset), so a step
writes almost nothing on the host; the slots that changed in one call are rewritten as one batch. With the
seeds sharded over several local devices each device calls in with its own envs: a slot then keeps one copy
per device (`_sync_worlds`).

Cost: the callback's inputs cross as one packed float32 array (JAX pays per callback argument), and the
host arrays of the rollout are allocated once per batch size. Where the remaining time goes (the rollout
itself, the callback's entry and exit, the JAX side): `python -m experiments.bench.env`, docs/BENCHMARKS.md.

Determinism: each env's rollout starts from its (qpos, qvel) with a zero solver warm start, so results do
not depend on which thread ran which env. MuJoCo C resets a simulation itself when its accelerations blow
up; the env's finiteness and speed checks then see a restarted (finite) state, not a NaN.
"""

from __future__ import annotations

import ctypes
import os
import threading
import traceback
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from door_mjx import scene as scene_lib
from door_mjx.native import NativeBuildError

_START_TIME = 1.0  # rollouts start here; a time below it means MuJoCo reset the simulation


def _as_slice(idx: np.ndarray):
    """A run of consecutive indices as a slice (a view, not a gather), else the indices themselves."""
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


class BatchedMujocoPhysics:
    """``native``: True steps through the native FFI call (door_mjx/native, the same numbers without the
    Python callback on every step); False the callback into mujoco.rollout; None (the default) the native
    call where it builds, else the callback with a warning."""

    def __init__(self, mj_model: mujoco.MjModel, ids: scene_lib.SceneIds, physics: scene_lib.PhysicsConfig,
                 reward_substep: int, threads: int = 0, ways: int | None = None, native: bool | None = None):
        self.base = mj_model
        self.ids = ids
        self.physics = physics
        self.reward_substep = reward_substep
        self.threads = threads if threads > 0 else (os.cpu_count() or 1)
        self._models: list[list[mujoco.MjModel]] = []  # [way][slot]
        self._worlds: np.ndarray | None = None  # [way, slot, world numbers]
        self._calls = 0
        self.worlds_written = 0  # models rewritten so far (a reset's new world; benchmarks read it)
        self._bufs: dict[int, dict[str, np.ndarray]] = {}
        self._ways = ways  # model copies per slot; None: one per local device, fixed at the first step
        self._datas = [mujoco.MjData(mj_model) for _ in range(self.threads)]
        # One persistent thread pool per physics object (mujoco.rollout's own persistent pool is global).
        self._rollout = mj_rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        self._lock = threading.Lock()
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = mujoco.mj_stateSize(mj_model, self._spec)
        self._qpos_idx, self._qvel_idx = self._state_layout()
        self.native = self._native_handle() if native is not False else None
        if native and self.native is None:
            raise NativeBuildError(self._native_error)

    def _native_handle(self):
        """The native step's physics object (None where the library cannot be built: the callback path)."""
        from door_mjx import native

        if jax.default_backend() != "cpu":  # the FFI target is the CPU's; a callback reaches any device
            self._native_error = f"the native step runs in CPU programs, not {jax.default_backend()}'s"
            return None
        try:
            lib = native.load()
        except native.NativeBuildError as exc:
            self._native_error = str(exc)
            warnings.warn(f"door_mjx: the native physics step is unavailable, stepping through the callback "
                          f"(the same numbers, slower): {str(exc).splitlines()[0]}", stacklevel=3)
            return None
        idx = lambda sl, k: (ctypes.c_int * k)(*np.arange(self._nstate)[sl].tolist())  # noqa: E731
        # The C side keeps the callback's address: it lives as long as this object, which the env holds.
        self._sync_fn = native.SYNC_FN(self._native_sync)
        return int(lib.door_physics_new(self.base._address, self.physics.substeps, self.reward_substep,
                                        self.threads, idx(self._qpos_idx, self.base.nq),
                                        idx(self._qvel_idx, self.base.nv), self._time_idx, self._sync_fn))

    def _native_sync(self, worlds, n, width, out) -> int:
        """Called from C when a world row changed: rewrite what changed (`_sync_worlds`, the callback path's
        code) and write every env's MjModel address. Returns 0, or 1 after printing the error (an exception
        cannot cross into C)."""
        try:
            flat = np.ctypeslib.as_array(worlds, (n, width)).copy()
            models = self._sync_worlds(flat)
            np.ctypeslib.as_array(out, (n,))[:] = [m._address for m in models]
            return 0
        except Exception:  # noqa: BLE001 - reported, then the call fails with XLA's error
            traceback.print_exc()
            return 1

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
        return _as_slice(qpos_idx), _as_slice(qvel_idx)

    def pack_worlds(self, worlds) -> np.ndarray:
        """Host-side packing of a batch of worlds (leaves with a leading axis of k) into the [k, width]
        float32 rows that `step` sends across the callback, and the layout `_unpack_world` reads them by:
        for code (benchmarks, tests) that writes worlds without stepping."""
        leaves, treedef = jax.tree_util.tree_flatten(worlds)
        self._world_layout = (treedef, [(np.shape(x)[1:], np.asarray(x).dtype) for x in leaves])
        k = np.shape(leaves[0])[0]
        return np.concatenate([np.asarray(x, np.float32).reshape(k, -1) for x in leaves], axis=1)

    def _unpack_world(self, rows: np.ndarray):
        """WorldParams (numpy) from rows of the packed world numbers: one row gives one env's world, a
        [k, width] array gives k worlds, each leaf with a leading axis of k."""
        treedef, layout = self._world_layout
        lead = rows.shape[:-1]
        leaves, at = [], 0
        for shape, dtype in layout:
            size = int(np.prod(shape))
            leaves.append(rows[..., at:at + size].reshape(lead + tuple(shape)).astype(dtype))
            at += size
        return jax.tree_util.tree_unflatten(treedef, leaves)

    def _sync_worlds(self, flat: np.ndarray) -> list[mujoco.MjModel]:
        """The MjModel for each of the ``n`` slots (rows of ``flat``, the packed world numbers), holding
        the world the slot holds now.

        Each slot keeps ``ways`` model copies (one per local device): when the seed axis is sharded
        (hnppo_jax.layout), every device calls this with its own envs in the same slots, and one copy per
        slot would rewrite every world on every step. A slot reuses the copy that already holds its world,
        else rewrites its least recently used one. On one device (one way) this is the plain cache."""
        n = flat.shape[0]
        if self._worlds is None:
            self.ways = self._ways or max(1, jax.local_device_count())
            self._models = [[] for _ in range(self.ways)]
            self._worlds = np.full((self.ways, 0, flat.shape[1]), np.nan, np.float32)
            self._last_used = np.zeros((self.ways, 0), np.int64)
        have = self._worlds.shape[1]
        if have < n:
            for way in self._models:
                way.extend(self.base.__copy__() for _ in range(n - have))
            self._worlds = np.concatenate(
                [self._worlds, np.full((self.ways, n - have, flat.shape[1]), np.nan, np.float32)], 1)
            self._last_used = np.concatenate([self._last_used, np.zeros((self.ways, n - have), np.int64)], 1)
        self._calls += 1
        if self.ways == 1:
            # One copy per slot (one device): no copy to choose, so the check is one comparison and the
            # models are the cache's own list. Every policy step pays this path (docs/BENCHMARKS.md).
            hit = np.all(self._worlds[0, :n] == flat, axis=1)
            way = np.zeros(n, np.intp)
        else:
            match = np.all(self._worlds[:, :n] == flat[None], axis=2)  # [ways, n]
            hit = match.any(0)
            way = np.where(hit, np.argmax(match, 0), np.argmin(self._last_used[:, :n], 0))
        changed = np.flatnonzero(~hit)
        if changed.size:
            scene_lib.apply_worlds_mujoco([self._models[way[i]][i] for i in changed],
                                          self._unpack_world(flat[changed]), self.ids, self.physics)
            self._worlds[way[changed], changed] = flat[changed]
            self.worlds_written += int(changed.size)
        if self.ways == 1:
            return self._models[0][:n]
        self._last_used[way, np.arange(n)] = self._calls
        return [self._models[w][i] for i, w in enumerate(way)]

    def _buffers(self, n: int) -> dict[str, np.ndarray]:
        """The rollout's host arrays for a batch of ``n``, allocated once per batch size.

        Only qpos, qvel and the controls are written per call; the rest of the initial state (time, the
        zero act and warm start) never changes, and `mujoco.rollout` writes the outputs in full."""
        bufs = self._bufs.get(n)
        if bufs is None:
            nstep = self.physics.substeps
            state = np.zeros((n, self._nstate))
            state[:, self._time_idx] = _START_TIME
            bufs = dict(state=state, control=np.zeros((n, nstep, self.base.nu)),
                        warmstart=np.zeros((n, self.base.nv)), out=np.empty((n, nstep, self._nstate)),
                        sensordata=np.empty((n, nstep, self.base.nsensordata)))
            self._bufs[n] = bufs
        return bufs

    def _chunk(self, n: int) -> int:
        """Envs per thread-pool task: two tasks per thread, where mujoco.rollout's default (n / (10
        threads)) pays its per-task overhead five times as often (measured: docs/BENCHMARKS.md, "Where the
        CPU backend's time goes"). Which thread runs an env does not change its numbers."""
        return max(1, -(-n // (2 * self.threads)))

    def _host_step(self, packed):
        with self._lock:
            nq, nv, nu = self.base.nq, self.base.nv, self.base.nu
            lead = packed.shape[:-1]
            n = int(np.prod(lead)) if lead else 1
            flat = np.asarray(packed).reshape(n, -1)
            w = flat.shape[1] - (nq + nv + nu)
            qpos, qvel, ctrl = flat[:, w:w + nq], flat[:, w + nq:w + nq + nv], flat[:, w + nq + nv:]
            models = self._sync_worlds(flat[:, :w])
            b = self._buffers(n)
            b["state"][:, self._qpos_idx] = qpos
            b["state"][:, self._qvel_idx] = qvel
            b["control"][:] = ctrl[:, None, :]
            self._rollout.rollout(models, self._datas, b["state"], b["control"],
                                  control_spec=mujoco.mjtState.mjSTATE_CTRL.value, skip_checks=True,
                                  nstep=self.physics.substeps, initial_warmstart=b["warmstart"], state=b["out"],
                                  sensordata=b["sensordata"], chunk_size=self._chunk(n))
            out = b["out"]
            # MuJoCo C resets a simulation whose state went bad (time restarts at 0): report it as diverged.
            bad_input = ~(np.isfinite(qpos).all(1) & np.isfinite(qvel).all(1))
            diverged = bad_input | np.any(out[:, :, self._time_idx] < _START_TIME, axis=1)
            f32 = lambda a, k: a.astype(np.float32).reshape(*lead, k)  # noqa: E731
            return (f32(out[:, self.reward_substep - 1, self._qpos_idx], nq), f32(out[:, -1, self._qpos_idx], nq),
                    f32(out[:, -1, self._qvel_idx], nv), diverged.reshape(lead))

    def step(self, world, qpos, qvel, ctrl):
        """(qpos at the reward substep, final qpos, final qvel, diverged) after one policy step of one env.

        Everything crosses the callback as one float32 array each way: JAX's callback machinery pays per
        argument (a device_put each), and the world alone is 21 leaves. The world's integer fields are
        small labels (task, handle, sides), exact in float32."""
        leaves, treedef = jax.tree_util.tree_flatten(world)
        self._world_layout = (treedef, [(jnp.shape(x), jnp.result_type(x)) for x in leaves])
        nq, nv = self.base.nq, self.base.nv
        world_row = [jnp.ravel(x).astype(jnp.float32) for x in leaves]
        state = [jnp.ravel(x).astype(jnp.float32) for x in (qpos, qvel, ctrl)]
        shapes = (jax.ShapeDtypeStruct((nq,), jnp.float32), jax.ShapeDtypeStruct((nq,), jnp.float32),
                  jax.ShapeDtypeStruct((nv,), jnp.float32), jax.ShapeDtypeStruct((), jnp.bool_))
        if self.native is not None:  # XLA passes buffers to C without a per-argument cost: no packing
            from door_mjx import native

            call = jax.ffi.ffi_call(native.TARGET, shapes, vmap_method="broadcast_all")
            return call(jnp.concatenate(world_row), *state, handle=np.int64(self.native))
        packed = jnp.concatenate(world_row + state)
        return jax.pure_callback(self._host_step, shapes, packed, vmap_method="broadcast_all")
