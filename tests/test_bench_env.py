"""experiments.bench.env's pieces: the CPU backend's limits and its per-step profile, on a tiny batch."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from door_mjx.env import ACTION_DIM, DoorEnv, EnvConfig
from experiments.bench import env as bench_env
from hnppo_jax.timing import machine_info


def test_profile_splits_a_step_and_leaves_the_physics_as_it_was():
    env = DoorEnv(EnvConfig(backend="mujoco", threads=1), native=False)
    step = jax.jit(jax.vmap(env.step))
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(2), 3), jnp.arange(3), jnp.arange(3))
    a = jnp.full((3, ACTION_DIM), 0.2, jnp.float32)
    before = np.asarray(step(s, a).obs)
    host, sync, rollout = env._cpu._host_step, env._cpu._sync_worlds, env._cpu._rollout

    prof = bench_env.profile_cpu_step(env, batch=3, steps=2, repeats=1)
    assert set(prof) == {"total", "jax_side", "callback_entry_exit", "world_sync", "state_packing", "rollout",
                         "host_total", "state_packing_direct"}
    assert all(math.isfinite(v) and v >= 0 for v in prof.values())
    assert prof["rollout"] > 0 and prof["total"] > 0
    assert prof["world_sync"] + prof["rollout"] <= prof["host_total"]
    assert prof["state_packing_direct"] > 0  # the host step without its rollout, timed directly
    # the wrappers are gone: the same methods, and a new program steps to the same numbers
    assert (env._cpu._host_step, env._cpu._sync_worlds, env._cpu._rollout) == (host, sync, rollout)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(env.step))(s, a).obs), before)


def test_cpu_limits_measure_the_backend_and_raw_mujoco_on_the_same_batch():
    native = DoorEnv(EnvConfig(backend="mujoco", threads=1), native=True)
    env = DoorEnv(EnvConfig(backend="mujoco", threads=1), native=False)
    lim = bench_env.cpu_limits(env, batch=2, steps=2, repeats=1, native_env=native)
    assert set(lim) == {"cpu_backend", "cpu_backend_compile_s", "raw", "raw_per_step_calls",
                        "raw_per_step_calls_default_chunk", "raw_carried_calls", "native_backend"}
    assert lim["native_backend"] > 0
    # the native step's profile: the whole step, its JAX side and the call; the callback's profile refuses it
    prof = bench_env.profile_native_step(native, batch=2, steps=2, repeats=1)
    assert set(prof) == {"total", "jax_side", "native_call"} and prof["total"] > 0
    assert prof["native_call"] == max(prof["total"] - prof["jax_side"], 0.0)
    for fn, other in ((bench_env.profile_cpu_step, native), (bench_env.profile_native_step, env)):
        with pytest.raises(ValueError, match="native"):
            fn(other, batch=2, steps=2, repeats=1)
    assert all(lim[k] > 0 for k in ("cpu_backend", "raw", "raw_per_step_calls", "raw_per_step_calls_default_chunk",
                                    "raw_carried_calls"))
    off = bench_env.cpu_limits(env, batch=2, steps=2, repeats=1, per_step_calls=False)
    assert all(off[k] is None for k in ("raw_per_step_calls", "raw_per_step_calls_default_chunk", "raw_carried_calls",
                                        "native_backend"))


def test_carried_raw_calls_follow_the_one_call_trajectory_and_plain_ones_restart():
    """raw_per_step_calls with ``carry`` starts each policy step where the last one ended (the backend's
    trajectory, a zero warm start at each step); without it every call starts from the initial states."""
    import mujoco
    from mujoco import rollout

    env = DoorEnv(EnvConfig(backend="mujoco", threads=1))
    backend, sub, n, steps = env._cpu, env.config.physics.substeps, 2, 3
    models = [env.mj_model] * n
    datas = [mujoco.MjData(env.mj_model)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.zeros((n, mujoco.mj_stateSize(env.mj_model, spec)))
    for i in range(n):
        mujoco.mj_getState(env.mj_model, datas[0], init[i], spec)
    acts = np.random.default_rng(0).uniform(-1, 1, (n, steps, env.mj_model.nu))
    ctrl = np.repeat(acts, sub, axis=1)
    one_call, _ = rollout.rollout(models, datas, init, ctrl)
    idx = (backend._qpos_idx, backend._qvel_idx)
    init_before = init.copy()
    carried = bench_env.raw_per_step_calls(models, datas, init, ctrl, sub, carry=idx)  # its own array
    plain = bench_env.raw_per_step_calls(models, datas, init, ctrl, sub)
    np.testing.assert_array_equal(init, init_before)  # the carry works on a copy
    qvel = backend._qvel_idx
    gap_carried = np.abs(carried[:, -1, qvel] - one_call[:, -1, qvel]).max()
    gap_plain = np.abs(plain[:, -1, qvel] - one_call[:, -1, qvel]).max()
    assert gap_carried < 1e-3 * max(1.0, np.abs(one_call[:, -1, qvel]).max()) < gap_plain


def test_rollout_step_profile_times_every_piece_with_and_without_the_physics(capsys):
    import pytest

    from experiments.bench import rollout_step

    out = rollout_step.main(["--batch", "3", "--steps", "2", "--repeats", "1", "--threads", "1"])
    ms = out["ms_per_step"]
    assert set(ms) == {*rollout_step.PIECES, *(f"jax_{k}" for k in rollout_step.PIECES)}
    assert all(math.isfinite(v) and v > 0 for v in ms.values())
    assert out["rollout_over_env_step"] == round(ms["rollout"] / ms["env_step"], 3)
    # Episodes as long as a call: the carried pieces meet a new world in every slot at every call, as the
    # trainer's rollouts do; the env's plain step never resets.
    assert out["worlds_written_per_call"] == {"env_step": 0, "auto_reset": 3, "rollout": 3}
    # The carried pieces' calls meet new worlds and sync them; the native step (the default where it builds)
    # checks the worlds in C and calls the Python sync only for a changed one, so its plain step never does.
    sync = out["world_sync_ms_per_step"]
    assert set(sync) == set(rollout_step.PIECES) and all(math.isfinite(v) and v >= 0 for v in sync.values())
    assert sync["auto_reset"] > 0 and sync["rollout"] > 0
    assert (sync["env_step"] == 0.0) == out["native_step"]
    assert json_last_line(capsys.readouterr().out) == out
    assert out["machine"] == json.loads(json.dumps(machine_info()))  # the figure names its machine
    with pytest.raises(SystemExit):
        rollout_step.main(["--steps", "0"])
    assert "--steps must be positive" in capsys.readouterr().err


def json_last_line(text):
    import json

    return json.loads(text.strip().splitlines()[-1])


def test_world_writes_bench_times_both_ways_on_identical_models(capsys):
    import pytest

    from experiments.bench import world_writes

    out = world_writes.main(["--batch", "6", "--rollout-steps", "3", "--repeats", "1"])
    assert out["identical"] is True and set(out["ms_per_world"]) == {"per_world", "batch"}
    assert all(v > 0 for v in out["ms_per_world"].values())
    assert out["ms_per_policy_step"]["batch"] == pytest.approx(out["ms_per_world"]["batch"] * 6 / 3, rel=1e-3)
    assert json_last_line(capsys.readouterr().out) == out
    assert out["machine"]["cores"] == os.cpu_count() and "jax" in out["machine"]["versions"]
    with pytest.raises(SystemExit):
        world_writes.main(["--batch", "0"])
    assert "--batch must be positive" in capsys.readouterr().err
