"""door_mjx: scene, worlds, env API, fidelity of the fast timestep, the latch, and scripted openings.

Compiled functions are built once per module (fixtures of module scope) and shared between tests; tasks are
batched as data, so one compile covers all six.
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from door_mjx import scene, scripted, tasks, worlds
from door_mjx.env import ACTION_DIM, OBS_DIM, DoorEnv, EnvConfig, RewardWeights

ALL_TASKS = jnp.arange(6)


@pytest.fixture(scope="module")
def env():
    """The MJX-JAX backend: the scene's definition (the MuJoCo C backend is compared against it below)."""
    return DoorEnv(EnvConfig(backend="mjx"))


@pytest.fixture(scope="module")
def batched(env):
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, 0, 0)))
    step = jax.jit(jax.vmap(env.step))
    return reset, step


@pytest.fixture(scope="module")
def scripted_runs(env):
    """Scripted episodes on one eval world of each task, pressing the lever (first half) or not (second).
    One world per task: every MJX episode costs seconds on CPU, and the scripted opener's every-world check
    is `experiments.probes.scripted_open --worlds 100` (docs/ENV.md)."""
    n = 1
    m = 6 * n  # episodes per half
    task_ids = jnp.tile(jnp.repeat(ALL_TASKS, n), 2)
    idx = worlds.eval_world_index(jnp.tile(jnp.arange(n), 12))
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(7), m), (2, 1))
    press = jnp.arange(2 * m) < m
    run = jax.jit(jax.vmap(lambda k, t, i, p: scripted.scripted_episode(env, k, t, i, p)))
    state, trace = run(keys, task_ids, idx, press)
    half = lambda tree, sl: jax.tree.map(lambda x: x[sl], tree)  # noqa: E731
    out = {True: half((state, trace), slice(0, m)), False: half((state, trace), slice(m, 2 * m))}
    return np.asarray(task_ids[:m]), np.asarray(keys[:m]), np.asarray(idx[:m]), out


def test_contact_slots_small(env):
    slots = scene.contact_slots(env.base_model)
    assert 0 < slots <= 20, slots
    # every geom is excluded from default collision: only explicit pairs can touch
    assert np.all(env.mj_model.geom_contype == 0) and np.all(env.mj_model.geom_conaffinity == 0)


@pytest.mark.slow
def test_shapes_dtypes_and_all_tasks_step(env, batched):
    reset, step = batched
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    s = reset(keys, ALL_TASKS, jnp.arange(6))
    assert s.obs.shape == (6, OBS_DIM) and s.obs.dtype == jnp.float32
    a = jnp.zeros((6, ACTION_DIM))
    s2 = step(s, a)
    assert s2.obs.shape == (6, OBS_DIM) and s2.reward.shape == (6,) and s2.reward.dtype == jnp.float32
    assert s2.done.dtype == jnp.float32 and s2.success.shape == (6,)
    assert set(s2.metrics) >= {"door_angle", "success", "nonfinite_resets", "lever_angle"}
    assert np.all(np.isfinite(np.asarray(s2.obs))) and np.all(np.isfinite(np.asarray(s2.reward)))
    np.testing.assert_array_equal(np.asarray(s2.world.task), np.arange(6))
    assert np.all(np.asarray(s2.steps) == 1)


@pytest.mark.slow
def test_determinism(env, batched):
    reset, step = batched
    keys = jax.random.split(jax.random.PRNGKey(1), 6)

    def run():
        s = reset(keys, ALL_TASKS, jnp.arange(6) + 10)
        out = []
        for i in range(3):
            # float32, not a weakly typed Python float: the step program the test above compiled (a weak
            # dtype is another signature, and an MJX step costs ~40 s to compile on CPU)
            s = step(s, jnp.full((6, ACTION_DIM), 0.3 * (i + 1), jnp.float32))
            out.append(np.asarray(s.obs))
        return np.stack(out)

    np.testing.assert_array_equal(run(), run())


def test_worlds_in_ranges_and_deterministic():
    r = worlds.WorldRanges()
    sample = jax.jit(lambda t, i: worlds.sample_worlds(t, i, 0))  # the task is data: one compile for six
    for task in range(6):
        w = sample(jnp.asarray(task), jnp.arange(3000))
        for name in ("door_height", "door_thickness", "door_stiffness", "door_damping", "lever_stiffness",
                     "lever_damping", "lever_range", "knob_friction", "knob_shift_z", "grip_radius",
                     "stem_length", "stem_radius"):
            lo, hi = getattr(r, name)
            v = np.asarray(getattr(w, name))
            assert v.min() >= lo and v.max() <= hi, (task, name)
        sy = np.asarray(w.knob_shift_y)
        if tasks.TASKS[task].handle == tasks.LEVER:
            assert np.all(sy == 0)
        else:
            assert sy.min() >= r.pull_shift_y[0] and sy.max() <= r.pull_shift_y[1] and sy.std() > 0.03
        assert np.all(np.asarray(w.task) == task)
    a, b = worlds.sample_world(3, 17, 5), worlds.sample_world(3, 17, 5)
    c = worlds.sample_world(3, 18, 5)
    assert float(a.door_height) == float(b.door_height) and float(a.door_height) != float(c.door_height)
    assert worlds.eval_world_index(0) >= 3000  # held-out pool is disjoint from training indices


def test_world_fields_same_for_mjx_and_mujoco(env):
    """The MJX model and a MuJoCo C model written from the same world agree field by field."""
    w = worlds.sample_world(4, 3, 0)
    mx = env.model_for(w)
    m = scene.apply_world_mujoco(env.mj_model.__copy__(), jax.tree.map(np.asarray, w), env.ids,
                                 env.config.physics)
    for name in scene.world_fields(w, env.ids, env.config.physics):
        np.testing.assert_allclose(np.asarray(getattr(mx, name)), getattr(m, name), rtol=1e-6, atol=1e-7)


@pytest.mark.slow
def test_random_actions_stay_finite(cpu_env):
    """256 envs x 400 policy steps of random actions (with auto-reset through three episodes) on the MuJoCo
    C backend, which CPU training runs; the MJX scene's own check is the next test."""
    env, b, chunks = cpu_env, 256, 4
    task_ids = jnp.arange(b) % 6

    @jax.jit
    def chunk(s, key):
        def body(s, k):
            a = jax.random.uniform(k, (b, ACTION_DIM), minval=-1.0, maxval=1.0)
            s, _ = jax.vmap(env.auto_reset_step)(s, a, task_ids)
            bad = ~jnp.isfinite(s.obs).all() | ~jnp.isfinite(s.reward).all()
            return s, (bad, s.metrics["nonfinite_resets"].sum())
        return jax.lax.scan(body, s, jax.random.split(key, 100))

    s = jax.jit(jax.vmap(env.reset, in_axes=(0, 0)))(jax.random.split(jax.random.PRNGKey(2), b), task_ids)
    bad, resets = 0, 0.0
    for i in range(chunks):
        s, (bad_i, res_i) = chunk(s, jax.random.PRNGKey(100 + i))
        bad += int(np.asarray(bad_i).sum())
        resets += float(np.asarray(res_i).sum())
    assert bad == 0
    assert resets <= 0.001 * b * 100 * chunks, resets  # diverged physics is rare (and reset when it happens)
    assert np.all(np.isfinite(np.asarray(s.data.qpos)))


@pytest.mark.slow
def test_random_actions_stay_finite_on_mjx(env, batched):
    """The MJX scene under random actions: one env per task, 3 episodes of 128 steps, with the step program
    the tests above compiled (a scan of its own costs minutes to compile on CPU)."""
    reset, step = batched
    key = jax.random.PRNGKey(5)
    resets = 0.0
    for episode in range(3):
        key, k_reset = jax.random.split(key)
        s = reset(jax.random.split(k_reset, 6), ALL_TASKS, jnp.arange(6) + 20 * episode)
        for _ in range(128):
            key, k = jax.random.split(key)
            s = step(s, jax.random.uniform(k, (6, ACTION_DIM), minval=-1.0, maxval=1.0))
            assert np.all(np.isfinite(np.asarray(s.obs))) and np.all(np.isfinite(np.asarray(s.reward)))
            resets += float(np.asarray(s.metrics["nonfinite_resets"]).sum())
    assert resets <= 2, resets  # diverged physics is rare (and reset when it happens)
    assert np.all(np.isfinite(np.asarray(s.data.qpos)))


@pytest.mark.slow
def test_nonfinite_state_is_reset_and_counted(env, batched):
    reset, step = batched
    s = reset(jax.random.split(jax.random.PRNGKey(3), 6), ALL_TASKS, jnp.arange(6))
    qvel = s.data.qvel.at[2, 0].set(jnp.nan)
    s = s.replace(data=s.data.replace(qvel=qvel))
    s2 = step(s, jnp.zeros((6, ACTION_DIM)))
    counts = np.asarray(s2.metrics["nonfinite_resets"])
    assert counts[2] == 1 and counts.sum() == 1
    assert np.all(np.isfinite(np.asarray(s2.obs))) and np.all(np.isfinite(np.asarray(s2.reward)))
    assert np.all(np.isfinite(np.asarray(s2.data.qvel)))


@pytest.mark.slow
def test_scripted_opener_opens_every_task(scripted_runs):
    task_ids, _, _, out = scripted_runs
    success = np.asarray(out[True][0].success)
    for t in range(6):
        assert success[task_ids == t].min() == 1.0, (t, success)


@pytest.mark.slow
def test_latch_holds_lever_doors_shut(scripted_runs):
    """Pulling or pushing a lever door without turning the lever does not open it."""
    task_ids, _, _, out = scripted_runs
    state, trace = out[False]
    max_angle = np.abs(np.asarray(trace["door_angle"])).max(axis=1)
    lever = np.isin(task_ids, [2, 3, 4, 5])
    assert np.all(max_angle[lever] < 0.02), max_angle
    assert np.all(np.asarray(state.success)[lever] == 0)
    # the same hook motion opens the pull doors, which have no latch
    assert np.all(max_angle[~lever] >= 0.2)
    # the hook really worked the handle: it reached the pulling/pushing phase
    assert np.all(np.asarray(trace["phase"])[:, -1] == 3)


@pytest.mark.slow
def test_fidelity_fast_timestep_against_1ms(scripted_runs):
    """The scripted controls at 10 ms x 8 per policy step, replayed at 1 ms x 80: same outcome, close angles."""
    task_ids, keys, idx, out = scripted_runs
    state, trace = out[True]
    fine = DoorEnv(EnvConfig(physics=scene.PhysicsConfig(timestep=0.001, substeps=80), backend="mjx"))

    def replay(key, task, i, acts):
        def body(s, a):
            s = fine.step(s, a)
            return s, s.metrics["door_angle"]

        s, angle = jax.lax.scan(body, fine.reset(key, task, i), acts)
        return angle, s.success

    a_fine, s_fine = jax.jit(jax.vmap(replay))(keys, task_ids, idx, trace["action"])
    a_fast, a_fine = np.asarray(trace["door_angle"]), np.asarray(a_fine)
    np.testing.assert_array_equal(np.asarray(state.success), np.asarray(s_fine))
    assert np.all(np.asarray(s_fine) == 1.0)
    cross_fast = np.argmax(np.abs(a_fast) >= 0.2, axis=1)
    cross_fine = np.argmax(np.abs(a_fine) >= 0.2, axis=1)
    assert np.all(np.abs(cross_fast - cross_fine) <= 3), (cross_fast, cross_fine)
    diff = np.abs(a_fast - a_fine)
    assert np.median(diff) < 0.02 and diff.max() < 0.2, (np.median(diff), diff.max())


@pytest.mark.slow
def test_brax_env_api(cpu_env):
    """brax's training wrappers around our env (on the MuJoCo C backend: the API is the same for both, and
    compiling brax's wrappers around MJX-JAX took a minute here)."""
    from brax.envs.wrappers import training as brax_wrappers

    from door_mjx.brax_env import BraxDoorEnv

    env = cpu_env
    benv = brax_wrappers.wrap(BraxDoorEnv(task=2, env=env), episode_length=4, action_repeat=1)
    s = jax.jit(benv.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    step = jax.jit(benv.step)
    for _ in range(5):
        s = step(s, jnp.zeros((3, ACTION_DIM)))
    assert s.obs.shape == (3, OBS_DIM) and s.reward.shape == (3,)
    assert "success" in s.metrics and np.all(np.isfinite(np.asarray(s.obs)))
    with pytest.raises(ValueError):
        BraxDoorEnv(task=6, env=env)


def test_bad_config_and_task_ids():
    with pytest.raises(ValueError):
        EnvConfig(episode_length=0)
    with pytest.raises(ValueError):
        scene.PhysicsConfig(timestep=-0.01)
    with pytest.raises(ValueError):
        RewardWeights(log_eps=0.0)
    with pytest.raises(ValueError):
        worlds.WorldRanges(door_height=(2.5, 2.0))
    for bad in (-1, 6, 1.5, True):
        with pytest.raises(ValueError):
            tasks.check_task_id(bad)
    assert dataclasses.is_dataclass(EnvConfig())


def test_door_ranges_follow_table():
    assert [t.door_range for t in tasks.TASKS] == [(0.0, 1.57), (-1.57, 0.0), (0.0, 1.57), (-1.57, 0.0),
                                                   (-1.57, 0.0), (0.0, 1.57)]
    m, _ = scene.build_model()
    assert m.nu == 6 and np.all(m.actuator_gear[:, 0] == 2.0)
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "fingertip") >= 0
    assert isinstance(mjx.put_model(m), mjx.Model)


def test_brax_compat_shim_replicates():
    from door_mjx.brax_compat import ensure_brax_compat

    ensure_brax_compat()
    rep = jax.device_put_replicated({"a": jnp.arange(3.0)}, jax.local_devices()[:1])
    assert rep["a"].shape == (1, 3) and float(rep["a"][0, 2]) == 2.0


@pytest.fixture(scope="module")
def cpu_env():
    return DoorEnv(EnvConfig(backend="mujoco"))


@pytest.mark.slow
def test_backend_parity_contact_free(env, batched, cpu_env):
    """Hook moving in free space, away from the door: the same trajectory on MJX and MuJoCo C."""
    reset, step = batched
    c_reset, c_step = jax.jit(jax.vmap(cpu_env.reset, in_axes=(0, 0, 0))), jax.jit(jax.vmap(cpu_env.step))
    keys = jax.random.split(jax.random.PRNGKey(5), 6)
    s_m, s_c = reset(keys, ALL_TASKS, jnp.arange(6)), c_reset(keys, ALL_TASKS, jnp.arange(6))
    rng = np.random.default_rng(1)
    for _ in range(8):
        a = rng.uniform(-1, 1, (6, ACTION_DIM)).astype(np.float32)
        a[:, 0] = np.abs(a[:, 0])  # +x: away from the door, so nothing touches
        s_m, s_c = step(s_m, jnp.asarray(a)), c_step(s_c, jnp.asarray(a))
        np.testing.assert_allclose(np.asarray(s_c.data.qpos), np.asarray(s_m.data.qpos), atol=2e-3)
        np.testing.assert_allclose(np.asarray(s_c.reward), np.asarray(s_m.reward), rtol=1e-3, atol=1e-2)
    np.testing.assert_allclose(np.asarray(s_c.obs), np.asarray(s_m.obs), atol=5e-3)


@pytest.mark.slow
def test_backend_parity_scripted_contact_rich(scripted_runs, cpu_env):
    """The scripted opener (hooking, pressing, pulling, pushing) has the same outcome on both backends."""
    task_ids, keys, idx, out = scripted_runs
    run = jax.jit(jax.vmap(lambda k, t, i, p: scripted.scripted_episode(cpu_env, k, t, i, p)))
    for press in (True, False):
        state_m, trace_m = out[press]
        state_c, trace_c = run(keys, task_ids, idx, jnp.full(task_ids.shape, press))
        np.testing.assert_array_equal(np.asarray(state_c.success), np.asarray(state_m.success))
        a_c, a_m = np.asarray(trace_c["door_angle"]), np.asarray(trace_m["door_angle"])
        assert np.median(np.abs(a_c - a_m)) < 0.02, np.median(np.abs(a_c - a_m))


def test_mjx_import_drops_only_the_missing_warp_notices():
    import subprocess
    import sys

    from door_mjx.mjx_import import passed_on

    printed = ("Failed to import warp: No module named 'warp'\n"
               "Failed to import mujoco_warp: No module named 'warp'\n"
               "Failed to import warp: CUDA driver too old\n"
               "some real warning\n")
    assert passed_on(printed) == ["Failed to import warp: CUDA driver too old", "some real warning"]
    out = subprocess.run([sys.executable, "-c", "import door_mjx.env, door_mjx.brax_env; print('ok')"],
                         capture_output=True, text=True, check=True)
    assert out.stdout == "ok\n" and "Failed to import" not in out.stderr


def test_render_frames_show_the_door_move():
    """Frames are images of the scene (not blank) and change when only the door angle changes."""
    from experiments.render import render_frames

    env = DoorEnv(EnvConfig())
    state = env.reset(jax.random.PRNGKey(0), 0, worlds.eval_world_index(jnp.asarray(0)))
    world = jax.device_get(state.world)
    q0 = np.asarray(state.data.qpos, np.float64)
    q1 = q0.copy()
    q1[env.ids.door_qpos] = 1.2
    frames = render_frames(env.config.physics, world, np.stack([q0, q0, q1]), 96, 72, captions=["", "closed", ""])
    assert frames.shape == (3, 72, 96, 3) and frames.dtype == np.uint8
    assert all(f.std() > 10 for f in frames)
    caption = np.abs(frames[1].astype(int) - frames[0]).mean()
    door = np.abs(frames[2].astype(int) - frames[0]).mean()
    assert 0 < caption < door and door > 5
    assert np.abs(frames[1, 20:].astype(int) - frames[0, 20:]).max() == 0  # the caption only touches the top


@pytest.mark.slow
def test_pressing_a_lever_turns_it_by_minus_hinge_side(scripted_runs):
    """The sign hnppo_jax.evaluate's lever_pressed / latch_cleared rely on: the scripted opener, which only
    presses the grip down, opens every lever door with -hinge_side * lever angle past the latch angle."""
    task_ids, _, _, out = scripted_runs
    state, trace = out[True]
    lever_angle = np.asarray(trace["lever_angle"])
    side = np.asarray(state.world.hinge_side, np.float64)
    for i in np.flatnonzero(np.isin(task_ids, [2, 3, 4, 5])):
        opened = int(np.argmax(np.abs(np.asarray(trace["door_angle"])[i]) >= 0.2))
        assert -side[i] * lever_angle[i, opened] > EnvConfig().physics.latch_clear_angle, (task_ids[i], side[i])
