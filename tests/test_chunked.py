"""The chunked hypernetwork (hypernet.ChunkedHyperNetwork): smaller than the six networks it generates,
the same function chunk by chunk, trained by the paper's regularized lookahead step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hnppo_jax.hypernet import HypernetSpec, count_params, hypernet_apply, hypernet_init, generate_params

COMPACT = HypernetSpec(hidden=(64, 64), chunk_size=256, chunk_embedding_dim=8)


def test_a_compact_hypernetwork_is_smaller_than_what_it_generates_and_computes_chunk_by_chunk():
    theta = hypernet_init(jax.random.PRNGKey(0), COMPACT)
    assert COMPACT.n_chunks == 43 and COMPACT.n_outputs == 10_829
    n = count_params(theta)
    assert n == 43 * 8 + (16 * 64 + 64) + (64 * 64 + 64) + (64 * 256 + 256) and n < 6 * 10_829  # ratio < 1
    e = jax.random.normal(jax.random.PRNGKey(1), (8,))
    out = hypernet_apply(theta, e, COMPACT)
    assert out.shape == (10_829,)
    # chunk k is the body on [e, c_k]
    k = 5
    x = jnp.concatenate([e, theta["chunk_embeddings"][k]])
    for i in range(2):
        x = jax.nn.relu(x @ theta[f"hidden_{i}"]["kernel"] + theta[f"hidden_{i}"]["bias"])
    chunk = x @ theta["head"]["kernel"] + theta["head"]["bias"]
    np.testing.assert_allclose(out[k * 256:(k + 1) * 256], chunk, rtol=1e-5, atol=1e-6)
    batch = hypernet_apply(theta, jnp.stack([e, 2 * e]), COMPACT)
    np.testing.assert_allclose(batch[0], out, rtol=1e-6)
    params = generate_params(theta, e, COMPACT)
    assert params["actor"]["mean"]["weight"].shape == (6, 64) and params["critic"]["value"]["bias"].shape == (1,)


@pytest.mark.slow
def test_the_paper_rule_trains_a_compact_hypernetwork_and_holds_an_earlier_task():
    """One regularized lookahead step at task 1 moves theta (chunk embeddings included) and the current
    embedding; with a large beta the step keeps task 0's generated network closer to its target than
    beta = 0 does."""
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, make_update_step, start_task
    from hnppo_jax.ppo import PPOBatch

    cfg = HNPPOConfig(hypernet_hidden=(64, 64), chunk_size=256, lr=1e-3, max_grad_norm=1.0, beta=100.0)
    state = start_task(start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg),
                       1, jax.random.PRNGKey(2), cfg)
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    batch = PPOBatch(obs=jax.random.normal(k[0], (64, 15)), actions=jax.random.normal(k[1], (64, 6)),
                     old_log_probs=jnp.full((64,), -8.0), old_values=jnp.zeros(64),
                     advantages=jax.random.normal(k[2], (64,)), returns=jax.random.normal(k[3], (64,)))
    drift = {}
    for beta in (0.0, 100.0):
        c = dataclasses.replace(cfg, beta=beta)
        step = jax.jit(make_update_step(c))
        s = state
        for _ in range(5):
            s, m = step(s, batch)
        assert int(m["nonfinite"]) == 0 and np.isfinite(float(m["loss"]))
        assert not np.allclose(s.theta["chunk_embeddings"], state.theta["chunk_embeddings"])
        assert not np.allclose(s.embeddings[1], state.embeddings[1])
        out0 = hypernet_apply(s.theta, s.embeddings[0], c.hypernet_spec)
        drift[beta] = float(jnp.sum((out0 - state.targets[0]) ** 2))
    assert drift[100.0] < drift[0.0]


@pytest.mark.parametrize("kwargs, message", [
    ({"update_rule": "output"}, "use update_rule='paper'"),
    ({"hnet_init": "bias"}, "takes hnet_init='torch'"),
    ({"task_start": "previous"}, "starts a task at an embedding"),
    ({"task_start": "previous-embedding", "critic_start": "reset"}, "needs a task start that writes"),
    ({"chunk_size": -1}, "chunk_size must be an int >= 0"),
])
def test_a_chunked_config_refuses_what_it_cannot_do(kwargs, message):
    from hnppo_jax.hnppo import HNPPOConfig

    with pytest.raises(ValueError, match=message):
        HNPPOConfig(**{"hypernet_hidden": (64, 64), "chunk_size": 256, **kwargs})
    with pytest.raises(ValueError, match="takes the torch or ppo-solve init"):
        hypernet_init(jax.random.PRNGKey(0), COMPACT, "hyperfan")


def test_the_cli_builds_a_compact_hn_ppo_and_the_report_counts_its_compression(capsys):
    from experiments import run_cl
    from hnppo_jax.footprint import kept_after_training

    parser = run_cl.build_parser()
    argv = ["--method", "hnppo", "--out", "x", "--protocol", "paper", "--update-rule", "paper", "--hnet-init", "torch",
            "--task-start", "drawn", "--chunk-size", "256", "--hypernet-hidden", "64,64"]
    config = run_cl.build_config(parser.parse_args(argv), parser)
    assert config.hnppo.hypernet_spec == dataclasses.replace(COMPACT, generated_critic=True)
    kept = kept_after_training(dataclasses.asdict(config), 6)
    assert kept["numbers"] == count_params(hypernet_init(jax.random.PRNGKey(0), COMPACT)) + 6 * 8
    assert kept["compression_ratio"] == pytest.approx(kept["numbers"] / (6 * 10_829)) and kept["compression_ratio"] < 1
    with pytest.raises(SystemExit):
        run_cl.build_config(parser.parse_args([*argv[:-4], "--chunk-size", "256", "--update-rule", "output"]), parser)
    assert "use update_rule='paper'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        run_cl.build_config(parser.parse_args(["--method", "ppo", "--out", "x", "--chunk-size", "8"]), parser)
    assert "apply to the hnppo methods" in capsys.readouterr().err


def test_bench_train_builds_the_compact_hypernetworks_config():
    from experiments.bench import train as bench_train

    args, config, peer = bench_train.parse(["--method", "hnppo", "--chunk-size", "256", "--hypernet-hidden", "64,64",
                                            "--no-brax"])
    spec = config.hnppo.hypernet_spec
    assert (spec.chunk_size, spec.hidden, config.hnppo.update_rule, config.protocol.name) == (256, (64, 64), "paper", "paper")
    assert peer.method == "ppo"


def test_the_previous_embedding_start_begins_a_task_at_the_previous_network_and_restarts_from_a_drawn_one():
    """task_start='previous-embedding' copies the previous (or the source) task's embedding, theta
    unchanged, so the new task generates exactly that task's network, chunked or dense; the first task has
    none before it and draws. adaptive-embedding restarts first at a drawn embedding, then at an earlier
    task's; the output rule, adaptive's output reset and its critic reset are refused."""
    from hnppo_jax import protocol as protocol_lib
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, start_task, task_params

    for spec_kwargs in ({"hypernet_hidden": (64, 64), "chunk_size": 256}, {"hypernet_hidden": (16,)}):
        cfg = HNPPOConfig(task_start="previous-embedding", **spec_kwargs)
        s0 = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg)
        drawn0 = start_task(hnppo_init(jax.random.PRNGKey(0), dataclasses.replace(cfg, task_start="drawn")), 0,
                            jax.random.PRNGKey(1), dataclasses.replace(cfg, task_start="drawn"))
        np.testing.assert_array_equal(s0.embeddings[0], drawn0.embeddings[0])  # task 0: drawn as 'drawn' draws
        # a trained-looking task 0: move its embedding, then start task 1 and task 2 from task 0
        s0 = s0.replace(embeddings=s0.embeddings.at[0].add(0.5))
        s1 = start_task(s0, 1, jax.random.PRNGKey(2), cfg)
        np.testing.assert_array_equal(s1.embeddings[1], s0.embeddings[0])
        assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), s1.theta, s0.theta))
        a1, c1 = task_params(s1, 1, cfg)
        a0, c0 = task_params(s1, 0, cfg)
        assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), (a1, c1), (a0, c0)))
        s1 = s1.replace(embeddings=s1.embeddings.at[1].add(-1.0))
        s2 = start_task(s1, 2, jax.random.PRNGKey(3), cfg, source=0)
        np.testing.assert_array_equal(s2.embeddings[2], s1.embeddings[0])
        np.testing.assert_array_equal(start_task(s1, 2, jax.random.PRNGKey(3), cfg).embeddings[2], s1.embeddings[1])
    with pytest.raises(ValueError, match="use update_rule='paper'"):
        HNPPOConfig(task_start="previous-embedding", update_rule="output", hnet_init="bias")
    proto = protocol_lib.ADAPTIVE_EMBEDDING
    assert proto.restart_plan("previous-embedding", 2, 1) == ("drawn", None)
    assert proto.restart_plan("previous-embedding", 2, 2) == ("previous-embedding", 0)
    proto.check_method("hnppo", "previous-embedding")
    with pytest.raises(ValueError, match="other than the task start 'drawn'"):
        proto.check_method("hnppo", "drawn")
    with pytest.raises(ValueError, match="only picks an embedding"):
        protocol_lib.ADAPTIVE.check_method("hnppo", "previous-embedding")
    with pytest.raises(ValueError, match="cannot take restart_start='drawn'"):
        proto.check_method("ppo-finetune", "previous")


def test_the_cli_takes_the_compact_network_under_adaptive_embedding(capsys):
    from experiments import run_cl

    parser = run_cl.build_parser()
    argv = ["--method", "hnppo", "--out", "x", "--preset", "compact", "--task-start", "previous-embedding",
            "--protocol", "adaptive-embedding"]
    config = run_cl.build_config(parser.parse_args(argv), parser)
    assert (config.protocol.name, config.hnppo.task_start, config.hnppo.critic_start) == (
        "adaptive-embedding", "previous-embedding", "previous")
    assert config.updates_per_task == (144, 144, 240, 192, 168, 168)
    with pytest.raises(SystemExit):  # adaptive's output reset and critic reset solve the output layer
        run_cl.build_config(parser.parse_args([*argv[:-1], "adaptive"]), parser)
    assert "needs a task start that writes" in capsys.readouterr().err


def test_ppo_solve_starts_the_first_task_at_ppo_init_and_leaves_later_starts_alone():
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, start_task, task_params
    from hnppo_jax.hypernet import ppo_init_flat
    from hnppo_jax.networks import flatten_target

    c = HNPPOConfig(generated_critic=False, hypernet_hidden=(64, 64), chunk_size=256, hnet_init="ppo-solve",
                    task_start="previous-embedding")
    spec = c.hypernet_spec
    init = hnppo_init(jax.random.PRNGKey(0), c)
    first = start_task(init, 0, jax.random.PRNGKey(1), c)
    actor, _ = task_params(first, 0, c)
    flat = flatten_target({"actor": actor}, c.network, False)
    # the draw start_task made is PPO's own initial actor, generated to within the solve's ridge
    wanted = ppo_init_flat(jax.random.fold_in(jax.random.split(jax.random.PRNGKey(1))[1], 2), spec)
    np.testing.assert_allclose(flat, wanted, atol=2e-4)
    untouched = hypernet_apply(init.theta, first.embeddings[0], spec)
    assert float(jnp.max(jnp.abs(untouched - wanted))) > 0.1  # the torch init alone is far from it
    # a restart of task 0 (from the state before the task) solves again, for its own draw
    again = start_task(init, 0, jax.random.PRNGKey(5), c)
    assert not np.allclose(again.theta["head"]["kernel"], first.theta["head"]["kernel"])
    # a later task's start leaves theta as it is
    later = start_task(first, 1, jax.random.PRNGKey(2), c)
    for a, b in zip(jax.tree_util.tree_leaves(later.theta), jax.tree_util.tree_leaves(first.theta)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kwargs, message", [
    ({"hypernet_hidden": (64, 64)}, "for a chunked hypernetwork"),
    ({"hypernet_hidden": (64, 16), "chunk_size": 256}, "fits 43 chunks through a head of 17 features"),
])
def test_ppo_solve_refuses_a_network_it_cannot_solve(kwargs, message):
    from hnppo_jax.hnppo import HNPPOConfig

    with pytest.raises(ValueError, match=message):
        HNPPOConfig(hnet_init="ppo-solve", task_start="previous-embedding", **kwargs)


def test_the_cli_refuses_ppo_solve_for_a_dense_hypernetwork_before_writing(tmp_path, capsys):
    from experiments import run_cl

    out = tmp_path / "x"
    with pytest.raises(SystemExit):
        run_cl.main(["--method", "hnppo", "--preset", "cpu", "--hnet-init", "ppo-solve", "--tasks", "0", "--out",
                     str(out)])
    assert "'ppo-solve' is for a chunked hypernetwork" in capsys.readouterr().err and not out.exists()


def test_a_base_vector_gives_a_chunked_network_the_bias_init_for_every_embedding():
    from hnppo_jax.footprint import kept_after_training
    from hnppo_jax.hypernet import ppo_init_flat

    spec = HypernetSpec(generated_critic=False, hidden=(64, 64), chunk_size=256, base_vector=True)
    theta = hypernet_init(jax.random.PRNGKey(0), spec, "bias")
    n = count_params(theta)
    assert theta["base"].shape == (5_580,)
    assert n == 22 * 8 + (16 * 64 + 64) + (64 * 64 + 64) + (64 * 256 + 256) + 5_580 and n < 6 * 5_580
    ppo = ppo_init_flat(jax.random.split(jax.random.PRNGKey(0))[1], spec)
    for k in (1, 2):  # the bias init's start, whatever the embedding
        np.testing.assert_array_equal(hypernet_apply(theta, jax.random.normal(jax.random.PRNGKey(k), (8,)), spec), ppo)
    kept = kept_after_training({"method": "hnppo-fc", "hnppo": {"hypernet_hidden": [64, 64], "chunk_size": 256,
                                                                 "base_vector": True}}, 6)
    assert kept["numbers"] == n + 6 * 8 and kept["numbers"] < 6 * 5_580


@pytest.mark.parametrize("kwargs, message", [
    ({"base_vector": True}, "base_vector is for a chunked hypernetwork"),
    ({"chunk_size": 256, "hnet_init": "bias"}, "'bias' with base_vector"),
])
def test_a_base_vector_and_its_init_refuse_what_they_cannot_do(kwargs, message):
    from hnppo_jax.hnppo import HNPPOConfig

    with pytest.raises(ValueError, match=message):
        HNPPOConfig(hypernet_hidden=(64, 64), task_start="previous-embedding", **kwargs)


def test_an_own_log_std_starts_at_ppos_init_at_every_start_trains_and_is_what_the_policy_reads():
    """own_log_std: the task's log std is its own vector, 0 at each start (a restart too), moved by the
    update step with the rest, and the actor that acts reads it in place of the generated one; the
    generated mean is unchanged."""
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, make_update_step, start_task, task_params
    from hnppo_jax.ppo import PPOBatch

    cfg = HNPPOConfig(generated_critic=False, hypernet_hidden=(64, 64), chunk_size=256, base_vector=True,
                      hnet_init="bias", task_start="previous-embedding", lr=1e-2, max_grad_norm=1.0, beta=5.0,
                      own_log_std=True)
    plain = dataclasses.replace(cfg, own_log_std=False)
    state = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg)
    np.testing.assert_array_equal(state.log_std, np.zeros(6))
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    # wide actions at low likelihood: the loss wants a larger std
    batch = PPOBatch(obs=jax.random.normal(k[0], (64, 15)), actions=3.0 * jax.random.normal(k[1], (64, 6)),
                     old_log_probs=jnp.full((64,), -30.0), old_values=jnp.zeros(64),
                     advantages=jnp.abs(jax.random.normal(k[2], (64,))), returns=jax.random.normal(k[3], (64,)))
    step = jax.jit(make_update_step(cfg))
    s = state
    for _ in range(3):
        s, m = step(s, batch)
    assert int(m["nonfinite"]) == 0 and float(jnp.min(jnp.abs(s.log_std))) > 0
    actor, _ = task_params(s, 0, cfg)
    generated, _ = task_params(s, 0, plain)
    np.testing.assert_array_equal(actor["log_std"], s.log_std)
    np.testing.assert_array_equal(actor["mean"]["weight"], generated["mean"]["weight"])
    assert not np.allclose(generated["log_std"], s.log_std)
    for task in (0, 1):  # a restart of the task and the next task both begin at PPO's std again
        again = start_task(s, task, jax.random.PRNGKey(5), cfg)
        np.testing.assert_array_equal(again.log_std, np.zeros(6))
        fresh = jax.tree_util.tree_leaves(start_task(state, task, jax.random.PRNGKey(5), cfg).log_std_opt_state)
        for a, b in zip(jax.tree_util.tree_leaves(again.log_std_opt_state), fresh):  # Adam restarted too
            np.testing.assert_array_equal(a, b)
    # without it the state keeps its structure (checkpoints of earlier studies load) and acts on the generated std
    assert start_task(hnppo_init(jax.random.PRNGKey(0), plain), 0, jax.random.PRNGKey(1), plain).log_std is None


@pytest.mark.parametrize("field, flag", [("own_log_std", "--own-log-std"), ("task_heads", "--task-heads")])
def test_an_option_of_the_tasks_own_is_refused_where_the_step_is_solved(capsys, field, flag):
    from experiments import run_cl
    from hnppo_jax.hnppo import HNPPOConfig

    with pytest.raises(ValueError, match=f"{field} needs update_rule='paper'"):
        HNPPOConfig(update_rule="output", **{field: True})
    with pytest.raises(ValueError, match=f"{field} must be a bool"):
        HNPPOConfig(**{field: 1})
    parser = run_cl.build_parser()
    base = ["--out", "x", "--tasks", "0-2", "--seeds", "1"]
    config = run_cl.build_config(parser.parse_args(
        ["--method", "hnppo-fc", "--preset", "compact-base", flag, *base]), parser)
    assert getattr(config.hnppo, field) and config.hnppo.chunk_size > 0
    for argv, message in ((["--method", "hnppo", "--preset", "cpu", flag], "needs update_rule='paper'"),
                          (["--method", "ppo", flag], "apply to the hnppo methods")):
        with pytest.raises(SystemExit):
            run_cl.build_config(parser.parse_args([*argv, *base]), parser)
        assert message in capsys.readouterr().err


def test_the_gated_embedding_start_copies_where_the_previous_network_transfers_and_draws_elsewhere():
    """task_start='embedding-gated' (H13): at or above the threshold the new task takes the previous (or the
    source) task's embedding, below it exactly the embedding 'drawn' draws with the same key; the first task
    draws whatever it is passed; the measured transfer is recorded, and it is required."""
    from hnppo_jax import protocol as protocol_lib
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, start_task

    cfg = HNPPOConfig(task_start="embedding-gated", transfer_threshold=0.9, hypernet_hidden=(64, 64), chunk_size=256)
    drawn_cfg = dataclasses.replace(cfg, task_start="drawn")
    s0 = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg, transfer=1.0)
    d0 = start_task(hnppo_init(jax.random.PRNGKey(0), drawn_cfg), 0, jax.random.PRNGKey(1), drawn_cfg)
    np.testing.assert_array_equal(s0.embeddings[0], d0.embeddings[0])
    assert float(s0.start_transfer) == -1.0 and d0.start_transfer is None
    s0 = s0.replace(embeddings=s0.embeddings.at[0].add(0.5))
    kept = start_task(s0, 1, jax.random.PRNGKey(2), cfg, transfer=0.9)
    np.testing.assert_array_equal(kept.embeddings[1], s0.embeddings[0])
    assert float(kept.start_transfer) == pytest.approx(0.9)
    drew = start_task(s0, 1, jax.random.PRNGKey(2), cfg, transfer=0.89)
    as_drawn = start_task(s0.replace(start_transfer=None), 1, jax.random.PRNGKey(2), drawn_cfg)
    np.testing.assert_array_equal(drew.embeddings[1], as_drawn.embeddings[1])
    assert not np.allclose(drew.embeddings[1], s0.embeddings[0])
    s1 = kept.replace(embeddings=kept.embeddings.at[1].add(-1.0))
    np.testing.assert_array_equal(start_task(s1, 2, jax.random.PRNGKey(3), cfg, transfer=1.0, source=0).embeddings[2],
                                  s1.embeddings[0])
    with pytest.raises(ValueError, match="needs the measured transfer"):
        start_task(s0, 1, jax.random.PRNGKey(2), cfg)
    with pytest.raises(ValueError, match="use update_rule='paper'"):
        HNPPOConfig(task_start="embedding-gated", update_rule="output", hnet_init="bias")
    with pytest.raises(ValueError, match="needs a task start that writes"):
        dataclasses.replace(cfg, critic_start="reset")
    # a restart cannot begin with a gated start the study's own task start does not record
    with pytest.raises(ValueError, match="only a gated task start records"):
        dataclasses.replace(protocol_lib.ADAPTIVE_EMBEDDING, restart_start="embedding-gated").check_method(
            "hnppo-fc", "previous-embedding")
    dataclasses.replace(protocol_lib.ADAPTIVE_EMBEDDING, restart_source="previous").check_method(
        "hnppo-fc", "embedding-gated")


def test_task_heads_start_at_ppos_init_train_are_kept_per_task_and_leave_the_penalty():
    """task_heads: each task's mean layer is its own row, at PPO's init at each start (a restart too), moved
    by the update step, read by that task's policy after later tasks start; the penalty does not hold the
    generated mean layer no policy reads, and holds the rest as before."""
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, make_update_step, start_task, task_params
    from hnppo_jax.hypernet import actor_mean_mask, hypernet_apply
    from hnppo_jax.networks import init_actor
    from hnppo_jax.ppo import PPOBatch
    from hnppo_jax.regularizer import output_regularizer

    cfg = HNPPOConfig(generated_critic=False, hypernet_hidden=(64, 64), chunk_size=256, base_vector=True,
                      hnet_init="bias", task_start="drawn", lr=1e-2, max_grad_norm=1.0, beta=5.0, task_heads=True)
    plain = dataclasses.replace(cfg, task_heads=False)
    state = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg)
    actor, _ = task_params(state, 0, cfg)
    assert float(jnp.max(jnp.abs(actor["mean"]["bias"]))) == 0.0
    # PPO's gain-0.01 orthogonal mean layer: entries of about 0.01 / 8, against the generated layer's
    assert 0 < float(jnp.std(actor["mean"]["weight"])) < 0.01
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    batch = PPOBatch(obs=jax.random.normal(k[0], (64, 15)), actions=jax.random.normal(k[1], (64, 6)),
                     old_log_probs=jnp.full((64,), -8.0), old_values=jnp.zeros(64),
                     advantages=jax.random.normal(k[2], (64,)), returns=jax.random.normal(k[3], (64,)))
    step = jax.jit(make_update_step(cfg))
    s = state
    for _ in range(3):
        s, m = step(s, batch)
    assert int(m["nonfinite"]) == 0
    trained, _ = task_params(s, 0, cfg)
    assert not np.allclose(trained["mean"]["weight"], actor["mean"]["weight"])
    generated, _ = task_params(s, 0, plain)
    np.testing.assert_array_equal(trained["hidden_0"]["weight"], generated["hidden_0"]["weight"])
    assert not np.allclose(trained["mean"]["weight"], generated["mean"]["weight"])
    # the next task gets a fresh head and task 0 keeps its trained one
    nxt = start_task(s, 1, jax.random.PRNGKey(5), cfg)
    np.testing.assert_array_equal(task_params(nxt, 0, cfg)[0]["mean"]["weight"], trained["mean"]["weight"])
    new_head = task_params(nxt, 1, cfg)[0]["mean"]
    assert float(jnp.max(jnp.abs(new_head["bias"]))) == 0.0 and float(jnp.std(new_head["weight"])) < 0.01
    # a restart of task 0 (the state before it) begins at PPO's init again, with Adam restarted
    again = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(7), cfg)
    ref = init_actor(jax.random.PRNGKey(0), cfg.network)["mean"]
    assert task_params(again, 0, cfg)[0]["mean"]["weight"].shape == ref["weight"].shape
    assert all(float(jnp.max(jnp.abs(a))) == 0.0 for a in jax.tree_util.tree_leaves(again.head_opt_state)
               if a.dtype != jnp.int32)
    # the penalty: moving only the generated mean layer costs nothing with task heads, and something without
    spec = cfg.hypernet_spec
    mean_entries = actor_mean_mask(spec)
    targets = jnp.where(mean_entries, nxt.targets + 1.0, nxt.targets)
    zero = jax.tree_util.tree_map(jnp.zeros_like, nxt.theta)
    held = output_regularizer(nxt.theta, zero, nxt.embeddings, targets, nxt.target_mask, nxt.task_id, 5.0, spec,
                              ~mean_entries)
    full = output_regularizer(nxt.theta, zero, nxt.embeddings, targets, nxt.target_mask, nxt.task_id, 5.0, spec)
    assert float(held) < 1e-6 < float(full)
    np.testing.assert_allclose(nxt.targets[0], hypernet_apply(s.theta, s.embeddings[0], spec), rtol=1e-6)
    # without it the state keeps its structure (earlier checkpoints load)
    assert start_task(hnppo_init(jax.random.PRNGKey(0), plain), 0, jax.random.PRNGKey(1), plain).heads is None


def test_task_heads_are_counted_in_the_footprint():
    """Six stored 64-to-6 mean layers beside the compact network: still below the six actors it stands for."""
    from experiments import run_cl
    from hnppo_jax.footprint import kept_after_training

    parser = run_cl.build_parser()
    base = ["--method", "hnppo-fc", "--preset", "compact-base", "--out", "x", "--tasks", "0-5", "--seeds", "1"]
    as_dict = lambda c: {"method": c.method, "hnppo": dataclasses.asdict(c.hnppo)}
    with_heads, without = (kept_after_training(as_dict(run_cl.build_config(parser.parse_args(argv), parser)), 6)
                           for argv in ([*base, "--task-heads"], base))
    assert with_heads["numbers"] - without["numbers"] == 6 * (6 * 64 + 6)
    assert with_heads["per_task"] - without["per_task"] == 6 * 64 + 6 and with_heads["compression_ratio"] < 1


def test_a_gate_that_keeps_copies_the_head_and_log_std_and_one_that_draws_starts_fresh():
    """Under task_heads an embedding-gated start that keeps the previous network copies its embedding, mean
    layer and (own_log_std) the log std it acts with, so the new task acts exactly as the previous one; a
    gate that draws gives PPO's init for both; previous-embedding copies as a keeping gate does."""
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, start_task, task_params

    cfg = HNPPOConfig(generated_critic=False, hypernet_hidden=(64, 64), chunk_size=256, base_vector=True,
                      hnet_init="bias", task_start="embedding-gated", transfer_threshold=0.9, lr=1e-2,
                      task_heads=True, own_log_std=True)
    state = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg, transfer=0.0)
    # stand in for a trained task 0: its own head and log std away from PPO's init
    heads = jax.tree_util.tree_map(lambda a: a.at[0].add(0.3), state.heads)
    state = state.replace(heads=heads, log_std=jnp.full_like(state.log_std, -0.7))
    prev, _ = task_params(state, 0, cfg)
    kept = start_task(state, 1, jax.random.PRNGKey(2), cfg, transfer=0.95)
    now, _ = task_params(kept, 1, cfg)
    for name in ("hidden_0", "mean"):
        np.testing.assert_allclose(now[name]["weight"], prev[name]["weight"], rtol=1e-6)
    np.testing.assert_array_equal(now["log_std"], prev["log_std"])
    drew = start_task(state, 1, jax.random.PRNGKey(2), cfg, transfer=0.5)
    fresh, _ = task_params(drew, 1, cfg)
    assert float(jnp.max(jnp.abs(fresh["mean"]["bias"]))) == 0.0 and float(jnp.max(jnp.abs(fresh["log_std"]))) == 0.0
    # (the bias init's zero head maps every embedding to the base vector, so the draw shows in the embedding)
    np.testing.assert_array_equal(kept.embeddings[1], state.embeddings[0])
    assert not np.allclose(drew.embeddings[1], state.embeddings[0])
    # task 0's own row is untouched either way
    np.testing.assert_array_equal(task_params(drew, 0, cfg)[0]["mean"]["weight"], prev["mean"]["weight"])
    copied = dataclasses.replace(cfg, task_start="previous-embedding")
    pe = start_task(state, 1, jax.random.PRNGKey(2), copied)
    np.testing.assert_allclose(task_params(pe, 1, copied)[0]["mean"]["bias"], prev["mean"]["bias"])
    # without task heads the own log std still starts at PPO's init at a copied start (H11's meaning)
    plain = dataclasses.replace(cfg, task_heads=False)
    s0 = start_task(hnppo_init(jax.random.PRNGKey(0), plain), 0, jax.random.PRNGKey(1), plain, transfer=0.0)
    s0 = s0.replace(log_std=jnp.full_like(s0.log_std, -0.7))
    assert float(jnp.max(jnp.abs(start_task(s0, 1, jax.random.PRNGKey(2), plain, transfer=0.95).log_std))) == 0.0


def test_a_head_reset_start_keeps_the_previous_trunk_and_starts_the_head_and_log_std_at_ppos_init():
    """previous-embedding-head-reset (H19): the new task's embedding is the previous task's (so its
    generated trunk and critic), its own mean layer and log std are those a drawn start gets (PPO's init,
    from the same key), not the previous task's; it needs task heads."""
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, start_task, task_params

    cfg = HNPPOConfig(generated_critic=False, hypernet_hidden=(64, 64), chunk_size=256, base_vector=True,
                      hnet_init="torch", task_start="previous-embedding-head-reset", lr=1e-2, task_heads=True,
                      own_log_std=True)
    state = start_task(hnppo_init(jax.random.PRNGKey(0), cfg), 0, jax.random.PRNGKey(1), cfg)
    heads = jax.tree_util.tree_map(lambda a: a.at[0].add(0.3), state.heads)
    state = state.replace(heads=heads, log_std=jnp.full_like(state.log_std, -0.7))
    prev, _ = task_params(state, 0, cfg)
    reset = start_task(state, 1, jax.random.PRNGKey(2), cfg)
    now, _ = task_params(reset, 1, cfg)
    np.testing.assert_array_equal(reset.embeddings[1], state.embeddings[0])
    np.testing.assert_allclose(now["hidden_0"]["weight"], prev["hidden_0"]["weight"], rtol=1e-6)
    drawn_cfg = dataclasses.replace(cfg, task_start="drawn")
    drew, _ = task_params(start_task(state, 1, jax.random.PRNGKey(2), drawn_cfg), 1, drawn_cfg)
    np.testing.assert_array_equal(now["mean"]["weight"], drew["mean"]["weight"])
    assert not np.allclose(now["mean"]["weight"], prev["mean"]["weight"])
    assert float(jnp.max(jnp.abs(now["log_std"]))) == 0.0 and float(jnp.max(jnp.abs(now["mean"]["bias"]))) == 0.0
    # a source other than the previous slot: that slot's embedding
    s1 = start_task(reset, 1, jax.random.PRNGKey(3), cfg)
    two = start_task(s1, 2, jax.random.PRNGKey(4), cfg, source=0)
    np.testing.assert_array_equal(two.embeddings[2], state.embeddings[0])
    with pytest.raises(ValueError, match="needs task_heads=True"):
        dataclasses.replace(cfg, task_heads=False)
