"""Env throughput: the vmapped MJX env against MuJoCo C on the same model, timestep and substeps.

    python -m experiments.bench.env [--batches 64,128,256,1024] [--train-batch 128] [--steps 16] [--repeats 3]

MJX: `jax.vmap(env.step)` inside a jitted `lax.scan` of `--steps` policy steps with random actions, each env
on its own world (its task cycling through the six). MuJoCo C: `mujoco.rollout` with 2 threads over per-env
MjModels written from the same worlds, the same actions held for the same substeps. The CPU backend: the
env itself with `backend="mujoco"` (MuJoCo C called through `jax.pure_callback` from inside the same jitted,
vmapped scan, observation and reward included). Policy steps/s are the
median of `--repeats` timed calls after one warm-up call; compile time is the first call's time minus a
timed call.

At the training batch the run also measures the limit and where the CPU backend's time goes:
``raw_mujoco_policy_steps_per_s`` (the raw rollout above), ``raw_mujoco_per_step_calls_policy_steps_per_s``
(the same rollout called once per policy step, as the env must: each call restarts from a state and a zero
warm start; at the backend's chunk size, and at mujoco's default in alternation:
``backend_chunk_over_default_chunk``), ``raw_carried_calls_policy_steps_per_s`` (the calls once per policy
step again, each from the previous call's last qpos and qvel: the backend's trajectory and host pattern
without the callback; ``raw_carried_calls_over_raw`` is what the zero warm start and the restarts cost,
``cpu_backend_over_raw_carried_calls`` what the callback and the JAX side cost), ``cpu_backend_over_raw``,
and ``profile_ms``, one policy step of the whole batch split into the JAX side (the env step with the
physics replaced by a pure-JAX stand-in), the callback's entry and exit (a no-op host function of the same
signature, less the JAX side), and on the host the world sync
(``_sync_worlds``), ``Rollout.rollout`` itself and the state packing (the host function less those two;
``state_packing_direct``: the host function with a no-op rollout, called from Python on the last step's
input, with the world sync in it).
The last line is a JSON object.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import time

from hnppo_jax.timing import machine_info


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="64,128,256,1024")
    p.add_argument("--train-batch", type=int, default=128, help="the batch reported in the JSON line (the cpu preset trains 128 envs)")
    p.add_argument("--steps", type=int, default=16, help="policy steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    if any(b < 1 for b in batches) or args.steps < 1 or args.repeats < 1 or args.threads < 1:
        p.error("batches, --steps, --repeats and --threads must be positive")
    if args.train_batch not in batches:
        batches.append(args.train_batch)

    import jax
    import jax.numpy as jnp

    from door_mjx import scene
    from door_mjx.env import ACTION_DIM, DoorEnv, EnvConfig

    env = DoorEnv(EnvConfig(backend="mjx"))
    # cpu_backend_*: the callback (the figures before the native step); native_*: the native step
    cpu_env = DoorEnv(EnvConfig(backend="mujoco", threads=args.threads), native=False)
    native_env = DoorEnv(EnvConfig(backend="mujoco", threads=args.threads))  # native where it builds
    sub = env.config.physics.substeps
    slots = scene.contact_slots(env.base_model)
    print(f"device: {jax.devices()[0].device_kind}; contact slots: {slots}; policy step = {sub} x "
          f"{env.config.physics.timestep} s", flush=True)

    results = {}
    for b in batches:
        tasks = jnp.arange(b) % 6
        states = jax.jit(jax.vmap(env.reset, in_axes=(0, 0, 0)))(jax.random.split(jax.random.PRNGKey(0), b),
                                                                   tasks, jnp.arange(b))
        actions = jax.random.uniform(jax.random.PRNGKey(1), (args.steps, b, ACTION_DIM), minval=-1, maxval=1)

        @jax.jit
        def run(s, acts):
            return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), s, acts)[0]

        mjx_t, compile_s = _time_calls(lambda: jax.block_until_ready(run(states, actions)), args.repeats)
        mjx_rate = b * args.steps / mjx_t

        lim = cpu_limits(cpu_env, b, args.steps, args.repeats, per_step_calls=b == args.train_batch,
                         native_env=native_env if b == args.train_batch and native_env.native_step else None)
        cb_rate, cb_compile, c_rate, c_calls_rate = lim["cpu_backend"], lim["cpu_backend_compile_s"], lim["raw"], \
            lim["raw_per_step_calls"]
        c_calls_default = lim["raw_per_step_calls_default_chunk"]
        results[b] = dict(mjx=mjx_rate, c=c_rate, compile_s=compile_s, cb=cb_rate, cb_compile=cb_compile,
                          c_calls=c_calls_rate, c_calls_default=c_calls_default, c_carried=lim["raw_carried_calls"],
                          native=lim["native_backend"])
        print(f"batch {b:5d}: MJX {mjx_rate:8.0f} policy steps/s (compile {compile_s:5.1f} s) | raw MuJoCo C "
              f"({args.threads} threads) {c_rate:8.0f} ({c_rate / mjx_rate:5.1f}x) | CPU backend in the scan "
              f"{cb_rate:8.0f} ({cb_rate / mjx_rate:5.1f}x MJX, compile {cb_compile:4.1f} s)", flush=True)

    prof = profile_cpu_step(cpu_env, args.train_batch, args.steps, args.repeats)
    native_prof = (profile_native_step(native_env, args.train_batch, args.steps, args.repeats)
                   if native_env.native_step else {})
    r = results[args.train_batch]
    print(f"batch {args.train_batch}: raw MuJoCo C called once per policy step {r['c_calls']:8.0f} policy steps/s "
          f"({r['c_calls'] / r['c_calls_default']:.2f}x mujoco's default chunk size); CPU backend over raw "
          f"{r['cb'] / r['c']:.2f}; raw calls carrying the trajectory {r['c_carried']:8.0f} "
          f"({r['c_carried'] / r['c']:.2f}x the one call; CPU backend over them {r['cb'] / r['c_carried']:.2f})",
          flush=True)
    if r["native"]:
        print(f"native step over the callback step {r['native'] / r['cb']:.2f} (native over raw "
              f"{r['native'] / r['c']:.2f})", flush=True)
    print("one policy step through the callback (ms): " + ", ".join(f"{k} {v:.3f}" for k, v in prof.items()),
          flush=True)
    if native_prof:
        print("one policy step through the native step (ms): "
              + ", ".join(f"{k} {v:.3f}" for k, v in native_prof.items()), flush=True)
    print(json.dumps({
        "device": jax.devices()[0].device_kind,
        "machine": machine_info(),
        "batch": args.train_batch,
        "mjx_policy_steps_per_s": round(r["mjx"], 1),
        "mujoco_c_policy_steps_per_s": round(r["c"], 1),
        "mujoco_c_over_mjx": round(r["c"] / r["mjx"], 2),
        "contact_slots": slots,
        "compile_s": round(r["compile_s"], 2),
        "cpu_backend_policy_steps_per_s": round(r["cb"], 1),
        "cpu_backend_over_mjx": round(r["cb"] / r["mjx"], 2),
        "cpu_backend_compile_s": round(r["cb_compile"], 2),
        "raw_mujoco_policy_steps_per_s": round(r["c"], 1),
        "raw_mujoco_per_step_calls_policy_steps_per_s": round(r["c_calls"], 1),
        "cpu_backend_over_raw": round(r["cb"] / r["c"], 3),
        "native_policy_steps_per_s": r["native"] and round(r["native"], 1),
        "native_over_raw": r["native"] and round(r["native"] / r["c"], 3),
        "native_over_callback": r["native"] and round(r["native"] / r["cb"], 3),
        "native_profile_ms": {k: round(v, 4) for k, v in native_prof.items()},
        "cpu_backend_over_raw_per_step_calls": round(r["cb"] / r["c_calls"], 3),
        "raw_per_step_calls_default_chunk_policy_steps_per_s": round(r["c_calls_default"], 1),
        "raw_carried_calls_policy_steps_per_s": round(r["c_carried"], 1),
        "raw_carried_calls_over_raw": round(r["c_carried"] / r["c"], 3),
        "cpu_backend_over_raw_carried_calls": round(r["cb"] / r["c_carried"], 3),
        "backend_chunk_over_default_chunk": round(r["c_calls"] / r["c_calls_default"], 3),
        "profile_ms": {k: round(v, 4) for k, v in prof.items()},
        "substeps": sub,
        "timestep": env.config.physics.timestep,
        "threads": args.threads,
        "by_batch": {str(k): {"mjx": round(v["mjx"], 1), "mujoco_c": round(v["c"], 1), "cpu_backend": round(v["cb"], 1)}
                     for k, v in results.items()},
    }))


def _time_calls(fn, repeats: int) -> tuple[float, float]:
    """(median seconds of ``repeats`` calls after one warm-up call, the warm-up's extra time: compile)."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return med, max(first - med, 0.0)


def bench_inputs(env, batch: int, steps: int):
    """The benchmarks' inputs: ``batch`` reset states (env i at task i % 6, world i) and ``steps`` x
    ``batch`` held random actions in [-1, 1], the same for every backend and piece timed."""
    import jax
    import jax.numpy as jnp

    from door_mjx.env import ACTION_DIM

    states = jax.jit(jax.vmap(env.reset, in_axes=(0, 0, 0)))(
        jax.random.split(jax.random.PRNGKey(0), batch), jnp.arange(batch) % 6, jnp.arange(batch))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, batch, ACTION_DIM), minval=-1, maxval=1)
    return states, actions


def step_scan(env):
    """``run(states, actions)``: the env's step alone, vmapped over the batch, in a jitted scan over the actions'
    leading axis. A new program per call: the physics is read when it is traced."""
    import jax

    return jax.jit(lambda s, acts: jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), s, acts)[0])


def time_calls(fn, record):
    """``fn`` wrapped so that each call's wall time (seconds) goes to ``record``: the profiles put it as an
    instance attribute over a backend method, which the host step looks up at every call."""
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            record(time.perf_counter() - t0)
    return wrapper


def stand_in_physics(env):
    """A cheap pure-JAX function with the CPU backend's ``step(world, qpos, qvel, ctrl)`` signature and shapes:
    patched in for ``env._cpu.step``, a program times its JAX side alone."""
    import jax.numpy as jnp

    nq = env.mj_model.nq

    def step(world, qpos, qvel, ctrl):
        q = qpos + 1e-3 * jnp.pad(ctrl, (0, nq - ctrl.shape[0]))
        return q, q, 0.99 * qvel, jnp.zeros((), bool)

    return step


def backend_program(env, batch: int, steps: int):
    """``(run, states, actions)``: :func:`step_scan` over :func:`bench_inputs`, the program ``cpu_backend``
    times."""
    states, actions = bench_inputs(env, batch, steps)
    return step_scan(env), states, actions


def cpu_limits(cpu_env, batch: int, steps: int, repeats: int, per_step_calls: bool = True,
               native_env=None) -> dict:
    """Policy steps/s of ``batch`` envs (task i % 6, world i) on the CPU backend and its limits, with the
    same worlds and held random actions: ``cpu_backend`` (the env's step in a jitted, vmapped ``steps``-step
    scan), ``raw`` (`mujoco.rollout` over per-env MjModels, one call for the ``steps`` policy steps) and
    ``raw_per_step_calls`` (:func:`raw_per_step_calls`; None unless ``per_step_calls``). With
    ``native_env`` (the same env on the other way in, e.g. the native step), ``native_backend`` too, its
    calls alternated with ``cpu_env``'s so that the two share the machine's state (None without it)."""
    import jax
    import mujoco
    import numpy as np
    from mujoco import rollout

    from door_mjx import scene

    threads = cpu_env._cpu.threads
    sub = cpu_env.config.physics.substeps
    run_cpu, states, actions = backend_program(cpu_env, batch, steps)
    cb_t, cb_compile = _time_calls(lambda: jax.block_until_ready(run_cpu(states, actions)), repeats)
    other = None
    if native_env is not None:
        run_other = step_scan(native_env)
        jax.block_until_ready(run_other(states, actions))
        mine, theirs = [cb_t], []
        for _ in range(repeats):
            theirs.append(_time_calls(lambda: jax.block_until_ready(run_other(states, actions)), 1)[0])
            mine.append(_time_calls(lambda: jax.block_until_ready(run_cpu(states, actions)), 1)[0])
        cb_t, other = statistics.median(mine), batch * steps / statistics.median(theirs)

    worlds = jax.tree.map(np.asarray, states.world)
    models = []
    for i in range(batch):
        m = cpu_env.mj_model.__copy__()
        scene.apply_world_mujoco(m, jax.tree.map(lambda x, i=i: x[i], worlds), cpu_env.ids, cpu_env.config.physics)
        models.append(m)
    datas = [mujoco.MjData(models[0]) for _ in range(threads)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.zeros((batch, mujoco.mj_stateSize(models[0], spec)))
    d0 = mujoco.MjData(models[0])
    for i in range(batch):
        d0.qpos[:] = np.asarray(states.data.qpos[i])
        d0.qvel[:] = 0.0
        mujoco.mj_getState(models[i], d0, init[i], spec)
    ctrl = np.repeat(np.asarray(actions).transpose(1, 0, 2), sub, axis=1).astype(np.float64)
    c_t, _ = _time_calls(lambda: rollout.rollout(models, datas, init, ctrl, persistent_pool=True), repeats)
    calls = calls_default = carried = None
    if per_step_calls:  # the backend's chunk size, mujoco's default and the carried state, alternated
        backend = cpu_env._cpu
        chunk = backend._chunk(batch)
        carry = (backend._qpos_idx, backend._qvel_idx)
        mine, default, carry_t = [], [], []
        for _ in range(repeats):
            mine.append(_time_calls(lambda: raw_per_step_calls(models, datas, init, ctrl, sub, chunk), 1)[0])
            default.append(_time_calls(lambda: raw_per_step_calls(models, datas, init, ctrl, sub), 1)[0])
            carry_t.append(_time_calls(lambda: raw_per_step_calls(models, datas, init, ctrl, sub, chunk, carry), 1)[0])
        calls, calls_default, carried = (batch * steps / statistics.median(t) for t in (mine, default, carry_t))
    return {"cpu_backend": batch * steps / cb_t, "cpu_backend_compile_s": cb_compile, "raw": batch * steps / c_t,
            "raw_per_step_calls": calls, "raw_per_step_calls_default_chunk": calls_default,
            "raw_carried_calls": carried, "native_backend": other}


def raw_per_step_calls(models, datas, init, ctrl, substeps, chunk_size=None, carry=None):
    """Raw `mujoco.rollout`, one call per policy step (as the CPU backend calls it: a restart from a state
    with a zero warm start, outputs preallocated, checks skipped), with ``chunk_size`` envs per thread-pool
    task (None: mujoco's default).

    Each call starts from the same initial states, or with ``carry = (qpos_idx, qvel_idx)`` (where qpos and
    qvel sit in the state vector) from the previous call's last qpos and qvel, as the backend's steps do:
    the one-call rollout's trajectory, restarted at every policy step with a zero solver warm start (equal to
    it where no constraint is active, close to it elsewhere)."""
    import mujoco
    import numpy as np

    n, nv = init.shape[0], models[0].nv
    runner = _raw_runner(len(datas))
    out = np.empty((n, substeps, init.shape[1]))
    sensordata = np.empty((n, substeps, models[0].nsensordata))
    warm = np.zeros((n, nv))
    start = init.copy() if carry else init
    chunks = [np.ascontiguousarray(ctrl[:, k:k + substeps]) for k in range(0, ctrl.shape[1], substeps)]
    for c in chunks:
        runner.rollout(models, datas, start, c, control_spec=mujoco.mjtState.mjSTATE_CTRL.value, skip_checks=True,
                       nstep=substeps, initial_warmstart=warm, state=out, sensordata=sensordata,
                       chunk_size=chunk_size)
        if carry:
            for idx in carry:
                start[:, idx] = out[:, -1, idx]
    return out


@functools.lru_cache(maxsize=None)
def _raw_runner(threads: int):
    from mujoco import rollout

    return rollout.Rollout(nthread=threads if threads > 1 else 0)


def _per_step_ms(env, states, actions, steps: int, repeats: int, physics_step=None) -> float:
    """Milliseconds per policy step of :func:`step_scan` (median of ``repeats`` calls after a warm-up), with
    ``physics_step`` patched in for the env's physics while it is traced and timed."""
    import jax

    phys = env._cpu
    saved = phys.step
    phys.step = physics_step or saved
    try:
        run = step_scan(env)
        jax.block_until_ready(run(states, actions))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run(states, actions))
            times.append(time.perf_counter() - t0)
    finally:
        phys.step = saved
    return statistics.median(times) / steps * 1e3


def profile_native_step(env, batch: int, steps: int, repeats: int) -> dict[str, float]:
    """Milliseconds per policy step of ``batch`` envs through the native step: the whole step, the JAX side
    (the physics replaced by :func:`stand_in_physics`) and the difference, the native call with its
    physics (ValueError for an env on the callback path)."""
    if not env.native_step:
        raise ValueError("profile_native_step times the native step; this env steps through the callback")
    states, actions = bench_inputs(env, batch, steps)
    total = _per_step_ms(env, states, actions, steps, repeats)
    jax_ms = _per_step_ms(env, states, actions, steps, repeats, stand_in_physics(env))
    return {"total": total, "jax_side": jax_ms, "native_call": max(total - jax_ms, 0.0)}


def profile_cpu_step(env, batch: int, steps: int, repeats: int) -> dict[str, float]:
    """Milliseconds per policy step of ``batch`` envs on the CPU backend's callback path, split into its
    pieces (see the module docstring). Each piece is a median over ``repeats`` timed calls of a jitted
    ``steps``-step scan; the host pieces are timed inside the real step's calls by wrapping the physics
    object's methods (ValueError for an env on the native step, which has no such pieces)."""
    import jax
    import numpy as np

    phys = env._cpu
    if env.native_step:
        raise ValueError("profile_cpu_step splits the callback step; build the env with native=False")
    nq, nv = env.mj_model.nq, env.mj_model.nv
    states, actions = bench_inputs(env, batch, steps)

    def per_step_ms(physics_step) -> float:
        return _per_step_ms(env, states, actions, steps, repeats, physics_step)

    def no_op_host(packed):
        lead = packed.shape[:-1]
        return (np.zeros(lead + (nq,), np.float32), np.zeros(lead + (nq,), np.float32),
                np.zeros(lead + (nv,), np.float32), np.zeros(lead, bool))

    real_host = phys._host_step
    phys._host_step = no_op_host
    try:
        callback_ms = per_step_ms(phys.step)
    finally:
        phys._host_step = real_host
    jax_ms = per_step_ms(stand_in_physics(env))

    spent = {"host": [], "sync": [], "rollout": []}

    def timed(name, fn):
        return time_calls(fn, spent[name].append)

    real_sync, real_rollout = phys._sync_worlds, phys._rollout
    seen = []

    def host_seen(packed):
        seen[:] = [np.array(packed)]
        return real_host(packed)

    phys._host_step, phys._sync_worlds = timed("host", host_seen), timed("sync", real_sync)
    phys._rollout = type("TimedRollout", (), {"rollout": staticmethod(timed("rollout", real_rollout.rollout))})()
    try:
        total_ms = per_step_ms(phys.step)
    finally:
        phys._host_step, phys._sync_worlds, phys._rollout = real_host, real_sync, real_rollout
    calls = repeats * steps  # the timed calls are the last ones
    host, sync, roll = (statistics.median(spent[k][-calls:]) * 1e3 for k in ("host", "sync", "rollout"))
    # The packing measured directly: the host step on the last input, called from Python with a no-op
    # rollout, so neither the callback nor the rollout's threads (their writes evict what the host step
    # reads next) are in it. The subtraction above keeps both.
    phys._rollout = type("NoRollout", (), {"rollout": staticmethod(lambda *a, **k: None)})()
    direct = []
    try:
        for _ in range(max(repeats * steps, 20)):
            t0 = time.perf_counter()
            real_host(seen[0])
            direct.append(time.perf_counter() - t0)
    finally:
        phys._rollout = real_rollout
    return {"total": total_ms, "jax_side": jax_ms, "callback_entry_exit": max(callback_ms - jax_ms, 0.0),
            "world_sync": sync, "state_packing": max(host - sync - roll, 0.0), "rollout": roll,
            "host_total": host, "state_packing_direct": statistics.median(direct) * 1e3}


if __name__ == "__main__":
    main()
