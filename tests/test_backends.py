"""The MuJoCo C backend (door_mjx.cpu_backend) and the closed-form kinematics both backends share.

Parity with MJX (a contact-free segment, and contact-rich scripted episodes of every task) lives in
test_env.py, where the MJX programs are already compiled.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from door_mjx import kinematics, scene, worlds
from door_mjx.env import ACTION_DIM, CpuPhysics, DoorEnv, EnvConfig

ALL_TASKS = jnp.arange(6)


@pytest.fixture(scope="module")
def cenv():
    """The native step: the tests below hold for it and for the callback (their numbers are one)."""
    return DoorEnv(EnvConfig(backend="mujoco"), native=True)


@pytest.fixture(scope="module")
def cbatched(cenv):
    return jax.jit(jax.vmap(cenv.reset, in_axes=(0, 0, 0))), jax.jit(jax.vmap(cenv.step))


@pytest.fixture(scope="module")
def callback_env():
    """The callback path (jax.pure_callback into mujoco.rollout), for the tests of its host side."""
    env = DoorEnv(EnvConfig(backend="mujoco"), native=False)
    return env, jax.jit(jax.vmap(env.reset, in_axes=(0, 0, 0))), jax.jit(jax.vmap(env.step))


def test_the_native_step_gives_the_callbacks_numbers(cenv, callback_env):
    """The native FFI step and the callback step give the same numbers bit for bit, over an episode's end
    and its reset onto new worlds, with random actions beyond the action box, an env started from a NaN
    velocity and one from a huge one (MuJoCo resets both; each counts one nonfinite reset)."""
    assert cenv.native_step and not callback_env[0].native_step
    n = 8
    out = {}
    for name, env in (("native", cenv), ("callback", callback_env[0])):
        reset = jax.jit(jax.vmap(env.reset))
        step = jax.jit(jax.vmap(lambda s, a: env.auto_reset_step(s, a, 0)[0]))
        s = reset(jax.random.split(jax.random.PRNGKey(0), n), jnp.arange(n) % 6, jnp.arange(n))
        s = s.replace(data=s.data.replace(qvel=s.data.qvel.at[4, 1].set(jnp.nan).at[6, 2].set(1e9)))
        key, rows = jax.random.PRNGKey(1), []
        for _ in range(env.config.episode_length + 4):
            key, sub = jax.random.split(key)
            s = step(s, jax.random.uniform(sub, (n, ACTION_DIM), minval=-1.5, maxval=1.5))
            rows.append(np.concatenate([np.asarray(s.obs), np.asarray(s.reward)[:, None],
                                        np.asarray(s.metrics["nonfinite_resets"])[:, None]], 1))
        out[name] = np.stack(rows)
    np.testing.assert_array_equal(out["native"], out["callback"])
    assert out["native"][:, :, -1].sum(0).tolist() == [0, 0, 0, 0, 1, 0, 1, 0]
    assert np.all(np.isfinite(out["native"]))


def test_the_native_step_is_refused_with_its_reason_and_otherwise_falls_back(monkeypatch, tmp_path):
    """Without a compiler the native step cannot be built: asked for, it raises NativeBuildError naming
    the cause before anything is compiled; by default (native=None, where it builds) the env warns and
    takes the callback path."""
    from door_mjx import native

    monkeypatch.setenv("DOOR_MJX_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "compiler", lambda: None)
    monkeypatch.setattr(native, "load", native.load.__wrapped__)  # past the process's cached library
    with pytest.raises(native.NativeBuildError, match="no C[+][+] compiler found"):
        DoorEnv(EnvConfig(backend="mujoco"), native=True)
    with pytest.warns(UserWarning, match="stepping through the callback"):
        env = DoorEnv(EnvConfig(backend="mujoco"))
    assert not env.native_step and not any(tmp_path.iterdir())


def test_auto_backend_is_mujoco_on_cpu():
    assert jax.default_backend() != "cpu" or EnvConfig().resolved_backend() == "mujoco"
    assert not DoorEnv(EnvConfig(backend="mjx")).native_step  # MJX has no native step
    with pytest.raises(ValueError):
        EnvConfig(backend="warp")
    with pytest.raises(ValueError):
        EnvConfig(threads=-1)


def test_kinematics_match_mujoco(cenv):
    rng = np.random.default_rng(0)
    ids = cenv.ids
    for task in range(6):
        w = jax.tree.map(np.asarray, worlds.sample_world(task, 5, 0))
        m = scene.apply_world_mujoco(cenv.mj_model.__copy__(), w, ids, cenv.config.physics)
        d = mujoco.MjData(m)
        for _ in range(3):
            q = np.concatenate([rng.uniform(-0.3, 0.3, 5), rng.uniform(0, 3.1, 1), rng.uniform(-1, 1, 2)])
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            f = kinematics.frames(jnp.asarray(q, jnp.float32), w, ids, cenv.config.physics)
            np.testing.assert_allclose(f.fingertip, d.site_xpos[ids.fingertip_site], atol=2e-5)
            np.testing.assert_allclose(f.target, d.site_xpos[ids.target_site], atol=2e-5)
            np.testing.assert_allclose(f.handle_pos, d.xpos[ids.handle_body], atol=2e-5)
            np.testing.assert_allclose(f.hook_rot, d.xmat[ids.hook_body].reshape(3, 3), atol=2e-5)
            np.testing.assert_allclose(f.handle_rot, d.xmat[ids.handle_body].reshape(3, 3), atol=2e-5)


@pytest.mark.slow
def test_shapes_determinism_and_nested_vmap(cenv, cbatched):
    reset, step = cbatched
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    s = reset(keys, ALL_TASKS, jnp.arange(6))
    assert isinstance(s.data, CpuPhysics) and s.obs.shape == (6, 15)
    a = jnp.full((6, ACTION_DIM), -0.5, jnp.float32)
    s1, s2 = step(s, a), step(s, a)
    np.testing.assert_array_equal(np.asarray(s1.obs), np.asarray(s2.obs))
    assert np.all(np.isfinite(np.asarray(s1.reward)))
    # seeds x envs: a nested vmap flattens to one host call and gives the same numbers as the flat batch
    s_nested = jax.tree.map(lambda x: x.reshape(2, 3, *x.shape[1:]), s)
    n1 = jax.jit(jax.vmap(jax.vmap(cenv.step)))(s_nested, a.reshape(2, 3, ACTION_DIM))
    np.testing.assert_allclose(np.asarray(n1.obs).reshape(6, -1), np.asarray(s1.obs), atol=1e-6)


def test_worlds_change_at_reset_are_written(cenv, cbatched):
    """A slot's MjModel follows its env's world: resetting onto another task changes the dynamics."""
    reset, step = cbatched
    keys = jax.random.split(jax.random.PRNGKey(4), 6)
    a = jnp.zeros((6, ACTION_DIM))
    s_a = step(reset(keys, ALL_TASKS, jnp.arange(6)), a)
    s_b = step(reset(keys, (ALL_TASKS + 1) % 6, jnp.arange(6)), a)
    s_a2 = step(reset(keys, ALL_TASKS, jnp.arange(6)), a)
    np.testing.assert_array_equal(np.asarray(s_a.obs), np.asarray(s_a2.obs))
    assert not np.allclose(np.asarray(s_a.obs), np.asarray(s_b.obs))


def test_nonfinite_state_is_reset_and_counted_on_cpu_backend(cbatched):
    reset, step = cbatched
    s = reset(jax.random.split(jax.random.PRNGKey(3), 6), ALL_TASKS, jnp.arange(6))
    s = s.replace(data=s.data.replace(qvel=s.data.qvel.at[4, 1].set(jnp.nan)))
    s2 = step(s, jnp.zeros((6, ACTION_DIM)))
    counts = np.asarray(s2.metrics["nonfinite_resets"])
    assert counts[4] == 1 and counts.sum() == 1
    assert np.all(np.isfinite(np.asarray(s2.obs))) and np.all(np.isfinite(np.asarray(s2.data.qvel)))


@pytest.mark.slow
def test_auto_reset_reports_the_ended_episode(cenv):
    """At a time limit the new episode starts, but the step's metrics still describe the one that ended."""
    s = cenv.reset(jax.random.PRNGKey(0), 0, 0)
    s = s.replace(steps=jnp.asarray(cenv.config.episode_length - 1, jnp.int32), success=jnp.ones(()))
    new, final_obs = jax.jit(cenv.auto_reset_step, static_argnums=2)(s, jnp.zeros(ACTION_DIM), 0)
    assert float(new.done) == 1.0 and float(new.metrics["success"]) == 1.0
    assert float(new.success) == 0.0 and int(new.steps) == 0
    assert not np.allclose(np.asarray(final_obs), np.asarray(new.obs))


@pytest.mark.slow
def test_evaluate_scores_any_policy_on_the_same_worlds(cenv):
    """make_evaluate's ``policy`` argument: the default is our Gaussian mean; another policy (here: do
    nothing) is scored on the same held-out worlds, so one that ignores the params gives the same result
    for any params and a different one from the actor's."""
    from hnppo_jax.evaluate import gaussian_mean_policy, make_evaluate
    from hnppo_jax.networks import NetworkSpec, init_actor

    config = EnvConfig(backend="mujoco", episode_length=8)
    actor = init_actor(jax.random.PRNGKey(0), NetworkSpec())
    default = jax.jit(make_evaluate(config, 3, 0, cenv))(actor, 0)
    explicit = jax.jit(make_evaluate(config, 3, 0, cenv, policy=gaussian_mean_policy))(actor, 0)
    same = lambda x, y: all(jax.tree.leaves(jax.tree.map(lambda u, v: bool(jnp.all(u == v)), x, y)))  # noqa: E731
    assert same(default, explicit)
    still = jax.jit(make_evaluate(config, 3, 0, cenv, policy=lambda p, obs: jnp.zeros(obs.shape[:-1] + (ACTION_DIM,))))
    a, b = still(actor, 0), still(jax.tree_util.tree_map(lambda x: x + 1.0, actor), 0)
    assert same(a, b)
    assert float(a["distance"]) != float(default["distance"])  # the policy, not the params, acted


@pytest.mark.slow
def test_train_world_success_scores_training_worlds_from_its_key(cenv):
    """The transfer gate's measure: a still policy opens nothing on any task; the same key gives the same
    score; a bad world count is refused before anything is built."""
    from hnppo_jax.evaluate import make_train_world_success
    from hnppo_jax.networks import NetworkSpec, init_actor

    actor = init_actor(jax.random.PRNGKey(0), NetworkSpec())
    still = jax.jit(make_train_world_success(cenv, 4, policy=lambda p, obs: jnp.zeros(obs.shape[:-1] + (ACTION_DIM,))),
                    )
    for task in (0, 2, 4):
        assert float(still(actor, task, jax.random.PRNGKey(1))) == 0.0
    short = DoorEnv(EnvConfig(backend="mujoco", episode_length=4))
    score = jax.jit(make_train_world_success(short, 2))
    a, b = score(actor, 0, jax.random.PRNGKey(3)), score(actor, 0, jax.random.PRNGKey(3))
    assert float(a) == float(b) and 0.0 <= float(a) <= 1.0
    with pytest.raises(ValueError, match="n_worlds"):
        make_train_world_success(cenv, 0)


@pytest.mark.slow
def test_sharded_callers_keep_their_worlds_in_their_own_model_copies(monkeypatch):
    """Two devices' shards call the C backend in turn with different worlds in the same slots: with one
    model copy per device (``ways``) each world is written once, not at every step, and the steps give the
    numbers of a single caller."""
    from door_mjx import cpu_backend

    env = DoorEnv(EnvConfig(backend="mujoco"))
    env._cpu._ways = 2
    writes = []
    real = cpu_backend.scene_lib.apply_worlds_mujoco
    monkeypatch.setattr(cpu_backend.scene_lib, "apply_worlds_mujoco",
                        lambda models, *a: (writes.extend(models), real(models, *a))[1])
    reset, step = jax.jit(jax.vmap(env.reset, in_axes=(0, 0, 0))), jax.jit(jax.vmap(env.step))
    keys = jax.random.split(jax.random.PRNGKey(8), 3)
    shard_a = reset(keys, jnp.array([0, 2, 4]), jnp.arange(3))
    shard_b = reset(keys, jnp.array([1, 3, 5]), jnp.arange(3) + 7)
    act = jnp.full((3, ACTION_DIM), 0.3, jnp.float32)
    a1, b1 = step(shard_a, act), step(shard_b, act)
    a2, b2 = step(a1, act), step(b1, act)
    assert len(writes) == 6  # each shard's three worlds, once
    assert env._cpu.ways == 2
    single = DoorEnv(EnvConfig(backend="mujoco"))
    one_step = jax.jit(jax.vmap(single.step))
    np.testing.assert_array_equal(np.asarray(a2.obs), np.asarray(one_step(one_step(shard_a, act), act).obs))
    np.testing.assert_array_equal(np.asarray(b2.obs), np.asarray(one_step(one_step(shard_b, act), act).obs))


def test_a_world_crosses_the_callback_packed_and_comes_back_exact(callback_env):
    """The step packs each env's world, state and action into one float32 row: unpacked on the host, the
    world is the env's own, integer labels as integers, and a single-world slot is written once."""
    cenv, reset, step = callback_env
    s = reset(jax.random.split(jax.random.PRNGKey(3), 6), ALL_TASKS, jnp.arange(6))
    step(s, jnp.zeros((6, ACTION_DIM)))
    phys = cenv._cpu
    leaves = jax.tree_util.tree_leaves(s.world)
    for i in range(6):
        row = np.concatenate([np.ravel(np.asarray(x[i])).astype(np.float32) for x in leaves])
        back = jax.tree_util.tree_leaves(phys._unpack_world(row))
        for got, want in zip(back, leaves):
            assert got.dtype == np.asarray(want).dtype and got.shape == np.asarray(want[i]).shape
            np.testing.assert_array_equal(got, np.asarray(want[i]))
    assert phys._unpack_world(row).task == 5


def test_host_buffers_serve_each_batch_size_on_its_own(callback_env):
    """The rollout's host arrays are kept per batch size: a batch of 2 stepped between two batches of 6
    leaves the 6-batch's numbers as a fresh physics object gives them."""
    cenv, reset, step = callback_env
    a = jnp.full((6, ACTION_DIM), 0.4, jnp.float32)
    s6 = reset(jax.random.split(jax.random.PRNGKey(5), 6), ALL_TASKS, jnp.arange(6))
    s2 = reset(jax.random.split(jax.random.PRNGKey(6), 2), ALL_TASKS[:2], jnp.arange(2) + 50)
    first = step(s6, a)
    step(s2, a[:2])
    again = step(s6, a)
    np.testing.assert_array_equal(np.asarray(first.obs), np.asarray(again.obs))
    fresh = DoorEnv(EnvConfig(backend="mujoco"), native=False)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(fresh.step))(s6, a).obs), np.asarray(first.obs))
    assert {2, 6} <= set(cenv._cpu._bufs)


def test_worlds_written_as_one_batch_equal_each_written_alone(cenv):
    """The backend rewrites every slot whose episode ended in one batch (`scene.apply_worlds_mujoco`,
    and `_unpack_world` over many rows): each model gets the very numbers that writing its world alone
    gives, for every task's handle and sides."""
    ws = [jax.tree.map(np.asarray, worlds.sample_world(i % 6, 40 + i, 11)) for i in range(12)]
    alone = [scene.apply_world_mujoco(cenv.mj_model.__copy__(), w, cenv.ids, cenv.config.physics) for w in ws]
    phys = cenv._cpu
    rows = phys.pack_worlds(jax.tree.map(lambda *x: np.stack(x), *ws))
    # the rows are what the step packs for each env, one world each
    leaves = [jax.tree_util.tree_leaves(w) for w in ws]
    for row, ls in zip(rows, leaves):
        np.testing.assert_array_equal(row, np.concatenate([np.ravel(x).astype(np.float32) for x in ls]))
    batch = phys._unpack_world(rows)
    assert np.asarray(batch.task).shape == (12,) and np.asarray(batch.task).dtype == np.asarray(ws[0].task).dtype
    together = [cenv.mj_model.__copy__() for _ in ws]
    scene.apply_worlds_mujoco(together, batch, cenv.ids, cenv.config.physics)
    names = scene.world_fields(ws[0], cenv.ids, cenv.config.physics, np)
    for a, b in zip(alone, together):
        for name in names:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not all(np.array_equal(alone[0].geom_pos, m.geom_pos) for m in alone[1:])  # the worlds differ
