"""PPO pieces (GAE, losses, normalizers) against hand computations, and the plain-PPO agent step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hnppo_jax.networks import NetworkSpec, actor_apply, init_actor, init_critic
from hnppo_jax.ppo import (PPOBatch, PPOLossConfig, RewardNormalizerState, RunningMeanStd, compute_gae, normalize_advantages, obs_normalizer_init,
                           obs_normalizer_update, ppo_loss, reward_normalizer_init, reward_normalizer_update,
                           value_loss_clipped_mse, value_loss_max)
from hnppo_jax.ppo_agent import PPOAgentConfig, make_ppo_update_step, ppo_agent_init

TINY = NetworkSpec(obs_dim=3, action_dim=2, hidden=(4,))


# ------------------------------------------------------------------------------------------------ GAE


def _gae_by_episodes(rewards, values, next_values, dones, truncated, gamma, lam):
    """Reference: cut the rollout into episode segments and run textbook GAE on each."""
    T, n = rewards.shape
    adv = np.zeros((T, n))
    for e in range(n):
        start = 0
        for t in range(T):
            ended = dones[t, e] or truncated[t, e]
            if ended or t == T - 1:
                seg = range(start, t + 1)
                # bootstrap after the segment: 0 at a true terminal, else the final observation's value
                last_v = 0.0 if (dones[t, e] and not truncated[t, e]) else next_values[t, e]
                a = 0.0
                for k in reversed(seg):
                    nv = last_v if k == t else values[k + 1, e]
                    delta = rewards[k, e] + gamma * nv - values[k, e]
                    a = delta + gamma * lam * a
                    adv[k, e] = a
                start = t + 1
    return adv


def test_gae_with_truncation_and_terminal_mid_rollout():
    rng = np.random.default_rng(0)
    T, n = 9, 2
    rewards = rng.normal(size=(T, n))
    values = rng.normal(size=(T, n))
    dones = np.zeros((T, n), bool)
    truncated = np.zeros((T, n), bool)
    dones[3, 0] = truncated[3, 0] = True    # env 0: time limit at t=3
    dones[6, 0] = True                      # env 0: true terminal at t=6
    dones[2, 1] = True                      # env 1: terminal at t=2
    dones[5, 1] = truncated[5, 1] = True    # env 1: time limit at t=5
    final_obs_values = rng.normal(size=(T, n))  # value of the episode's last observation (before reset)
    next_values = np.concatenate([values[1:], rng.normal(size=(1, n))])
    next_values = np.where(dones, final_obs_values, next_values)
    gamma, lam = 0.99, 0.95
    adv, ret = jax.jit(compute_gae, static_argnums=(5, 6))(
        *(jnp.asarray(x, jnp.float32) for x in (rewards, values, next_values)), jnp.asarray(dones),
        jnp.asarray(truncated), gamma, lam)
    expected = _gae_by_episodes(rewards, values, next_values, dones, truncated, gamma, lam)
    np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, expected + values, rtol=1e-5, atol=1e-5)
    # the truncated step bootstraps from the final observation (not 0, not the next episode's first value)
    np.testing.assert_allclose(adv[3, 0], rewards[3, 0] + gamma * final_obs_values[3, 0] - values[3, 0], rtol=1e-5)
    np.testing.assert_allclose(adv[6, 0], rewards[6, 0] - values[6, 0], rtol=1e-5)


def test_normalize_advantages():
    a = jnp.asarray([1.0, 2.0, 3.0, 6.0])
    out = np.asarray(normalize_advantages(a))
    np.testing.assert_allclose(out, (np.asarray(a) - 3.0) / (np.std(np.asarray(a)) + 1e-8), rtol=1e-6)


# ------------------------------------------------------------------------------------------------ losses


def test_value_losses_by_hand():
    v = jnp.asarray([1.0, 0.0, 1.9])
    v_old = jnp.asarray([0.5, 0.5, 1.0])
    R = jnp.asarray([0.0, 1.0, 2.0])
    # clipped values (clip 0.2): [0.7, 0.3, 1.2]; unclipped sq err [1, 1, 0.01]; clipped sq err [0.49, 0.49, 0.64]
    np.testing.assert_allclose(value_loss_max(v, v_old, R, 0.2), 0.5 * (1 + 1 + 0.64) / 3, rtol=1e-6)
    np.testing.assert_allclose(value_loss_clipped_mse(v, v_old, R, 0.2), 0.5 * (0.49 + 0.49 + 0.64) / 3, rtol=1e-6)


def _np_mlp(params, x, head):
    h = np.tanh(x @ np.asarray(params["hidden_0"]["weight"]).T + np.asarray(params["hidden_0"]["bias"]))
    return h @ np.asarray(params[head]["weight"]).T + np.asarray(params[head]["bias"])


@pytest.fixture(scope="module")
def tiny_batch():
    rng = np.random.default_rng(3)
    B = 6
    actor = init_actor(jax.random.PRNGKey(0), TINY)
    actor["log_std"] = jnp.asarray([-0.3, 0.2])
    actor["mean"]["weight"] = jnp.asarray(rng.normal(size=(2, 4)), jnp.float32)  # not ~0 (gain 0.01)
    critic = init_critic(jax.random.PRNGKey(1), TINY)
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    batch = PPOBatch(obs=f(B, 3), actions=f(B, 2), old_log_probs=f(B) - 2.0, old_values=f(B), advantages=f(B),
                     returns=f(B))
    return actor, critic, batch


@pytest.mark.parametrize("form", ["max", "clipped_mse"])
def test_ppo_loss_against_numpy(tiny_batch, form):
    actor, critic, batch = tiny_batch
    cfg = PPOLossConfig(clip_eps=0.2, vf_coef=0.5, ent_coef=0.01, value_loss=form, value_clip=0.3)
    loss, aux = jax.jit(lambda a, c, b: ppo_loss(a, c, b, cfg))(actor, critic, batch)
    obs, act = np.asarray(batch.obs), np.asarray(batch.actions)
    mean = _np_mlp(actor, obs, "mean")
    log_std = np.asarray(actor["log_std"])
    logp = np.sum(-0.5 * ((act - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)
    ratio = np.exp(logp - np.asarray(batch.old_log_probs))
    adv = np.asarray(batch.advantages)
    pg = -np.mean(np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv))
    assert np.any((ratio < 0.8) | (ratio > 1.2))  # the clip is exercised
    v = _np_mlp(critic, obs, "value")[:, 0]
    v_old, R = np.asarray(batch.old_values), np.asarray(batch.returns)
    v_clip = v_old + np.clip(v - v_old, -0.3, 0.3)
    if form == "max":
        vl = 0.5 * np.mean(np.maximum((v - R) ** 2, (v_clip - R) ** 2))
    else:
        vl = 0.5 * np.mean((v_clip - R) ** 2)
    ent = np.sum(log_std + 0.5 * np.log(2 * np.pi * np.e))
    np.testing.assert_allclose(aux["policy_loss"], pg, rtol=1e-4)
    np.testing.assert_allclose(aux["value_loss"], vl, rtol=1e-4)
    np.testing.assert_allclose(aux["entropy"], ent, rtol=1e-5)
    np.testing.assert_allclose(loss, pg + 0.5 * vl - 0.01 * ent, rtol=1e-4)


def test_mean_bound_penalty_against_numpy(tiny_batch):
    """The penalty is mean(relu(|mu| - 1)^2) on top of the plain loss, zero inside the box; its gradient on
    a mean outside the box points back into it; coef 0 gives the plain loss bit for bit."""
    from hnppo_jax.ppo import mean_bound_penalty

    actor, critic, batch = tiny_batch
    big = dict(actor, mean={k: 3.0 * v for k, v in actor["mean"].items()})  # push some means past +-1
    mu = np.asarray(actor_apply(big, batch.obs)[0])
    assert np.any(np.abs(mu) > 1) and np.any(np.abs(mu) < 1)
    want = np.mean(np.maximum(np.abs(mu) - 1, 0) ** 2)
    np.testing.assert_allclose(mean_bound_penalty(jnp.asarray(mu)), want, rtol=1e-5)
    assert float(mean_bound_penalty(jnp.clip(jnp.asarray(mu), -0.99, 0.99))) == 0.0
    plain = PPOLossConfig(ent_coef=0.01)
    bounded = PPOLossConfig(ent_coef=0.01, mean_bound_coef=2.0)
    off = PPOLossConfig(ent_coef=0.01, mean_bound_coef=0.0)
    l_plain = ppo_loss(big, critic, batch, plain)[0]
    np.testing.assert_allclose(ppo_loss(big, critic, batch, bounded)[0], l_plain + 2.0 * want, rtol=1e-5)
    assert float(ppo_loss(big, critic, batch, off)[0]) == float(l_plain)
    g = jax.grad(mean_bound_penalty)(jnp.asarray(mu))
    out = np.abs(mu) > 1
    assert np.all(np.sign(np.asarray(g))[out] == np.sign(mu)[out]) and np.all(np.asarray(g)[~out] == 0)
    with pytest.raises(ValueError, match="mean_bound_coef"):
        PPOLossConfig(mean_bound_coef=-1.0)
    with pytest.raises(ValueError, match="mean_bound_coef"):
        PPOLossConfig(mean_bound_coef=float("nan"))


def test_loss_config_validation():
    with pytest.raises(ValueError, match="clip_eps"):
        PPOLossConfig(clip_eps=0.0)
    with pytest.raises(ValueError, match="ent_coef"):
        PPOLossConfig(ent_coef=-0.1)
    with pytest.raises(ValueError, match="value_loss"):
        PPOLossConfig(value_loss="huber")
    with pytest.raises(ValueError, match="lr"):
        PPOAgentConfig(lr=-1e-3)
    with pytest.raises(ValueError, match="max_grad_norm"):
        PPOAgentConfig(max_grad_norm=0.0)


# ------------------------------------------------------------------------------------------------ normalizers


class _NumpyRunningMeanStd:
    """OpenAI baselines RunningMeanStd + VecNormalize reward scaling, as a NumPy loop."""

    def __init__(self):
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x):
        bm, bv, bc = np.mean(x), np.var(x), x.shape[0]
        delta = bm - self.mean
        tot = self.count + bc
        self.mean = self.mean + delta * bc / tot
        m2 = self.var * self.count + bv * bc + delta ** 2 * self.count * bc / tot
        self.var, self.count = m2 / tot, tot


def test_reward_normalizer_against_numpy_loop():
    rng = np.random.default_rng(0)
    n_envs, steps, gamma = 3, 25, 0.99
    rewards = rng.normal(loc=2.0, scale=3.0, size=(steps, n_envs)).astype(np.float32)
    dones = rng.random((steps, n_envs)) < 0.15
    rms, ret, expected = _NumpyRunningMeanStd(), np.zeros(n_envs), []
    for t in range(steps):
        ret = ret * gamma + rewards[t]
        rms.update(ret)
        expected.append(np.clip(rewards[t] / np.sqrt(rms.var + 1e-8), -10, 10))
        ret[dones[t]] = 0.0
    update = jax.jit(lambda s, r, d: reward_normalizer_update(s, r, d, gamma))
    state, got = reward_normalizer_init(n_envs), []
    for t in range(steps):
        state, out = update(state, jnp.asarray(rewards[t]), jnp.asarray(dones[t]))
        got.append(np.asarray(out))
    np.testing.assert_allclose(np.stack(got), np.stack(expected), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(state.rms.var, rms.var, rtol=1e-4)

    # clipping: with a tiny, well-established return std the scaled rewards hit +-10
    settled = RewardNormalizerState(rms=RunningMeanStd(mean=jnp.float32(0.0), var=jnp.float32(1e-6),
                                                       count=jnp.float32(1e6)), returns=jnp.zeros(n_envs))
    _, clipped = update(settled, jnp.asarray([1.0, -1.0, 1e-5]), jnp.zeros(n_envs, bool))
    np.testing.assert_allclose(clipped[:2], [10.0, -10.0])
    assert abs(float(clipped[2])) < 10.0

    # vmappable over seeds: two independent normalizer states
    states = jax.vmap(lambda _: reward_normalizer_init(n_envs))(jnp.arange(2))
    r2 = jnp.stack([jnp.asarray(rewards[0]), 2 * jnp.asarray(rewards[0])])
    states, out2 = jax.vmap(update)(states, r2, jnp.zeros((2, n_envs), bool))
    np.testing.assert_allclose(out2[0], got[0], rtol=1e-5)
    assert states.rms.var.shape == (2,)


def test_obs_normalizer_matches_numpy():
    rng = np.random.default_rng(1)
    batches = [rng.normal(loc=[1.0, -2.0], scale=[0.5, 3.0], size=(8, 2)).astype(np.float32) for _ in range(3)]
    state = obs_normalizer_init(2)
    for b in batches:
        state, out = obs_normalizer_update(state, jnp.asarray(b))
    allx = np.concatenate(batches)
    # the 1e-4 prior count is negligible here
    np.testing.assert_allclose(state.rms.mean, allx.mean(0), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(state.rms.var, allx.var(0), rtol=1e-3)
    np.testing.assert_allclose(out, (batches[-1] - state.rms.mean) / np.sqrt(state.rms.var + 1e-8), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------ PPO agent


def test_ppo_agent_step_and_nan_skip(tiny_batch):
    _, _, batch = tiny_batch
    cfg = PPOAgentConfig(network=TINY)
    state = ppo_agent_init(jax.random.PRNGKey(0), cfg)
    step = jax.jit(make_ppo_update_step(cfg))
    new, m = step(state, batch)
    assert int(m["nonfinite"]) == 0
    assert int(new.opt_state[1].count) == 1
    moved = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree_util.tree_leaves(new.actor),
                                                                jax.tree_util.tree_leaves(state.actor)))
    assert moved > 0
    bad = batch.replace(obs=batch.obs.at[0, 0].set(jnp.nan))
    skipped, m = step(new, bad)
    assert int(m["nonfinite"]) == 1 and int(skipped.skipped_steps) == 1
    for a, b in zip(jax.tree_util.tree_leaves((skipped.actor, skipped.critic, skipped.opt_state)),
                    jax.tree_util.tree_leaves((new.actor, new.critic, new.opt_state))):
        np.testing.assert_array_equal(a, b)


def test_the_epoch_permutation_is_jaxs_own_numbers():
    """hnppo_jax.permutation draws jax.random.permutation's numbers with single-operand sorts, so the
    committed studies' minibatches are unchanged: across sizes (one round and two), keys, the seeds' vmap
    and the trainer's batch; its stable argsort orders ties by index as numpy's stable sort does."""
    from hnppo_jax.permutation import MAX_N, permutation, stable_argsort_u32

    perm = jax.jit(permutation, static_argnums=1)
    for n in (1, 7, 1000, 16384):
        for seed in range(2):
            key = jax.random.key(seed)
            np.testing.assert_array_equal(perm(key, n), jax.random.permutation(key, n))
    keys = jax.random.split(jax.random.key(5), 3)
    np.testing.assert_array_equal(jax.jit(jax.vmap(lambda k: permutation(k, 4096)))(keys),
                                  jax.vmap(lambda k: jax.random.permutation(k, 4096))(keys))
    tied = jax.random.randint(jax.random.key(1), (3000,), 0, 40).astype(jnp.uint32)  # every key repeats
    np.testing.assert_array_equal(stable_argsort_u32(tied), np.argsort(np.asarray(tied), kind="stable"))
    np.testing.assert_array_equal(jax.lax.sort_key_val(tied, jnp.arange(3000))[1], stable_argsort_u32(tied))
    with pytest.raises(ValueError, match="at most 65536"):
        stable_argsort_u32(jnp.zeros(MAX_N + 1, jnp.uint32))
    big = jax.random.key(2)  # above MAX_N: jax's own
    np.testing.assert_array_equal(permutation(big, MAX_N + 3), jax.random.permutation(big, MAX_N + 3))
