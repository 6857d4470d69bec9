"""The lookahead output regularizer, and a tiny two-task continual-learning check of HN-PPO's update."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, make_update_step, start_task
from hnppo_jax.hypernet import HypernetSpec, hypernet_apply, hypernet_init, record_targets
from hnppo_jax.networks import NetworkSpec, actor_apply
from hnppo_jax.regularizer import output_regularizer

SPEC = HypernetSpec(target=NetworkSpec(obs_dim=2, action_dim=1, hidden=(2,)), generated_critic=True,
                    embedding_dim=3, hidden=(5,))
MAX_TASKS = 4


@pytest.fixture(scope="module")
def setup():
    theta = hypernet_init(jax.random.PRNGKey(0), SPEC)
    embeddings = jax.random.normal(jax.random.PRNGKey(1), (MAX_TASKS, SPEC.embedding_dim))
    reg = jax.jit(output_regularizer, static_argnames="spec")
    return theta, embeddings, reg


def _perturb(tree, key, scale):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    keys = jax.random.split(key, len(leaves))
    return treedef.unflatten([x + scale * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)])


def _zeros(tree):
    return jax.tree_util.tree_map(jnp.zeros_like, tree)


def test_zero_at_targets_and_positive_away(setup):
    theta, embeddings, reg = setup
    task_id = jnp.int32(2)
    targets, mask = record_targets(theta, embeddings, task_id, SPEC)
    assert float(reg(theta, _zeros(theta), embeddings, targets, mask, task_id, 0.5, spec=SPEC)) == 0.0
    moved = _perturb(theta, jax.random.PRNGKey(2), 0.1)
    assert float(reg(moved, _zeros(theta), embeddings, targets, mask, task_id, 0.5, spec=SPEC)) > 1e-4
    # the delta enters as theta + delta: moving theta by d or delta by d is the same
    d = jax.tree_util.tree_map(lambda a, b: a - b, moved, theta)
    np.testing.assert_allclose(reg(theta, d, embeddings, targets, mask, task_id, 0.5, spec=SPEC),
                               reg(moved, _zeros(theta), embeddings, targets, mask, task_id, 0.5, spec=SPEC),
                               rtol=1e-5)


def test_value_matches_hand_formula_and_excludes_current_task(setup):
    theta, embeddings, reg = setup
    task_id = jnp.int32(2)
    targets, mask = record_targets(theta, embeddings, task_id, SPEC)
    targets = targets + 0.3 * jax.random.normal(jax.random.PRNGKey(3), targets.shape)
    beta = 0.7
    outs = np.stack([np.asarray(hypernet_apply(theta, embeddings[t], SPEC)) for t in range(2)])
    expected = beta * np.sum((np.asarray(targets[:2]) - outs) ** 2) / 2.0  # (1/T) sum_{t<T} ||.||^2
    got = reg(theta, _zeros(theta), embeddings, targets, mask, task_id, beta, spec=SPEC)
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # slots t >= T never contribute, even if the mask claims them
    all_true = jnp.ones((MAX_TASKS,), bool)
    np.testing.assert_allclose(reg(theta, _zeros(theta), embeddings, targets, all_true, task_id, beta, spec=SPEC),
                               expected, rtol=1e-5)


def test_zero_when_no_earlier_task(setup):
    theta, embeddings, reg = setup
    garbage = jax.random.normal(jax.random.PRNGKey(4), (MAX_TASKS, SPEC.n_outputs))
    all_true = jnp.ones((MAX_TASKS,), bool)
    value = reg(theta, _zeros(theta), embeddings, garbage, all_true, jnp.int32(0), 1.0, spec=SPEC)
    assert float(value) == 0.0
    g = jax.jit(jax.grad(output_regularizer), static_argnums=7)(
        theta, _zeros(theta), embeddings, garbage, all_true, jnp.int32(0), 1.0, SPEC)
    assert all(np.all(np.isfinite(x)) and float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree_util.tree_leaves(g))


def test_gradient_is_wrt_theta_only(setup):
    theta, embeddings, _ = setup
    task_id = jnp.int32(3)
    targets, mask = record_targets(_perturb(theta, jax.random.PRNGKey(5), 0.1), embeddings, task_id, SPEC)
    delta = _perturb(_zeros(theta), jax.random.PRNGKey(6), 0.01)
    g_emb, g_delta, g_targets = jax.grad(output_regularizer, argnums=(2, 1, 3))(
        theta, delta, embeddings, targets, mask, task_id, 1.0, SPEC)
    assert float(jnp.max(jnp.abs(g_emb))) == 0.0  # earlier embeddings are never moved by the regularizer
    assert float(jnp.max(jnp.abs(g_targets))) == 0.0
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree_util.tree_leaves(g_delta))
    g_theta = jax.grad(output_regularizer)(theta, delta, embeddings, targets, mask, task_id, 1.0, SPEC)
    assert max(float(jnp.max(jnp.abs(x))) for x in jax.tree_util.tree_leaves(g_theta)) > 0.0


def test_gradient_matches_finite_differences_float64(setup):
    theta32, embeddings32, _ = setup
    with jax.enable_x64(True):
        to64 = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x, np.float64)), t)
        theta, embeddings = to64(theta32), to64(embeddings32)
        task_id = jnp.int32(2)
        targets, mask = record_targets(_perturb(theta, jax.random.PRNGKey(7), 0.2), embeddings, task_id, SPEC)
        delta = _perturb(_zeros(theta), jax.random.PRNGKey(8), 0.05)
        f = jax.jit(lambda th: output_regularizer(th, delta, embeddings, targets, mask, task_id, 0.3, SPEC))
        grad = jax.jit(jax.grad(f))(theta)
        assert jax.tree_util.tree_leaves(grad)[0].dtype == jnp.float64
        for i in range(3):  # directional derivatives along random directions
            v = _perturb(_zeros(theta), jax.random.PRNGKey(10 + i), 1.0)
            eps = 1e-6
            plus = jax.tree_util.tree_map(lambda a, b: a + eps * b, theta, v)
            minus = jax.tree_util.tree_map(lambda a, b: a - eps * b, theta, v)
            fd = (f(plus) - f(minus)) / (2 * eps)
            analytic = sum(float(jnp.vdot(g, d)) for g, d in zip(jax.tree_util.tree_leaves(grad),
                                                                   jax.tree_util.tree_leaves(v)))
            np.testing.assert_allclose(analytic, float(fd), rtol=1e-6)
    assert jnp.ones(1).dtype == jnp.float32  # x64 did not leak out of the context


# ------------------------------------------------------------------ two-task synthetic continual learning

TWO_TASK_STEPS = 200
XS = jnp.linspace(-1.0, 1.0, 16)[:, None] * jnp.array([1.0, -0.5])
YS = (jnp.sin(2.0 * XS[:, :1]), jnp.cos(3.0 * XS[:, :1]))


def _regression_loss(actor, critic, batch):
    x, y = batch
    mse = jnp.mean((actor_apply(actor, x)[0] - y) ** 2)
    return mse, {"mse": mse}


def _run_two_tasks(beta):
    cfg = HNPPOConfig(network=NetworkSpec(obs_dim=2, action_dim=1, hidden=(3,)), hypernet_hidden=(32,),
                      embedding_dim=4, max_tasks=2, lr=1e-2, max_grad_norm=10.0, beta=beta)
    step = make_update_step(cfg, _regression_loss)

    @jax.jit
    def train(state, batch):
        def body(s, _):
            s, m = step(s, batch)
            return s, m["mse"]
        return jax.lax.scan(body, state, None, length=TWO_TASK_STEPS)

    begin = jax.jit(lambda s, t, k: start_task(s, t, k, cfg))
    state = begin(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1))
    state, mse0 = train(state, (XS, YS[0]))
    state = begin(state, 1, jax.random.PRNGKey(2))
    recorded = state.targets[0]
    np.testing.assert_allclose(recorded, hypernet_apply(state.theta, state.embeddings[0], cfg.hypernet_spec),
                               rtol=1e-5, atol=1e-6)
    emb0 = state.embeddings[0]
    state, mse1 = train(state, (XS, YS[1]))
    np.testing.assert_array_equal(state.embeddings[0], emb0)  # task 0's embedding is frozen during task 1
    drift = float(jnp.sum((hypernet_apply(state.theta, state.embeddings[0], cfg.hypernet_spec) - recorded) ** 2))
    return np.asarray(mse0), np.asarray(mse1), drift


def test_two_task_regularizer_prevents_forgetting():
    mse0_reg, mse1_reg, drift_reg = _run_two_tasks(beta=0.05)
    mse0_free, mse1_free, drift_free = _run_two_tasks(beta=0.0)
    for mse in (mse0_reg, mse1_reg, mse1_free):  # both tasks are learned in both runs
        assert mse[-1] < 0.1 * mse[0]
    assert drift_free > 0.05  # without the regularizer task 0's generated weights move away
    assert drift_reg < 1e-3 * drift_free, (drift_reg, drift_free)
