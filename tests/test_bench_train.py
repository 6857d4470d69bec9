"""experiments.bench.train: bad input fails before anything is compiled; one tiny end-to-end run.

The run is the smoke preset with plain PPO and no brax peer (brax's compile alone would double this
file's time); it compiles run_cl's programs once for the six tasks, the split's rollout and update, and
the chunk for three seeds.
"""

import dataclasses
import json
import math

import pytest

from experiments import run_cl
from experiments.bench import train as bench_train
from hnppo_jax.timing import machine_info

TINY = ["--preset", "smoke", "--method", "ppo", "--repeats", "1", "--no-brax"]

BAD = [
    (["--method", "sac"], "unknown method"),
    (["--preset", "huge"], "unknown preset"),
    (["--repeats", "0"], "--repeats must be positive"),
    (["--num-envs", "0"], "--num-envs must be positive"),
    (["--rollout-steps", "-4"], "--rollout-steps must be positive"),
    (["--eval-every", "0"], "--eval-every must be positive"),
    (["--eval-worlds", "0"], "--eval-worlds must be positive"),
    (["--seeds", "1"], "--seeds must be >= 2"),
    (["--brax-steps", "0"], "--brax-steps must be positive"),
    (["--brax-lr", "0"], "--brax-lr must be > 0"),
    (["--threads", "-1"], "--threads must be >= 0"),
    (["--backend", "tpu"], "invalid choice"),
    (["--num-envs", "x"], "invalid int value"),
    (["--minibatches", "3"], "does not divide into 3 minibatches"),  # TrainConfig's check, via build_config
    (["--method", "ppo", "--task-heads"], "apply to the hnppo methods"),
    (["--preset", "cpu", "--method", "hnppo-fc", "--task-heads"], "needs update_rule='paper'"),  # HNPPOConfig, via run_cl
]


@pytest.mark.parametrize("extra,message", BAD)
def test_bad_input_errors_before_compiling(monkeypatch, capsys, extra, message):
    monkeypatch.setattr(bench_train, "run", lambda *a, **k: pytest.fail("bad input reached the benchmark"))
    log = bench_train._compile_log()
    log.start()
    try:
        with pytest.raises(SystemExit) as exc:
            bench_train.main(TINY + extra)  # argparse: the last flag wins
    finally:
        events = log.stop()
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not [e for e in events if e[0] == bench_train.BACKEND_COMPILE]


def test_config_is_run_cls():
    """The benchmarked config is run_cl's for the same preset, method and overrides (budget aside)."""
    for method, extra in (("hnppo", []), ("ppo", ["--epochs", "2", "--eval-worlds", "7"])):
        _, config, peer = bench_train.parse(["--method", method, *extra])
        ref = run_cl.build_config(run_cl.build_parser().parse_args(
            ["--method", method, "--out", "x", "--preset", "cpu", *extra]), None)
        assert config.program_key() == ref.program_key()
        assert dataclasses.replace(config, updates_per_task=ref.updates_per_task) == ref
        assert peer.method == "ppo" and peer.batch_size == ref.batch_size and peer.epochs == ref.epochs


def test_the_compact_flags_reach_the_benchmarked_config_and_not_the_ppo_peer():
    """--own-log-std and --task-heads benchmark the configuration of the compact rows with heads
    (docs/runs/compact-fc-base-gated-heads-*): run_cl's config for the same flags, and a plain PPO peer."""
    flags = ["--preset", "compact-base", "--method", "hnppo-fc", "--own-log-std", "--task-heads"]
    _, config, peer = bench_train.parse(flags)
    ref = run_cl.build_config(run_cl.build_parser().parse_args(["--out", "x", *flags]), None)
    assert config.hnppo.own_log_std and config.hnppo.task_heads
    assert dataclasses.replace(config, updates_per_task=ref.updates_per_task) == ref
    assert peer.method == "ppo"


@pytest.mark.parametrize("num_envs,rollout,minibatches", [(128, 128, 16), (4, 16, 2), (3, 8, 4), (8, 4096, 256),
                                                          (5, 7, 35)])
def test_brax_batch_shape_matches_ours(num_envs, rollout, minibatches):
    s = bench_train.brax_batch_shape(num_envs, rollout, minibatches)
    trajectories = s["batch_size"] * s["num_minibatches"]
    assert s["num_minibatches"] == minibatches
    assert trajectories * s["unroll_length"] == num_envs * rollout  # env steps per update
    assert trajectories % num_envs == 0 and rollout % s["unroll_length"] == 0  # brax's requirement
    assert s["batch_size"] * s["unroll_length"] == num_envs * rollout // minibatches  # minibatch size
    if num_envs % minibatches == 0:
        assert s["unroll_length"] == rollout


POSITIVE = ("env_policy_steps_per_s", "train_policy_steps_per_s", "train_over_env", "compile_s",
            "compile_chunk_s", "rollout_s", "update_s", "eval_s_per_update", "iteration_s", "rollout_frac",
            "update_frac", "eval_frac", "chunk_s_per_update", "update_s_task0", "chunk_s_1_seed",
            "chunk_s_n_seeds", "wall_3_seeds_over_1", "wall_n_seeds_over_1", "compile_n_seeds_s",
            "six_task_wall_s", "cpu_backend_policy_steps_per_s", "raw_mujoco_policy_steps_per_s",
            "cpu_backend_over_raw", "rollout_over_cpu_backend",
            "cpu_backend_in_loop_policy_steps_per_s", "learn_batch_s", "learn_shuffle_s",
            "update_step_ms", "update_step_bytes", "machine_copy_gbps", "update_step_floor_ms",
            "update_step_over_floor", "update_step_min_bytes", "update_step_over_fused_floor", "ppo_update_step_ms",
            "update_step_over_ppo", "update_program_s", "update_program_over_pieces", "chunk_over_update_program",
            "train_over_env_in_loop")
REQUIRED = ("env_policy_steps_per_s", "train_policy_steps_per_s", "train_over_env", "compiles_for_six_tasks",
            "compile_s", "update_cost_task5_over_task0", "wall_3_seeds_over_1", "brax_policy_steps_per_s",
            "ours_over_brax", "rollout_s", "update_s", "eval_s_per_update", "rollout_frac", "update_frac",
            "eval_frac", "device", "platform", "num_envs", "rollout_steps", "epochs", "minibatches", "eval_every",
            "eval_worlds", "backend")


@pytest.mark.slow
def test_tiny_end_to_end(capsys):
    result = bench_train.main(TINY)
    lines = capsys.readouterr().out.strip().splitlines()
    out = json.loads(lines[-1])  # the last line is the JSON object
    assert out == json.loads(json.dumps(result))
    assert out["machine"] == json.loads(json.dumps(machine_info()))  # the figure names its machine
    assert len(lines) > 5  # human-readable lines before it
    for k in REQUIRED + POSITIVE + bench_train.PEER_KEYS:
        assert k in out, k
    for k in POSITIVE:
        assert isinstance(out[k], (int, float)) and math.isfinite(out[k]) and out[k] > 0, (k, out[k])
    assert (out["num_envs"], out["rollout_steps"], out["batch"], out["epochs"], out["minibatches"],
            out["eval_every"], out["eval_worlds"], out["method"]) == (4, 16, 64, 1, 2, 1, 2, "ppo")
    assert out["backend"] == "mujoco" and out["platform"] == "cpu"
    assert out["train_over_env"] == pytest.approx(out["train_policy_steps_per_s"] / out["env_policy_steps_per_s"],
                                                  rel=1e-2)
    # the rollout over the env alone timed beside it in one loop (not cpu_limits' figure, timed after)
    assert out["rollout_over_cpu_backend"] == pytest.approx(
        out["env_policy_steps_per_s"] / out["cpu_backend_in_loop_policy_steps_per_s"], rel=1e-2)
    assert out["rollout_frac"] + out["update_frac"] + out["eval_frac"] == pytest.approx(1.0, abs=1e-3)
    assert out["train_over_env_in_loop"] == pytest.approx(
        out["rollout_s"] / (out["chunk_s_per_update"] + out["eval_s_per_update"]), rel=1e-2)
    # the overhead's split: one update as one program against its pieces, and the chunk against it
    assert out["update_program_over_pieces"] == pytest.approx(
        out["update_program_s"] / (out["rollout_s"] + out["update_s"]), rel=5e-2)
    assert out["chunk_over_update_program"] == pytest.approx(out["chunk_s_per_update"] / out["update_program_s"],
                                                             rel=5e-2)
    # One compiled program serves the six tasks (and every per-task piece compiles once).
    assert out["compiles_for_six_tasks"] == 1
    assert set(out["compiles_by_program"].values()) == {1}
    assert set(out["jit_cache_sizes"].values()) == {1}
    assert sorted(out["train_policy_steps_per_s_by_task"]) == [str(t) for t in range(6)]
    assert all(v > 0 for v in out["train_policy_steps_per_s_by_task"].values())
    assert out["seeds_vmapped"] == 3 and out["compiles_n_seeds"] == 1  # one more program, for the new shape
    assert out["update_cost_task5_over_task0"] is None  # plain PPO: no regularizer
    assert out["update_step_no_lookahead_over_ppo"] is None and out["update_step_no_regularizer_over_ppo"] is None
    assert all(out[k] is None for k in bench_train.PEER_KEYS)  # --no-brax
    assert set(out["targets"]) == set(bench_train.TARGETS)
    assert out["targets"]["compiles_for_six_tasks"]["met"] is True


def test_step_traffic_counts_what_a_step_reads_and_computes_not_what_passes_through():
    import jax.numpy as jnp

    x, y, z = jnp.ones((10,)), jnp.ones((20,)), jnp.ones((30,))
    t = bench_train.step_traffic_bytes(lambda x, y, z: (x * 2.0, y), x, y, z)  # y passes through, z unused
    assert (t["read"], t["write"], t["total"]) == (40, 40, 80)
    assert t["passes"] == 80  # one multiply: reads x, writes the product
    two = bench_train.step_traffic_bytes(lambda x: (x * 2.0) + 1.0, x)
    assert two["passes"] == 160 and two["total"] == 80  # two passes; a fused step would move x in and out once


def test_the_output_rules_step_does_not_move_the_hypernetwork():
    """The trainer's HN-PPO step under the output rule (inside a head session) must move far less than
    theta: theta passes through untouched until the session closes."""
    import jax

    from hnppo_jax import train
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, start_task

    _, config, _ = bench_train.parse(["--method", "hnppo", "--preset", "smoke", "--update-rule", "output"])
    hc = config.hnppo
    assert hc.update_rule == "output"
    agent = train.make_agent(config)
    state = start_task(hnppo_init(jax.random.PRNGKey(0), hc), 0, jax.random.PRNGKey(1), hc)
    batch = bench_train._synthetic_minibatch(config, jax.random.PRNGKey(2))
    t = bench_train.step_traffic_bytes(agent.update, agent.open(state), batch)
    theta_bytes = sum(x.size * 4 for x in jax.tree_util.tree_leaves(state.theta))
    assert 0 < t["total"] < 0.1 * theta_bytes  # ~1.5 MB (every slot's outputs, targets, the sums) of ~29 MB
    assert isinstance(hc, HNPPOConfig)


@pytest.mark.slow
def test_the_paper_rules_step_is_timed_with_and_without_its_lookahead_and_regularizer():
    """phase_step times the paper rule's step beside the same step without the lookahead and without the
    regularizer (each over PPO's step, in one alternation); PPO has no such parts (test_tiny_end_to_end)."""
    import jax

    _, config, peer = bench_train.parse(["--method", "hnppo", "--preset", "smoke", "--update-rule", "paper"])
    state = bench_train.held_state(config, 5)  # five earlier tasks held, as phase_study leaves them
    study_res = {"states": {"agents_task5": jax.tree_util.tree_map(lambda x: x[None], state)}}
    res = bench_train.phase_step(config, peer, study_res, repeats=1, log=lambda *a: None)
    for k in ("update_step_over_ppo", "update_step_no_lookahead_over_ppo", "update_step_no_regularizer_over_ppo"):
        assert isinstance(res[k], float) and math.isfinite(res[k]) and res[k] > 0, (k, res[k])
