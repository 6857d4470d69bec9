"""Hypernetwork inits (torch / bias / hyperfan) and the ``output`` update rule (head solved in output space)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hnppo_jax.head_step import solve_head_step, spd_solve
from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, make_update_step, start_task, task_params
from hnppo_jax.hypernet import (DENSE_INITS, HypernetSpec, generate_params, hypernet_apply, hypernet_init,
                                last_hidden, ppo_init_flat)
from hnppo_jax.networks import NetworkSpec, flatten_target, init_actor, init_critic
from hnppo_jax.ppo import PPOBatch, make_ppo_loss
from hnppo_jax.ppo_agent import PPOAgentConfig, make_ppo_optimizer

TINY = NetworkSpec(obs_dim=3, action_dim=2, hidden=(4,))
B = 8


def _batch(key):
    ks = jax.random.split(key, 6)
    return PPOBatch(obs=jax.random.normal(ks[0], (B, 3)), actions=jax.random.normal(ks[1], (B, 2)),
                    old_log_probs=jax.random.normal(ks[2], (B,)) - 3.0, old_values=jax.random.normal(ks[3], (B,)),
                    advantages=jax.random.normal(ks[4], (B,)), returns=jax.random.normal(ks[5], (B,)))


# ------------------------------------------------------------------------------------------------ inits


@pytest.mark.parametrize("init", DENSE_INITS)
def test_head_is_a_linear_function_of_the_last_hidden_features(init):
    spec = HypernetSpec(target=TINY, hidden=(16, 16))
    theta = hypernet_init(jax.random.PRNGKey(0), spec, init)
    e = jax.random.normal(jax.random.PRNGKey(1), (3, 8))
    direct = hypernet_apply(theta, e, spec)
    via = last_hidden(theta, e) @ theta["head"]["kernel"] + theta["head"]["bias"]
    np.testing.assert_allclose(np.asarray(via), np.asarray(direct), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_bias_init_generates_ppos_own_init_for_every_embedding():
    spec = HypernetSpec()  # the reference sizes
    key = jax.random.PRNGKey(3)
    theta = hypernet_init(key, spec, "bias")
    assert float(jnp.max(jnp.abs(theta["head"]["kernel"]))) == 0.0
    e = jax.random.normal(jax.random.PRNGKey(4), (2, 8))
    out = hypernet_apply(theta, e, spec)
    np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(out[1]))
    gen = generate_params(theta, e[0], spec)
    # same orthogonal gains as networks.init_actor / init_critic: mean layer ~0.01 scale, hidden sqrt(2).
    w_mean = np.asarray(gen["actor"]["mean"]["weight"])
    np.testing.assert_allclose(np.linalg.svd(w_mean, compute_uv=False), 0.01, rtol=1e-4)
    np.testing.assert_allclose(np.linalg.svd(np.asarray(gen["critic"]["hidden_1"]["weight"]), compute_uv=False),
                               np.sqrt(2.0), rtol=1e-4)
    assert float(jnp.max(jnp.abs(gen["actor"]["log_std"]))) == 0.0
    np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(ppo_init_flat(jax.random.split(key)[1], spec)))


def test_hyperfan_init_gives_each_target_layer_ppos_init_scale():
    spec = HypernetSpec()
    theta = hypernet_init(jax.random.PRNGKey(5), spec, "hyperfan")
    ref = {"actor": init_actor(jax.random.PRNGKey(6), spec.target),
           "critic": init_critic(jax.random.PRNGKey(7), spec.target)}
    stds = {"hidden_0": [], "mean": []}
    for i in range(8):
        gen = generate_params(theta, jax.random.normal(jax.random.PRNGKey(100 + i), (8,)), spec)
        stds["hidden_0"].append(float(jnp.std(gen["actor"]["hidden_0"]["weight"])))
        stds["mean"].append(float(jnp.std(gen["actor"]["mean"]["weight"])))
        assert float(jnp.max(jnp.abs(gen["actor"]["hidden_0"]["bias"]))) == 0.0
    for layer in stds:
        want = float(jnp.std(ref["actor"][layer]["weight"]))
        assert 0.6 * want < np.median(stds[layer]) < 1.5 * want, (layer, stds[layer], want)
    # the torch init does not: its mean layer is ~10x PPO's and more
    torch_gen = generate_params(hypernet_init(jax.random.PRNGKey(5), spec, "torch"), jnp.ones((8,)), spec)
    assert float(jnp.std(torch_gen["actor"]["mean"]["weight"])) > 10 * float(jnp.std(ref["actor"]["mean"]["weight"]))


def test_bad_init_and_rule_names_are_clear_errors():
    with pytest.raises(ValueError, match="hypernetwork init"):
        hypernet_init(jax.random.PRNGKey(0), HypernetSpec(target=TINY), "xavier")
    with pytest.raises(ValueError, match="hnet_init"):
        HNPPOConfig(hnet_init="xavier")
    with pytest.raises(ValueError, match="update_rule"):
        HNPPOConfig(update_rule="sgd")
    with pytest.raises(ValueError, match="head_ridge"):
        HNPPOConfig(head_ridge=0.0)
    with pytest.raises(ValueError, match="do not apply"):
        HNPPOConfig(update_rule="output", head_lr=1e-5)
    with pytest.raises(ValueError, match="hidden_lr must be > 0"):
        HNPPOConfig(hidden_lr=-1.0)


# ------------------------------------------------------------------------------------------ the solve


def test_solve_head_step_meets_every_active_row_and_is_minimum_norm():
    feats = jax.nn.relu(jax.random.normal(jax.random.PRNGKey(0), (5, 32)))
    active = jnp.array([True, True, True, False, False])
    desired = jax.random.normal(jax.random.PRNGKey(1), (5, 7))
    d_k, d_b, achieved = solve_head_step(feats, active, desired, ridge=1e-9)
    real = feats @ d_k + d_b
    np.testing.assert_allclose(np.asarray(real[:3]), np.asarray(desired[:3]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(achieved[:3]), np.asarray(real[:3]), atol=1e-4)
    # minimum norm: the step lies in the span of the active rows' augmented features
    aug = np.concatenate([np.asarray(feats[:3]), np.ones((3, 1))], 1)
    step = np.concatenate([np.asarray(d_k), np.asarray(d_b)[None]], 0)
    proj = aug.T @ np.linalg.lstsq(aug.T, step, rcond=None)[0]
    np.testing.assert_allclose(proj, step, atol=1e-4)
    g = np.asarray(jax.random.normal(jax.random.PRNGKey(2), (4, 4)))
    g = g @ g.T + np.eye(4)
    rhs = np.asarray(jax.random.normal(jax.random.PRNGKey(3), (4, 3)))
    np.testing.assert_allclose(np.asarray(spd_solve(jnp.asarray(g), jnp.asarray(rhs))), np.linalg.solve(g, rhs),
                               rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------------- the update rule


def _output_config(generated_critic=True, **kw):
    return HNPPOConfig(network=TINY, generated_critic=generated_critic, hypernet_hidden=(16, 16), max_tasks=3,
                       hnet_init="bias", update_rule="output", lr=1e-3, max_grad_norm=0.5, adam_flavor="torch",
                       **{"beta": 5.0, **kw})


@pytest.fixture(scope="module")
def output_rule():
    cfg = _output_config()
    step = jax.jit(make_update_step(cfg))
    start = jax.jit(lambda s, t, k: start_task(s, t, k, cfg))
    return cfg, step, start


@pytest.mark.slow
def test_output_rule_moves_the_generated_network_exactly_as_ppos_adam_moves_its_own(output_rule):
    cfg, step, start = output_rule
    state = start(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1))
    spec = cfg.hypernet_spec
    # PPO's own agent on the same starting network, loss and minibatches: same optimizer settings.
    ppo_cfg = PPOAgentConfig(network=TINY, lr=cfg.lr, max_grad_norm=cfg.max_grad_norm, adam_eps=cfg.adam_eps,
                             adam_flavor=cfg.adam_flavor, loss=cfg.loss)
    ppo_opt = make_ppo_optimizer(ppo_cfg)
    loss = make_ppo_loss(cfg.loss)
    params = task_params(state, 0, cfg)
    opt_state = ppo_opt.init(params)
    for i in range(3):
        batch = _batch(jax.random.PRNGKey(10 + i))
        state, m = step(state, batch)
        assert int(m["nonfinite"]) == 0
        grads = jax.grad(lambda p: loss(p[0], p[1], batch)[0])(params)
        updates, opt_state = ppo_opt.update(grads, opt_state, params)
        params = jax.tree_util.tree_map(jnp.add, params, updates)
        got = flatten_target({"actor": task_params(state, 0, cfg)[0], "critic": task_params(state, 0, cfg)[1]},
                             TINY, True)
        want = flatten_target({"actor": params[0], "critic": params[1]}, TINY, True)
        moved = float(jnp.max(jnp.abs(want - ppo_init_flat(jax.random.split(jax.random.PRNGKey(0))[0], spec))))
        assert moved > 1e-4  # it did move
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-5 * (i + 1))


def _two_tasks_then_the_third(cfg, step, start, batch_seed):
    """Three steps on task 0, three on task 1, then the start of task 2 (targets for 0 and 1 recorded)."""
    state = start(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1))
    for task in (0, 1):
        if task:
            state = start(state, task, jax.random.PRNGKey(1 + task))
        for i in range(3):
            state, _ = step(state, _batch(jax.random.PRNGKey(batch_seed + 10 * task + i)))
    return start(state, 2, jax.random.PRNGKey(3))


def test_output_rule_holds_earlier_tasks_and_learns_the_new_one(output_rule):
    cfg, step, start = output_rule
    state = _two_tasks_then_the_third(cfg, step, start, batch_seed=20)
    spec = cfg.hypernet_spec
    before = jax.vmap(lambda e: hypernet_apply(state.theta, e, spec))(state.embeddings)
    theta0 = state.theta
    for i in range(5):
        state, m = step(state, _batch(jax.random.PRNGKey(40 + i)))
        assert float(m["reg_loss"]) < 1e-8
    after = jax.vmap(lambda e: hypernet_apply(state.theta, e, spec))(state.embeddings)
    np.testing.assert_allclose(np.asarray(after[:2]), np.asarray(state.targets[:2]), atol=2e-5)
    np.testing.assert_allclose(np.asarray(after[:2]), np.asarray(before[:2]), atol=2e-5)
    assert float(jnp.max(jnp.abs(after[2] - before[2]))) > 1e-3  # the current task moved
    # hidden layers and embeddings fixed under this rule; the head carries the change
    np.testing.assert_array_equal(np.asarray(state.theta["hidden_0"]["kernel"]),
                                  np.asarray(theta0["hidden_0"]["kernel"]))
    assert float(jnp.max(jnp.abs(state.theta["head"]["kernel"] - theta0["head"]["kernel"]))) > 0


def test_output_rule_at_beta_0_holds_no_earlier_task():
    """beta = 0 under the output rule (the paper's regularizer-free ablation): the task start and every step
    realize the current task's change alone, so the earlier tasks' outputs leave their targets, while the
    current task gets the same generated network at its start (the previous task's) and moves."""
    held = _output_config(task_start="previous")
    free = _output_config(task_start="previous", beta=0.0)
    runs = {}
    for name, cfg in (("held", held), ("free", free)):
        step, start = jax.jit(make_update_step(cfg)), jax.jit(lambda st, t, k, c=cfg: start_task(st, t, k, c))
        state = _two_tasks_then_the_third(cfg, step, start, batch_seed=20)
        at_start = jax.vmap(lambda e: hypernet_apply(state.theta, e, cfg.hypernet_spec))(state.embeddings)
        for i in range(5):
            state, m = step(state, _batch(jax.random.PRNGKey(40 + i)))
        after = jax.vmap(lambda e: hypernet_apply(state.theta, e, cfg.hypernet_spec))(state.embeddings)
        runs[name] = (state, at_start, after, m)
    for name in ("held", "free"):  # task 2 starts at task 1's recorded network either way
        state, at_start, _, _ = runs[name]
        np.testing.assert_allclose(np.asarray(at_start[2]), np.asarray(state.targets[1]), atol=2e-5)
    state, at_start, after, m = runs["free"]
    drift = float(jnp.max(jnp.abs(after[:2] - state.targets[:2])))
    assert drift > 1e-3 and float(m["reg_loss"]) == 0.0
    assert float(jnp.max(jnp.abs(after[2] - at_start[2]))) > 1e-3
    state, _, after, _ = runs["held"]
    np.testing.assert_allclose(np.asarray(after[:2]), np.asarray(state.targets[:2]), atol=2e-5)


def test_output_rule_skips_a_nonfinite_step(output_rule):
    cfg, step, start = output_rule
    state = start(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1))
    bad = _batch(jax.random.PRNGKey(5))
    bad = dataclasses.replace(bad, advantages=bad.advantages.at[0].set(jnp.nan)) \
        if dataclasses.is_dataclass(bad) else bad._replace(advantages=bad.advantages.at[0].set(jnp.nan))
    new, m = step(state, bad)
    assert int(m["nonfinite"]) == 1 and int(new.skipped_steps) == 1
    np.testing.assert_array_equal(np.asarray(new.theta["head"]["kernel"]), np.asarray(state.theta["head"]["kernel"]))


def test_output_rule_with_a_fresh_critic_steps_the_critic():
    cfg = _output_config(generated_critic=False, critic_lr=1e-3)
    state = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg)
    new, m = jax.jit(make_update_step(cfg))(state, _batch(jax.random.PRNGKey(2)))
    assert int(m["nonfinite"]) == 0 and int(new.critic_opt_state.count) == 1
    assert float(jnp.max(jnp.abs(new.critic["value"]["weight"] - state.critic["value"]["weight"]))) > 0
    assert state.theta_opt_state.mu.shape == (cfg.hypernet_spec.n_outputs,)


def test_paced_rates_move_the_generated_network_at_ppos_pace_under_the_paper_rule():
    """Paper rule, bias init, per-group rates from ``paced_rates``: the first step moves each generated number
    by about the pace, as PPO's first Adam step moves each of its weights by its lr."""
    from hnppo_jax.hnppo import paced_rates

    base = HNPPOConfig(network=TINY, hypernet_hidden=(16, 16), max_tasks=3, hnet_init="bias", beta=0.0,
                       max_grad_norm=0.5, adam_flavor="optax", adam_eps=1e-12)
    theta = hnppo_init(jax.random.PRNGKey(0), base).theta
    pace = 1e-3
    cfg = dataclasses.replace(base, **paced_rates(theta, pace, base.hypernet_spec))
    assert cfg.head_lr < cfg.head_bias_lr == pace / 2
    state = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg)
    before = flatten_target({"actor": task_params(state, 0, cfg)[0], "critic": task_params(state, 0, cfg)[1]},
                            TINY, True)
    new, m = jax.jit(make_update_step(cfg))(state, _batch(jax.random.PRNGKey(2)))
    after = flatten_target({"actor": task_params(new, 0, cfg)[0], "critic": task_params(new, 0, cfg)[1]}, TINY, True)
    moved = np.abs(np.asarray(after - before))
    # PPO's first Adam step moves every weight with a nonzero gradient by its lr; here by ~pace (the features'
    # L1 norm varies a little per embedding around its mean).
    active = moved > 0
    assert active.mean() > 0.5
    assert 0.7 * pace < np.median(moved[active]) < 1.3 * pace
    # with one rate for all of theta (lr = pace, the reference) the head alone moves them (1 + ||h||_1)x more
    one_rate = dataclasses.replace(base, lr=pace)
    s1 = start_task(hnppo_init(jax.random.PRNGKey(0), one_rate), 0, jax.random.PRNGKey(1), one_rate)
    n1, _ = jax.jit(make_update_step(one_rate))(s1, _batch(jax.random.PRNGKey(2)))
    a1 = flatten_target({"actor": task_params(n1, 0, one_rate)[0], "critic": task_params(n1, 0, one_rate)[1]},
                        TINY, True)
    assert np.median(np.abs(np.asarray(a1 - before))[active]) > 2 * pace  # (1 + ||h||_1) x pace; 640 wide: ~100x


@pytest.mark.parametrize("argv,message", [(["--steps", "0"], "--steps must be >= 1"),
                                          (["--task", "0"], "--task must be in 1..5")])
def test_probe_interference_refuses_bad_flags(argv, message, capsys):
    from experiments.probes import interference as probe_interference

    with pytest.raises(SystemExit) as exc:
        probe_interference.main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_task_start_previous_starts_the_new_task_at_the_previous_tasks_network():
    cfg = _output_config(task_start="previous")
    step = jax.jit(make_update_step(cfg))
    start = jax.jit(lambda s, t, k: start_task(s, t, k, cfg))
    spec = cfg.hypernet_spec
    theta_before = start(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1)).theta
    state = _two_tasks_then_the_third(cfg, step, start, batch_seed=50)
    outs = jax.vmap(lambda e: hypernet_apply(state.theta, e, spec))(state.embeddings)
    np.testing.assert_allclose(np.asarray(outs[2]), np.asarray(state.targets[1]), atol=2e-5)  # task 2 = task 1
    np.testing.assert_allclose(np.asarray(outs[:2]), np.asarray(state.targets[:2]), atol=2e-5)  # both held
    assert float(jnp.max(jnp.abs(state.targets[1] - state.targets[0]))) > 1e-4  # they differ
    # task 0 has no previous task: its start leaves theta as it was
    first = start(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(first.theta["head"]["kernel"]), np.asarray(theta_before["head"]["kernel"]))
    with pytest.raises(ValueError, match="task_start"):
        HNPPOConfig(task_start="best")


def _check_partial_reset(cfg, reset_mask, what, transfer=None):
    """Three tasks under ``cfg``'s task start (``transfer``: the measured success a transfer-gated start
    is given): task 2's generated numbers are task 1's outside ``reset_mask(spec)`` and PPO's init inside
    it (zero biases and log-std, PPO's weight scale, not task 1's numbers); tasks 0 and 1 held."""
    from hnppo_jax.hypernet import ppo_init_flat

    step = jax.jit(make_update_step(cfg))
    start = jax.jit(lambda s, t, k: start_task(s, t, k, cfg, transfer=transfer))
    spec = cfg.hypernet_spec
    state = _two_tasks_then_the_third(cfg, step, start, batch_seed=50)
    outs = np.asarray(jax.vmap(lambda e: hypernet_apply(state.theta, e, spec))(state.embeddings))
    mask = np.asarray(reset_mask(spec))
    targets = np.asarray(state.targets)
    assert 0 < mask.sum() < mask.size, what
    np.testing.assert_allclose(outs[2][~mask], targets[1][~mask], atol=2e-5, err_msg=what)  # the rest: task 1's
    init = np.asarray(ppo_init_flat(jax.random.PRNGKey(3), spec))
    np.testing.assert_allclose(outs[2][mask & (init == 0)], 0.0, atol=2e-5, err_msg=what)  # the init's zeros
    weights = mask & (init != 0)
    assert np.std(outs[2][weights]) == pytest.approx(np.std(init[weights]), rel=0.3), what  # PPO's scale
    assert np.max(np.abs(outs[2][mask] - targets[1][mask])) > 1e-3, what  # not task 1's numbers
    np.testing.assert_allclose(outs[:2], targets[:2], atol=2e-5, err_msg=what)  # both earlier tasks held


def test_task_start_previous_output_reset_keeps_the_trunk_and_resets_the_output_layer():
    """The new task starts at the previous task's network except the actor's mean layer and log-std, which
    are PPO's init (mean weights of gain-0.01 scale, zero bias, the init log-std); earlier tasks held."""
    from hnppo_jax.hypernet import output_layer_mask

    _check_partial_reset(_output_config(task_start="previous-output-reset"), output_layer_mask, "output layer")


@pytest.mark.slow
def test_critic_start_reset_writes_ppos_initial_critic_and_keeps_the_previous_actor():
    """critic_start='reset' with the previous start: the new task's generated critic is PPO's initial critic
    (zero biases, PPO's weight scale), its actor exactly the previous task's; earlier tasks held. Settings
    that cannot reset a generated critic are refused."""
    from hnppo_jax.hypernet import critic_mask, output_layer_mask

    cfg = _output_config(task_start="previous", critic_start="reset")
    _check_partial_reset(cfg, critic_mask, "critic")
    assert not np.asarray(critic_mask(dataclasses.replace(cfg, critic_start="previous", generated_critic=False)
                                      .hypernet_spec)).any()
    # With the transfer-gated start the critic is reset whichever way the gate goes; the output layer only
    # when the previous network does not open the new door.
    gated = _output_config(task_start="transfer-gated", critic_start="reset", transfer_threshold=0.5)
    _check_partial_reset(gated, critic_mask, "gate keeps", transfer=0.9)
    _check_partial_reset(gated, lambda spec: critic_mask(spec) | output_layer_mask(spec), "gate resets",
                         transfer=0.1)
    for bad, message in (({"critic_start": "fresh"}, "critic_start must be one of"),
                         ({"generated_critic": False}, "without one"),
                         ({"task_start": "drawn"}, "not 'drawn'")):
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(cfg, **bad)


@pytest.mark.parametrize("critic_start", ["previous", "reset"])
def test_task_start_shrink_perturb_interpolates_the_actor_toward_a_fresh_init(critic_start):
    """previous-shrink-perturb: task 2's generated actor is start_keep * task 1's + (1 - start_keep) * the
    start's PPO init draw (every actor number); its critic task 1's (or the init with the critic reset);
    tasks 0 and 1 held. Keeps outside (0, 1) are refused."""
    from hnppo_jax.hypernet import critic_mask, ppo_init_flat

    cfg = _output_config(task_start="previous-shrink-perturb", start_keep=0.7, critic_start=critic_start)
    step = jax.jit(make_update_step(cfg))
    start = jax.jit(lambda s, t, k: start_task(s, t, k, cfg))
    spec = cfg.hypernet_spec
    state = _two_tasks_then_the_third(cfg, step, start, batch_seed=60)
    outs = np.asarray(jax.vmap(lambda e: hypernet_apply(state.theta, e, spec))(state.embeddings))
    targets = np.asarray(state.targets)
    # start_task's draw for the task started with PRNGKey(3) (its fold_in(critic_key, 1))
    fresh = np.asarray(ppo_init_flat(jax.random.fold_in(jax.random.split(jax.random.PRNGKey(3))[1], 1), spec))
    critic = np.asarray(critic_mask(spec))
    np.testing.assert_allclose(outs[2][~critic], 0.7 * targets[1][~critic] + 0.3 * fresh[~critic], atol=2e-5)
    np.testing.assert_allclose(outs[2][critic], (targets[1] if critic_start == "previous" else fresh)[critic],
                               atol=2e-5)
    assert np.max(np.abs(outs[2][~critic] - targets[1][~critic])) > 1e-3  # moved off task 1's actor
    np.testing.assert_allclose(outs[:2], targets[:2], atol=2e-5)
    for bad in (0.0, 1.0, True, -0.5):
        with pytest.raises(ValueError, match="start_keep"):
            dataclasses.replace(cfg, start_keep=bad)


@pytest.mark.slow
def test_a_start_from_an_earlier_source_writes_that_tasks_network():
    """source=0 at task 2 (TrainConfig.restart_source): the new task generates task 0's recorded network,
    not task 1's; both held. A source that is not an earlier task, or one with the drawn start, is refused."""
    cfg = _output_config(task_start="previous")
    step = jax.jit(make_update_step(cfg))
    spec = cfg.hypernet_spec
    for source, want in ((None, 1), (0, 0), (1, 1)):
        start = jax.jit(lambda s, t, k: start_task(s, t, k, cfg, source=source if t == 2 else None),
                        static_argnums=1)
        state = _two_tasks_then_the_third(cfg, step, start, batch_seed=70)
        outs = np.asarray(jax.vmap(lambda e: hypernet_apply(state.theta, e, spec))(state.embeddings))
        targets = np.asarray(state.targets)
        np.testing.assert_allclose(outs[2], targets[want], atol=2e-5, err_msg=str(source))
        np.testing.assert_allclose(outs[:2], targets[:2], atol=2e-5)
    assert np.max(np.abs(targets[0] - targets[1])) > 1e-3  # the two sources are different networks
    state = hnppo_init(jax.random.PRNGKey(0), cfg)
    for bad in (2, -1):
        with pytest.raises(ValueError, match="source must be an earlier task"):
            start_task(state, 2, jax.random.PRNGKey(1), cfg, source=bad)
    with pytest.raises(ValueError, match="'drawn' begins at none"):
        start_task(state, 2, jax.random.PRNGKey(1), dataclasses.replace(cfg, task_start="drawn"), source=0)


# ------------------------------------------------------------ the head session (one rollout's steps)


@pytest.mark.parametrize("generated_critic,task", [(True, 2), (False, 0)])
def test_a_head_session_gives_the_single_steps_numbers(generated_critic, task):
    """``open``, N steps, ``close`` (the trainer's path: the head written once per rollout) against N
    single steps of make_update_step (the head written at every step): the same generated networks of
    every slot, optimizer state, critic and metrics, within float32 rounding; at task 0 and at a task with
    two earlier tasks held."""
    from hnppo_jax.hnppo import make_head_session

    cfg = _output_config(generated_critic=generated_critic, critic_lr=None if generated_critic else 1e-3)
    step = jax.jit(make_update_step(cfg))
    start = jax.jit(lambda s, t, k: start_task(s, t, k, cfg))
    state = (_two_tasks_then_the_third(cfg, step, start, batch_seed=60) if task else
             start(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1)))
    open_session, session_step, close_session = (jax.jit(f) for f in make_head_session(cfg))
    batches = [_batch(jax.random.PRNGKey(80 + i)) for i in range(6)]
    single, session = state, open_session(state)
    for b in batches:
        single, m1 = step(single, b)
        session, m2 = session_step(session, b)
        for k in ("loss", "grad_norm", "reg_loss"):
            np.testing.assert_allclose(float(m2[k]), float(m1[k]), rtol=1e-4, atol=1e-7)
    summed = close_session(session)
    spec = cfg.hypernet_spec
    outs = lambda s: np.asarray(jax.vmap(lambda e: hypernet_apply(s.theta, e, spec))(s.embeddings))  # noqa: E731
    moved = np.max(np.abs(outs(single)[task] - outs(state)[task]))
    assert moved > 1e-3  # the steps did move the current task
    np.testing.assert_allclose(outs(summed), outs(single), atol=2e-5)
    np.testing.assert_allclose(np.asarray(session.outputs), outs(single), atol=2e-5)  # the session's tracking
    for a, b in zip(jax.tree_util.tree_leaves((summed.theta_opt_state, summed.critic)),
                    jax.tree_util.tree_leaves((single.theta_opt_state, single.critic))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    if task:
        np.testing.assert_allclose(outs(summed)[:2], np.asarray(state.targets[:2]), atol=2e-5)  # held


def test_a_head_session_skips_a_nonfinite_step_and_keeps_the_others():
    from hnppo_jax.hnppo import make_head_session

    cfg = _output_config()
    start = jax.jit(lambda s, t, k: start_task(s, t, k, cfg))
    state = start(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1))
    open_session, session_step, close_session = (jax.jit(f) for f in make_head_session(cfg))
    good = _batch(jax.random.PRNGKey(5))
    bad = dataclasses.replace(good, advantages=good.advantages.at[0].set(jnp.nan))
    s_good, _ = session_step(open_session(state), good)
    s_mixed, m = session_step(s_good, bad)
    assert int(m["nonfinite"]) == 1 and int(s_mixed.agent.skipped_steps) == 1
    np.testing.assert_array_equal(np.asarray(s_mixed.coef), np.asarray(s_good.coef))
    np.testing.assert_array_equal(np.asarray(close_session(s_mixed).theta["head"]["kernel"]),
                                  np.asarray(close_session(s_good).theta["head"]["kernel"]))
    assert np.all(np.isfinite(np.asarray(close_session(s_mixed).theta["head"]["kernel"])))
    with pytest.raises(ValueError, match="only for update_rule='output'"):
        make_head_session(dataclasses.replace(cfg, update_rule="paper"))
