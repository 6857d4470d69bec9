"""Target networks, hypernetwork sizes/init, generated pytrees, embeddings/targets arrays."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hnppo_jax.hypernet import (HypernetSpec, count_params, generate_params, hypernet_apply, hypernet_init,
                                record_targets)
from hnppo_jax.networks import (NetworkSpec, actor_apply, actor_shapes, critic_apply, flatten_target,
                                gaussian_entropy, gaussian_log_prob, init_actor, init_critic, target_shapes,
                                target_size, unflatten_target)

REF = NetworkSpec()  # 15 / 6 / (64, 64)
TINY = NetworkSpec(obs_dim=3, action_dim=2, hidden=(4, 5))


@pytest.fixture(scope="module")
def ref_theta_actor_only():
    """Full-size hypernetwork for the "+fc" variant (5,580 outputs), initialized once for the module."""
    spec = HypernetSpec(target=REF, generated_critic=False)
    return spec, jax.jit(lambda k: hypernet_init(k, spec))(jax.random.PRNGKey(0))


def test_output_sizes():
    assert target_size(REF, with_critic=False) == 5580
    assert target_size(REF, with_critic=True) == 10829
    assert HypernetSpec(generated_critic=False).n_outputs == 5580
    assert HypernetSpec(generated_critic=True).n_outputs == 10829


@pytest.mark.parametrize("generated_critic,expected", [(False, 3_992_780), (True, 7_357_389)])
def test_hypernet_param_counts(generated_critic, expected):
    spec = HypernetSpec(target=REF, generated_critic=generated_critic)
    shapes = jax.eval_shape(lambda k: hypernet_init(k, spec), jax.random.PRNGKey(0))
    assert count_params(shapes) == expected


def test_target_shapes_order_and_layout():
    shapes = target_shapes(REF, with_critic=True)
    keys = list(shapes)
    assert keys[0] == "actor/hidden_0/weight" and shapes[keys[0]] == (64, 15)  # PyTorch [out, in]
    assert shapes["actor/mean/weight"] == (6, 64)
    assert shapes["actor/log_std"] == (6,)
    assert shapes["critic/value/weight"] == (1, 64)
    assert keys.index("actor/log_std") < keys.index("critic/hidden_0/weight")
    assert list(target_shapes(REF, False)) == keys[:len(actor_shapes(REF))]
    assert target_shapes(REF, True) == shapes  # deterministic


def test_hypernet_init_bounds(ref_theta_actor_only):
    _, theta = ref_theta_actor_only
    layers = jax.tree_util.tree_leaves_with_path(theta)
    assert len(layers) == 6  # 3 layers x (kernel, bias)
    for layer_name, layer in theta.items():
        fan_in = layer["kernel"].shape[0]
        bound = 1.0 / math.sqrt(fan_in)
        for leaf_name in ("kernel", "bias"):
            x = np.asarray(layer[leaf_name])
            assert np.max(np.abs(x)) <= bound + 1e-7, (layer_name, leaf_name)
            assert np.max(np.abs(x)) > 0.9 * bound, (layer_name, leaf_name)
    # the biases are uniform too (not zeros, not lecun): their spread is that of U(-b, b)
    head_bias = np.asarray(theta["head"]["bias"])
    assert abs(np.std(head_bias) - (1 / math.sqrt(640)) / math.sqrt(3)) < 0.1 / math.sqrt(640)


def test_generated_pytree_matches_target_network(ref_theta_actor_only):
    spec, theta = ref_theta_actor_only
    emb = jax.random.normal(jax.random.PRNGKey(1), (spec.embedding_dim,))
    generate = jax.jit(lambda th, e: generate_params(th, e, spec))
    generated = generate(theta, emb)
    assert set(generated) == {"actor"}
    plain = init_actor(jax.random.PRNGKey(2), REF)
    assert jax.tree_util.tree_structure(generated["actor"]) == jax.tree_util.tree_structure(plain)
    for a, b in zip(jax.tree_util.tree_leaves(generated["actor"]), jax.tree_util.tree_leaves(plain)):
        assert a.shape == b.shape
    mean, log_std = actor_apply(generated["actor"], jnp.ones((7, 15)))
    assert mean.shape == (7, 6) and log_std.shape == (7, 6)
    assert np.all(np.isfinite(mean))
    # vmaps over embeddings
    embs = jax.random.normal(jax.random.PRNGKey(3), (3, spec.embedding_dim))
    batched = jax.jit(jax.vmap(generate, in_axes=(None, 0)))(theta, embs)
    assert batched["actor"]["mean"]["weight"].shape == (3, 6, 64)
    np.testing.assert_allclose(batched["actor"]["log_std"][1], generate(theta, embs[1])["actor"]["log_std"],
                               rtol=1e-5, atol=1e-6)


def test_flatten_unflatten_roundtrip_and_critic_runs():
    flat = jnp.arange(target_size(TINY, True), dtype=jnp.float32)
    tree = unflatten_target(flat, TINY, True)
    np.testing.assert_array_equal(flatten_target(tree, TINY, True), flat)
    # order: the first entries are actor hidden_0 weight rows
    np.testing.assert_array_equal(tree["actor"]["hidden_0"]["weight"][0], [0.0, 1.0, 2.0])
    assert critic_apply(tree["critic"], jnp.ones((2, 3))).shape == (2,)
    with pytest.raises(ValueError, match="expected"):
        unflatten_target(flat[:-1], TINY, True)


def test_mlp_forward_matches_numpy():
    params = init_critic(jax.random.PRNGKey(0), TINY)
    obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    h = np.tanh(obs @ np.asarray(params["hidden_0"]["weight"]).T + np.asarray(params["hidden_0"]["bias"]))
    h = np.tanh(h @ np.asarray(params["hidden_1"]["weight"]).T + np.asarray(params["hidden_1"]["bias"]))
    v = (h @ np.asarray(params["value"]["weight"]).T + np.asarray(params["value"]["bias"]))[:, 0]
    np.testing.assert_allclose(critic_apply(params, obs), v, rtol=1e-5, atol=1e-6)


def test_plain_init_gains():
    actor = init_actor(jax.random.PRNGKey(0), REF)
    critic = init_critic(jax.random.PRNGKey(1), REF)
    w = np.asarray(critic["hidden_1"]["weight"])  # 64 x 64 orthogonal, gain sqrt(2)
    np.testing.assert_allclose(w @ w.T, 2.0 * np.eye(64), atol=1e-4)
    wm = np.asarray(actor["mean"]["weight"])  # 6 x 64: orthonormal rows x 0.01
    np.testing.assert_allclose(wm @ wm.T, 1e-4 * np.eye(6), atol=1e-7)
    np.testing.assert_array_equal(actor["log_std"], np.zeros(6))
    assert all(np.all(np.asarray(l["bias"]) == 0) for k, l in critic.items())


def test_gaussian_log_prob_and_entropy():
    rng = np.random.default_rng(0)
    mean, log_std, a = (rng.normal(size=(5, 3)) for _ in range(3))
    std = np.exp(log_std)
    expected = np.sum(-0.5 * ((a - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi), axis=-1)
    np.testing.assert_allclose(gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(a)),
                               expected, rtol=1e-5)
    np.testing.assert_allclose(gaussian_entropy(jnp.asarray(log_std)),
                               np.sum(0.5 * np.log(2 * np.pi * np.e * std ** 2), axis=-1), rtol=1e-5)


def test_record_targets_masks_future_slots():
    spec = HypernetSpec(target=TINY, generated_critic=True, embedding_dim=3, hidden=(8,))
    theta = hypernet_init(jax.random.PRNGKey(0), spec)
    embeddings = jax.random.normal(jax.random.PRNGKey(1), (4, 3))
    targets, mask = jax.jit(lambda t: record_targets(theta, embeddings, t, spec))(jnp.int32(2))
    assert targets.shape == (4, spec.n_outputs)
    np.testing.assert_array_equal(mask, [True, True, False, False])
    np.testing.assert_allclose(targets[1], hypernet_apply(theta, embeddings[1], spec), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(targets[2:], 0.0)


def test_spec_validation():
    with pytest.raises(ValueError, match="obs_dim"):
        NetworkSpec(obs_dim=0)
    with pytest.raises(ValueError, match="hidden"):
        NetworkSpec(hidden=())
    with pytest.raises(ValueError, match="embedding_dim"):
        HypernetSpec(embedding_dim=0)
    with pytest.raises(ValueError, match="hidden"):
        HypernetSpec(hidden=(640, -1))


def test_embeddings_standard_normal():
    from hnppo_jax.hypernet import init_embeddings
    e = np.asarray(init_embeddings(jax.random.PRNGKey(0), 500, 8))
    assert e.shape == (500, 8)
    assert abs(e.mean()) < 0.05 and abs(e.std() - 1.0) < 0.05


@pytest.mark.slow
def test_orthogonal_init_without_lapack_is_orthogonal_and_vmaps():
    import jax
    import numpy as np

    from hnppo_jax.networks import orthogonal

    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    for shape in [(64, 15), (15, 64), (64, 64), (1, 64)]:
        w = np.asarray(jax.jit(jax.vmap(lambda k, s=shape: orthogonal(k, s, 2.0)))(keys))
        assert w.shape == (4, *shape)
        g = np.einsum("bij,bkj->bik", w, w) if shape[0] <= shape[1] else np.einsum("bji,bjk->bik", w, w)
        np.testing.assert_allclose(g, np.broadcast_to(4 * np.eye(min(shape)), g.shape), atol=1e-4)
        assert not np.allclose(w[0], w[1])  # each seed its own matrix
    import re

    jaxpr = str(jax.make_jaxpr(jax.vmap(lambda k: orthogonal(k, (64, 64))))(keys))
    assert not re.search(r"\b(qr|householder_product|geqrf)\b", jaxpr)  # no LAPACK QR in the program
    qr_jaxpr = str(jax.make_jaxpr(jax.vmap(lambda k: jax.nn.initializers.orthogonal()(k, (64, 64))))(keys))
    assert re.search(r"\b(qr|householder_product|geqrf)\b", qr_jaxpr)  # ... which the check would see
