"""The HN-PPO update step (reference order, joint clipping, NaN skip) and start_task, on tiny sizes."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from hnppo_jax.hnppo import (HNPPOConfig, clip_by_joint_norm, hnppo_init, make_optimizers, make_update_step,
                             start_task, task_params)
from hnppo_jax.hypernet import generate_params, hypernet_apply
from hnppo_jax.networks import NetworkSpec, actor_apply
from hnppo_jax.optim import lookahead_step
from hnppo_jax.ppo import PPOBatch, PPOLossConfig, make_ppo_loss
from hnppo_jax.regularizer import output_regularizer

TINY = NetworkSpec(obs_dim=3, action_dim=2, hidden=(4,))
B = 8


def _config(generated_critic):
    # beta large enough that the regularizer's gradient is visible next to a 1e-4-clipped task gradient
    return HNPPOConfig(network=TINY, generated_critic=generated_critic, hypernet_hidden=(16, 16), embedding_dim=8,
                       max_tasks=3, beta=1.0, max_grad_norm=1e-4)


def _batch(key):
    ks = jax.random.split(key, 6)
    return PPOBatch(obs=jax.random.normal(ks[0], (B, 3)), actions=jax.random.normal(ks[1], (B, 2)),
                    old_log_probs=jax.random.normal(ks[2], (B,)) - 3.0, old_values=jax.random.normal(ks[3], (B,)),
                    advantages=jax.random.normal(ks[4], (B,)), returns=jax.random.normal(ks[5], (B,)))


class Variant:
    """One config with its compiled functions, shared by the tests of the module."""

    def __init__(self, generated_critic):
        self.cfg = _config(generated_critic)
        self.step = jax.jit(make_update_step(self.cfg))
        self.start = jax.jit(lambda s, t, k: start_task(s, t, k, self.cfg))
        state = hnppo_init(jax.random.PRNGKey(0), self.cfg)
        state = self.start(state, 0, jax.random.PRNGKey(1))
        state, _ = self.step(state, _batch(jax.random.PRNGKey(2)))  # train task 0 a little so theta moves
        self.state = self.start(state, 1, jax.random.PRNGKey(3))     # now on task 1: targets for task 0
        self.batch = _batch(jax.random.PRNGKey(4))


@pytest.fixture(scope="module", params=[True, False], ids=["generated_critic", "fresh_critic"])
def variant(request):
    return Variant(request.param)


def _leaves_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _task_loss(cfg, batch):
    """The PPO loss of the network generated for an embedding: step 1's objective, written out by hand."""
    spec, loss_fn = cfg.hypernet_spec, make_ppo_loss(cfg.loss)

    def objective(theta, emb, critic):
        gen = generate_params(theta, emb, spec)
        return loss_fn(gen["actor"], gen["critic"] if cfg.generated_critic else critic, batch)[0]

    return objective


def test_only_current_embedding_row_changes(variant):
    s0 = variant.state
    s1, m = variant.step(s0, variant.batch)
    assert int(m["nonfinite"]) == 0
    e0, e1 = np.asarray(s0.embeddings), np.asarray(s1.embeddings)
    np.testing.assert_array_equal(e1[0], e0[0])
    np.testing.assert_array_equal(e1[2], e0[2])
    assert np.max(np.abs(e1[1] - e0[1])) > 0
    assert not _leaves_equal(s1.theta, s0.theta)
    np.testing.assert_array_equal(s1.targets, s0.targets)  # targets fixed within a task


def test_optimizer_counts_advance_by_one(variant):
    s0 = variant.state
    s1, _ = variant.step(s0, variant.batch)
    assert int(s0.theta_opt_state.count) == 0 and int(s1.theta_opt_state.count) == 1
    assert int(s1.embedding_opt_state.count) == 1
    if variant.cfg.generated_critic:
        assert s1.critic is None and s1.critic_opt_state is None
    else:
        assert int(s1.critic_opt_state.count) == 1
        assert not _leaves_equal(s1.critic, s0.critic)


def test_joint_clipping(variant):
    _, m = variant.step(variant.state, variant.batch)
    assert float(m["grad_norm"]) > 10 * variant.cfg.max_grad_norm  # clipping is active
    assert float(m["clipped_grad_norm"]) <= variant.cfg.max_grad_norm
    assert float(m["clipped_grad_norm"]) > 0.99 * variant.cfg.max_grad_norm
    assert float(m["reg_loss"]) > 0 and float(m["reg_grad_norm"]) > 0


def test_update_follows_reference_order(variant):
    """Recompute steps 1-6 by hand from the library pieces and compare the resulting parameters."""
    cfg, s0, batch = variant.cfg, variant.state, variant.batch
    spec, opts = cfg.hypernet_spec, make_optimizers(cfg)

    @jax.jit
    def by_hand(s0, batch):
        emb = s0.embeddings[1]
        grads = jax.grad(_task_loss(cfg, batch), argnums=(0, 1, 2))(s0.theta, emb, s0.critic)
        scale = jnp.minimum(1.0, cfg.max_grad_norm / (optax.tree.norm(grads) + 1e-6))
        g_theta, g_emb, g_critic = jax.tree_util.tree_map(lambda g: g * scale, grads)
        emb_new = emb + opts.embedding.update(g_emb, s0.embedding_opt_state, emb)[0]
        delta = lookahead_step(opts.theta, g_theta, s0.theta_opt_state, s0.theta)
        g_reg = jax.grad(output_regularizer)(s0.theta, delta, s0.embeddings, s0.targets, s0.target_mask, 1,
                                             cfg.beta, spec)
        g_total = jax.tree_util.tree_map(jnp.add, g_theta, g_reg)
        theta_new = optax.apply_updates(s0.theta, opts.theta.update(g_total, s0.theta_opt_state, s0.theta)[0])
        theta_plain = optax.apply_updates(s0.theta, opts.theta.update(g_theta, s0.theta_opt_state, s0.theta)[0])
        critic_new = None
        if not cfg.generated_critic:
            critic_new = optax.apply_updates(
                s0.critic, opts.critic.update(g_critic, s0.critic_opt_state, s0.critic)[0])
        return emb_new, theta_new, theta_plain, critic_new

    emb_new, theta_new, theta_plain, critic_new = by_hand(s0, batch)
    s1, _ = variant.step(s0, batch)
    np.testing.assert_allclose(s1.embeddings[1], emb_new, rtol=1e-5, atol=1e-7)
    for a, b in zip(jax.tree_util.tree_leaves(s1.theta), jax.tree_util.tree_leaves(theta_new)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    # the regularizer's gradient really entered the step (unclipped): without it theta would differ
    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree_util.tree_leaves(s1.theta),
                                                              jax.tree_util.tree_leaves(theta_plain)))
    assert diff > 1e-6
    if not cfg.generated_critic:
        for a, b in zip(jax.tree_util.tree_leaves(s1.critic), jax.tree_util.tree_leaves(critic_new)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_the_regularizer_at_the_last_task_covers_every_earlier_slot(variant):
    """The step runs the regularizer over all slots but the last (which is never an earlier task); at the
    last task, where every other slot is held, its value is the regularizer's over the full arrays."""
    cfg = variant.cfg
    s1, _ = variant.step(variant.state, variant.batch)
    s2 = variant.start(s1, cfg.max_tasks - 1, jax.random.PRNGKey(5))  # every earlier slot recorded
    spec, opts = cfg.hypernet_spec, make_optimizers(cfg)
    grads = jax.grad(_task_loss(cfg, variant.batch), argnums=(0, 1, 2))(
        s2.theta, s2.embeddings[cfg.max_tasks - 1], s2.critic)
    g_theta = clip_by_joint_norm(grads, cfg.max_grad_norm)[0][0]
    delta = lookahead_step(opts.theta, g_theta, s2.theta_opt_state, s2.theta)
    full = output_regularizer(s2.theta, delta, s2.embeddings, s2.targets, s2.target_mask, cfg.max_tasks - 1,
                              cfg.beta, spec)
    _, m = variant.step(s2, variant.batch)
    assert float(full) > 0 and int(np.sum(np.asarray(s2.target_mask))) == cfg.max_tasks - 1
    np.testing.assert_allclose(float(m["reg_loss"]), float(full), rtol=1e-5)


def test_a_single_task_step_has_no_regularizer():
    cfg = HNPPOConfig(network=TINY, hypernet_hidden=(16,), embedding_dim=4, max_tasks=1, beta=1.0)
    state = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg)
    s1, m = jax.jit(make_update_step(cfg))(state, _batch(jax.random.PRNGKey(2)))
    assert float(m["reg_loss"]) == 0.0 and int(m["nonfinite"]) == 0
    assert not _leaves_equal(s1.theta, state.theta)


def test_nan_loss_skips_step(variant):
    s0 = variant.state
    bad = variant.batch.replace(obs=variant.batch.obs.at[3, 1].set(jnp.nan))
    s1, m = variant.step(s0, bad)
    assert int(m["nonfinite"]) == 1
    assert int(s1.skipped_steps) == int(s0.skipped_steps) + 1
    assert _leaves_equal((s1.theta, s1.embeddings, s1.critic), (s0.theta, s0.embeddings, s0.critic))
    assert _leaves_equal((s1.theta_opt_state, s1.embedding_opt_state, s1.critic_opt_state),
                         (s0.theta_opt_state, s0.embedding_opt_state, s0.critic_opt_state))
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(s1.theta))


def test_start_task_records_targets_and_resets(variant):
    cfg, s1 = variant.cfg, variant.state
    s2, _ = variant.step(s1, variant.batch)
    s3 = variant.start(s2, 2, jax.random.PRNGKey(9))
    assert int(s3.task_id) == 2
    np.testing.assert_array_equal(s3.target_mask, [True, True, False])
    for t in range(2):
        np.testing.assert_allclose(s3.targets[t], hypernet_apply(s3.theta, s3.embeddings[t], cfg.hypernet_spec),
                                   rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(s3.embeddings[:2], s2.embeddings[:2])  # earlier embeddings kept
    assert np.all(np.asarray(s3.embedding_initialized))
    assert int(s3.theta_opt_state.count) == 0 and int(s3.embedding_opt_state.count) == 0
    if not cfg.generated_critic:
        assert int(s3.critic_opt_state.count) == 0
        assert not _leaves_equal(s3.critic, s2.critic)  # a fresh critic per task
    # revisiting an existing task keeps its embedding
    s4 = variant.start(s3, 1, jax.random.PRNGKey(10))
    np.testing.assert_array_equal(s4.embeddings[1], s3.embeddings[1])
    np.testing.assert_array_equal(s4.target_mask, [True, False, False])
    actor, critic = task_params(s4, 0, cfg)
    assert actor_apply(actor, jnp.ones((2, 3)))[0].shape == (2, 2)


def test_vmap_over_seeds(variant):
    """The step vmaps over a seed axis of states and batches, and each seed equals its unbatched step."""
    states = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), variant.state)
    other = _batch(jax.random.PRNGKey(11))
    batches = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), variant.batch, other)
    new_states, metrics = jax.jit(jax.vmap(make_update_step(variant.cfg)))(states, batches)
    assert new_states.embeddings.shape == (2, variant.cfg.max_tasks, variant.cfg.embedding_dim)
    assert metrics["loss"].shape == (2,)
    single, _ = variant.step(variant.state, other)
    for a, b in zip(jax.tree_util.tree_leaves(new_states.theta), jax.tree_util.tree_leaves(single.theta)):
        np.testing.assert_allclose(a[1], b, rtol=1e-5, atol=1e-7)
    assert not np.allclose(new_states.embeddings[0, 1], new_states.embeddings[1, 1])


def test_clip_by_joint_norm_small_grads_unchanged():
    g = {"a": jnp.asarray([3e-6, 4e-6])}  # norm 5e-6 < 1e-4
    clipped, norm = clip_by_joint_norm(g, 1e-4)
    np.testing.assert_allclose(norm, 5e-6, rtol=1e-5)
    np.testing.assert_allclose(clipped["a"], g["a"])


def test_config_validation():
    with pytest.raises(ValueError, match="lr"):
        HNPPOConfig(lr=-0.005)
    with pytest.raises(ValueError, match="max_grad_norm"):
        HNPPOConfig(max_grad_norm=0.0)
    with pytest.raises(ValueError, match="beta"):
        HNPPOConfig(beta=-1.0)
    with pytest.raises(ValueError, match="max_tasks"):
        HNPPOConfig(max_tasks=0)
    with pytest.raises(ValueError, match="adam_flavor"):
        HNPPOConfig(adam_flavor="sgd")
    with pytest.raises(ValueError, match="embedding_dim"):
        HNPPOConfig(embedding_dim=0)
    with pytest.raises(ValueError, match="head_lr"):
        HNPPOConfig(head_lr=0.0)
    with pytest.raises(ValueError, match="loss"):
        HNPPOConfig(loss={"clip_eps": 0.3})
    cfg = HNPPOConfig()
    assert cfg.loss == PPOLossConfig(clip_eps=0.3, vf_coef=0.5, ent_coef=0.01, value_loss="clipped_mse")
    assert cfg.hypernet_spec.n_outputs == 10829
    with pytest.raises(ValueError, match="task_id"):
        start_task(None, 6, jax.random.PRNGKey(0), cfg)


def test_head_lr_steps_the_output_layer_at_its_own_rate():
    """head_lr: the head's Adam step is head_lr, the hidden layers' lr, with one optimizer state for theta
    (so the lookahead and the update step take it as before)."""
    cfg = HNPPOConfig(network=TINY, hypernet_hidden=(16, 16), max_tasks=3, adam_flavor="optax", lr=1e-6,
                      head_lr=1e-3, max_grad_norm=0.5, beta=1.0)
    state = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg)
    ones = jax.tree_util.tree_map(jnp.ones_like, state.theta)
    updates, _ = make_optimizers(cfg).theta.update(ones, state.theta_opt_state, state.theta)
    steps = {name: float(jnp.max(jnp.abs(layer["kernel"]))) for name, layer in updates.items()}
    assert steps["head"] == pytest.approx(1e-3, rel=1e-3)
    assert steps["hidden_0"] == pytest.approx(1e-6, rel=1e-3) and steps["hidden_1"] == pytest.approx(1e-6, rel=1e-3)
    new, m = jax.jit(make_update_step(cfg))(state, _batch(jax.random.PRNGKey(2)))
    assert int(m["nonfinite"]) == 0
    moved = {name: float(jnp.max(jnp.abs(new.theta[name]["kernel"] - state.theta[name]["kernel"])))
             for name in state.theta}
    assert moved["head"] > 100 * moved["hidden_1"] > 0
