"""PyTorch-1.2 Adam, optax Adam, and the lookahead step."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from hnppo_jax.optim import lookahead_step, make_adam, torch_adam


def _params_and_grads(seed=0, n=3):
    rng = np.random.default_rng(seed)
    params = {"w": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32), "b": jnp.asarray(rng.normal(size=(3,)), jnp.float32)}
    grads = [{"w": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32),
              "b": jnp.asarray(rng.normal(size=(3,)), jnp.float32)} for _ in range(n)]
    return params, grads


def _numpy_torch12_adam(p, grads, lr, b1, b2, eps):
    """PyTorch 1.2 torch.optim.Adam.step, transcribed into NumPy (float64)."""
    p = np.array(p, np.float64)
    m = np.zeros_like(p)
    v = np.zeros_like(p)
    for step, g in enumerate(grads, start=1):
        g = np.asarray(g, np.float64)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        denom = np.sqrt(v) + eps
        step_size = lr * np.sqrt(1 - b2 ** step) / (1 - b1 ** step)
        p = p - step_size * m / denom
    return p


@pytest.mark.parametrize("scale", [1.0, 1e-6])  # 1e-6: gradients below eps, where the eps placement matters
def test_torch_adam_matches_pytorch12_formula(scale):
    rng = np.random.default_rng(1)
    p0 = rng.normal(size=(10,))
    grads = [scale * rng.normal(size=(10,)) for _ in range(6)]
    lr, b1, b2, eps = 0.005, 0.9, 0.999, 1e-5
    opt = torch_adam(lr, b1, b2, eps)
    params = jnp.asarray(p0, jnp.float32)
    state = opt.init(params)
    update = jax.jit(opt.update)
    total = np.zeros(10)  # sum the steps in float64: p0 + tiny steps would lose them to float32 rounding
    for g in grads:
        u, state = update(jnp.asarray(g, jnp.float32), state, params)
        total += np.asarray(u, np.float64)
    expected = _numpy_torch12_adam(p0, grads, lr, b1, b2, eps)
    np.testing.assert_allclose(total, expected - p0, rtol=1e-4, atol=1e-12)
    assert int(state.count) == len(grads)


@pytest.mark.parametrize("flavor", ["torch", "optax"])
def test_lookahead_equals_update_and_keeps_state(flavor):
    opt = make_adam(0.01, eps=1e-5, flavor=flavor)
    params, grads = _params_and_grads(n=3)
    state = opt.init(params)
    for g in grads[:2]:  # advance a bit so the moments are non-trivial
        u, state = opt.update(g, state, params)
        params = optax.apply_updates(params, u)
    before = jax.tree_util.tree_map(np.array, state)
    delta = jax.jit(lambda g, s, p: lookahead_step(opt, g, s, p))(grads[2], state, params)
    actual, new_state = opt.update(grads[2], state, params)
    for a, b in zip(jax.tree_util.tree_leaves(delta), jax.tree_util.tree_leaves(actual)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
    # the state passed in is unchanged, and the real update still starts from it (count not advanced)
    for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(before)):
        np.testing.assert_array_equal(np.asarray(a), b)
    counts = [x for x in jax.tree_util.tree_leaves(state) if x.dtype == jnp.int32]
    assert all(int(c) == 2 for c in counts)
    # a non-zero step, so the equality above is not trivially 0 == 0
    assert float(optax.tree.norm(delta)) > 0


def test_lookahead_is_detached():
    opt = torch_adam(0.01)
    params, grads = _params_and_grads(n=1)
    state = opt.init(params)
    f = lambda g: optax.tree.norm(lookahead_step(opt, g, state, params))
    g = jax.grad(f)(grads[0])
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree_util.tree_leaves(g))


def test_two_adams_differ_under_tiny_clipping():
    """Gradient clipped to a global norm of 1e-4 over many entries: each entry << eps = 1e-5."""
    n = 10_000
    g = jax.random.normal(jax.random.PRNGKey(0), (n,))
    g = optax.clip_by_global_norm(1e-4).update(g, optax.EmptyState())[0]
    assert abs(float(optax.tree.norm(g)) - 1e-4) < 1e-8
    params = jnp.zeros((n,))
    steps = {}
    for flavor in ("torch", "optax"):
        opt = make_adam(0.005, eps=1e-5, flavor=flavor)
        state = opt.init(params)
        for _ in range(3):
            u, state = opt.update(g, state, params)
        steps[flavor] = float(optax.tree.norm(u))
    # optax bias-corrects v before adding eps, so its steps are several times larger here
    assert steps["optax"] > 5.0 * steps["torch"], steps


def test_adam_validation():
    with pytest.raises(ValueError, match="learning_rate"):
        torch_adam(-1.0)
    with pytest.raises(ValueError, match="betas"):
        torch_adam(0.1, b1=1.0)
    with pytest.raises(ValueError, match="flavor"):
        make_adam(0.1, flavor="sgd")
