"""The study loop end to end on the smoke preset: results per method, reproducibility, resume, sharding, faults.

The six smoke studies are the session fixture ``runs`` (tests/conftest.py)."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from experiments import run_cl
from hnppo_jax import study as study_lib
from hnppo_jax.metrics import cl_metrics

from smoke_studies import METHODS, SMOKE, EXTRA, _run, _load, _numbers, _close, _seed_slice, OUTPUT_RULE, _copy_without_task_1


@pytest.mark.parametrize("method", METHODS)
def test_smoke_results(runs, method):
    _, outs = runs
    out = outs[method]
    r = _load(out)
    assert r["method"] == method and r["tasks"] == [0, 1] and r["seeds"] == [1, 2]
    R = np.asarray(r["accuracy_matrix"])
    assert R.shape == (2, 2, 2)
    assert np.all((R >= 0) & (R <= 1))
    for s in range(2):
        assert r["metrics"]["per_seed"][s] == pytest.approx(cl_metrics(R[s]))
        assert r["after_training_success"][s] == [R[s, 0, 0], R[s, 1, 1]]
    for k, v in r["metrics"]["mean"].items():
        assert v == pytest.approx(np.mean([d[k] for d in r["metrics"]["per_seed"]]))
    assert set(r["metrics"]["mean"]) == set(cl_metrics(R[0]))
    assert r["env_steps"] == 2 * 2 * 4 * 16  # 2 tasks x 2 updates x 4 envs x 16 steps
    assert len(r["curves"]) == 2 and len(r["curves"][0]["success"]) == 2
    assert r["curves"][1]["env_steps"] == [64, 128]
    assert np.asarray(r["nonfinite_updates"]).shape == (2, 2)
    assert np.asarray(r["nonfinite_resets"]).shape == (2, 2)
    assert r["wall_time_s"] > 0
    for f in ("curves.csv", "curves.png", "accuracy_matrix.png", "study.json",
              "checkpoints/after_task_0.progress.json", "checkpoints/after_task_1.progress.json"):
        assert (out / f).is_file(), f
    for f in ("checkpoints/after_task_0", "checkpoints/after_task_1"):  # orbax checkpoint folders
        assert (out / f / "_CHECKPOINT_METADATA").is_file(), f
    assert len((out / "curves.csv").read_text().strip().splitlines()) == 1 + 2 * 2 * 2
    timing = json.loads((out / "timing.json").read_text())  # where the wall time went (hnppo_jax/timing.py)
    phases = timing["phases"]
    assert {"setup", "task starts", "chunks", "evaluation", "R rows", "checkpoints", "outputs", "other"} <= set(phases)
    assert sum(p["s"] for p in phases.values()) == pytest.approx(timing["total_s"], abs=0.01)
    assert all(p["s"] >= 0 and 0 <= p["compile_s"] for n, p in phases.items() if n != "other")
    assert phases["chunks"]["s"] > 0 and (timing["tasks_done"], timing["resumed_after"]) == (2, None)
    assert "wall_time" not in json.dumps(timing) and "timing" not in r  # results.json keeps what a rerun repeats
    # what it ran on: a rerun reproduces the numbers on a machine of the same kind
    assert timing["machine"]["versions"]["jax"] == jax.__version__ and timing["machine"]["cores"] >= 1
    assert isinstance(timing["machine"]["cpu"], str) and isinstance(timing["machine"]["vector_extensions"], list)


def test_seeds_differ_from_one_compile(runs):
    _, outs = runs
    for m in METHODS:
        r = _load(outs[m])
        # Success rates of a 2-update smoke run are usually all 0; the continuous companions must differ.
        d = np.asarray(r["distance_matrix"])
        assert d.shape == (2, 2, 2) and not np.allclose(d[0], d[1]), m
        assert r["curves"][0]["reward"][0] != r["curves"][0]["reward"][1], m
    # One chunk program per agent kind, traced once for both tasks and both seeds (task id is data).
    kinds = {}
    for m in METHODS:
        cfg = run_cl.build_config(run_cl.build_parser().parse_args(
            ["--method", m, "--out", "x", *SMOKE, *EXTRA.get(m, [])]), None)
        kinds[cfg.program_key()] = study_lib.chunk_program(cfg.program_key())
    assert len(kinds) == 3  # ppo (ppo, ppo-finetune, ppo-stored), hnppo (hnppo, hnppo-fresh), hnppo-fc
    for key, prog in kinds.items():
        # the plain-PPO program is traced once per agent state: a new agent, and one with its stored copies
        assert prog._cache_size() == (2 if key.method == "ppo" else 1), key.method
    cfg = run_cl.build_config(run_cl.build_parser().parse_args(["--method", "ppo", "--out", "x", *SMOKE]), None)
    assert study_lib.eval_program(cfg.env, cfg.eval_worlds, cfg.eval_seed)._cache_size() == 1


def test_seeds_sharded_over_processes_and_devices_give_the_unsharded_numbers(runs, tmp_path):
    """The fixture's ppo study with seeds 1,2,3,4 sharded over 4 devices: 2 processes (jax.distributed on
    127.0.0.1, gloo collectives), each with 2 forced CPU devices. Seeds 1 and 2 give the fixture's unsharded
    2-seed numbers (float32 rounding aside: XLA sums a different number of seeds per program), and the study
    is written once, whole."""
    import os
    import socket
    import subprocess
    import sys

    _, outs = runs
    ref = _load(outs["ppo"])
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    out = tmp_path / "multi"
    argv = [sys.executable, "-m", "experiments.run_cl", "--method", "ppo", *SMOKE, "--seeds", "1,2,3,4",
            "--devices", "4", "--out", str(out)]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_FLAGS", "HNPPO_"))}
    env.update(XLA_FLAGS="--xla_force_host_platform_device_count=2", HNPPO_COORDINATOR=f"127.0.0.1:{port}",
               HNPPO_NUM_PROCESSES="2")
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env={**env, "HNPPO_PROCESS_ID": str(i)}) for i in range(2)]
    logs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], logs
    sharded = _load(out)
    assert sharded["seeds"] == [1, 2, 3, 4] and np.asarray(sharded["accuracy_matrix"]).shape == (4, 2, 2)
    _close(_seed_slice(ref, [0, 1]), _seed_slice(sharded, [0, 1]))
    assert _seed_slice(sharded, [2])["distance_matrix"] != _seed_slice(sharded, [0])["distance_matrix"]
    assert len(list((out / "checkpoints").glob("*.progress.json"))) == 2


def test_only_the_writer_process_writes(runs, tmp_path, monkeypatch):
    """A process other than process 0 runs the whole study and gets its results, but writes no file."""
    monkeypatch.setattr(study_lib, "is_writer", lambda: False)
    out = tmp_path / "not-mine"
    r = _run(out, "ppo")
    assert not out.exists()
    assert _numbers(json.loads(json.dumps(r))) == _numbers(_load(runs[1]["ppo"]))


@pytest.mark.slow
def test_output_rule_study_holds_the_first_task(tmp_path):
    """The output update rule end to end: after task 1, task 0's deterministic evaluation is unchanged."""
    out = tmp_path / "out-rule"
    _run(out, "hnppo", *OUTPUT_RULE)
    r = _load(out)
    assert r["config"]["hnppo"]["update_rule"] == "output" and np.sum(r["nonfinite_updates"]) == 0
    # the deterministic policy's final hook-to-handle distance, [seeds, after task i, on task j]
    dist = np.asarray(r["distance_matrix"])
    np.testing.assert_allclose(dist[:, 1, 0], dist[:, 0, 0], rtol=1e-4)
    assert np.all(dist[:, 0, 0] > 0) and not np.allclose(dist[:, 0, 1], dist[:, 1, 1], rtol=1e-4)


def test_same_seed_twice_identical(runs):
    root, outs = runs
    again = root / "hnppo-again"
    _run(again, "hnppo")
    assert _numbers(_load(again)) == _numbers(_load(outs["hnppo"]))


@pytest.mark.parametrize("method", ["hnppo", "ppo", "ppo-stored"])
def test_resume_equals_uninterrupted(runs, method):
    root, outs = runs
    out = root / f"{method}-resumed"
    res = _run(out, method, "--stop-after-task", "0")
    assert res["stopped"] and not (out / "results.json").exists()
    assert (out / "checkpoints/after_task_0/_CHECKPOINT_METADATA").is_file()
    assert not (out / "checkpoints/after_task_1").exists()
    _run(out, method, "--resume")
    assert _numbers(_load(out)) == _numbers(_load(outs[method]))


@pytest.mark.slow
def test_make_train_task_one_program_for_every_task():
    """The whole-task function: one lax.scan, jitted once, reused for two task ids, seeds vmapped."""
    import jax

    from door_mjx.env import EnvConfig
    from hnppo_jax.hnppo import HNPPOConfig
    from hnppo_jax.train import TrainConfig, make_agent, make_train_task

    cfg = TrainConfig(method="hnppo-fc", env=EnvConfig(episode_length=8, backend="mujoco"),
                      hnppo=HNPPOConfig(hypernet_hidden=(16, 16)), num_envs=4, rollout_steps=8,
                      updates_per_task=2, epochs=1, minibatches=2, eval_every=1, eval_worlds=2)
    train_task = jax.jit(jax.vmap(make_train_task(cfg), in_axes=(0, None, 0)))
    agent = make_agent(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    states = jax.vmap(agent.init)(keys)
    s1, m1 = train_task(states, 0, keys)
    s2, m2 = train_task(s1, 1, keys)
    assert train_task._cache_size() == 1  # the task id is data: no recompile for task 1
    assert np.asarray(m1["eval"]["success"]).shape == (2, 2)  # [seeds, evaluation periods]
    emb0, emb1 = np.asarray(s1.embeddings), np.asarray(s2.embeddings)
    np.testing.assert_array_equal(emb1[:, 0], emb0[:, 0])  # task 1 never moves task 0's embedding
    assert not np.allclose(emb1[:, 1], emb0[:, 1])  # ... and trains its own
    assert not np.allclose(np.asarray(m1["train"]["loss"])[0], np.asarray(m1["train"]["loss"])[1])  # seeds differ


@pytest.mark.slow
def test_rollout_and_learn_compose_to_the_chunk():
    """make_rollout + make_learn (+ rollout_metrics), composed by hand, give make_train_chunk's numbers."""
    import jax

    from door_mjx.env import DoorEnv, EnvConfig
    from hnppo_jax import train
    from hnppo_jax.hnppo import HNPPOConfig

    cfg = train.TrainConfig(method="hnppo", env=EnvConfig(episode_length=8, backend="mujoco"),
                            hnppo=HNPPOConfig(hypernet_hidden=(16, 16)), num_envs=4, rollout_steps=8,
                            updates_per_task=2, epochs=2, minibatches=2, eval_every=2, eval_worlds=2)
    env = DoorEnv(cfg.env)
    agent = train.make_agent(cfg)
    key = jax.random.PRNGKey(3)
    begin = train.make_begin_task(cfg, env)
    carry0 = jax.jit(lambda k: begin(agent.init(k), 1, 1, k))(key)  # one compile, not ~40 op-by-op ones
    rollout, learn = train.make_rollout(cfg, env), train.make_learn(cfg)

    @jax.jit
    def by_hand(carry, slot, task_id):
        actor, critic = agent.params(carry.agent, slot)
        carry, traj = rollout(carry, actor, critic, task_id)
        key, k_learn = jax.random.split(carry.key)
        agent_state, m = learn(carry.agent, traj, critic, k_learn)
        return carry.replace(agent=agent_state, key=key), {**m, **train.rollout_metrics(traj)}

    carry, ms = carry0, []
    for _ in range(cfg.eval_every):
        carry, m = by_hand(carry, 1, 1)
        ms.append(m)
    ref_carry, ref_m = jax.jit(train.make_train_chunk(cfg, env))(carry0, 1, 1)
    assert set(ref_m) == set(ms[0])
    for k in ref_m:
        np.testing.assert_allclose(np.asarray(ref_m[k]), np.stack([np.asarray(m[k]) for m in ms]), rtol=1e-6,
                                   atol=1e-7, err_msg=k)
    for a, b in zip(jax.tree_util.tree_leaves(ref_carry), jax.tree_util.tree_leaves(carry)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


@pytest.mark.slow
def test_correlated_exploration_noise():
    """noise_correlation=rho: the rollout's noise (action - mean) / std is N(0, 1) with lag-1 correlation rho
    within episodes; rho=0 keeps the independent draw (and no noise state in the carry)."""
    import jax

    from door_mjx.env import DoorEnv, EnvConfig
    from hnppo_jax import train
    from hnppo_jax.networks import actor_apply

    base = train.TrainConfig(method="ppo", env=EnvConfig(episode_length=16, backend="mujoco"), num_envs=8,
                             rollout_steps=64, updates_per_task=1, epochs=1, minibatches=1, eval_every=1)
    env = DoorEnv(base.env)
    key = jax.random.PRNGKey(0)
    # rho = 0 (every study's default path, run by the other tests) carries no noise state. Whether the carry
    # holds one is its structure: traced (eval_shape), not run. Run op by op, the two task starts cost ~30
    # small compiles (each orthogonal init's fori_loop is a new program), so the rho > 0 start is jitted.
    begin0 = train.make_begin_task(base, env)
    assert jax.eval_shape(lambda k: begin0(train.make_agent(base).init(k), 0, 0, k), key).noise is None
    for rho in (0.9,):
        cfg = dataclasses.replace(base, noise_correlation=rho)
        agent = train.make_agent(cfg)
        begin = train.make_begin_task(cfg, env)
        carry = jax.jit(lambda k: begin(agent.init(k), 0, 0, k))(key)
        assert carry.noise is not None
        actor, critic = agent.params(carry.agent, 0)
        carry, traj = jax.jit(train.make_rollout(cfg, env))(carry, actor, critic, 0)
        mean, log_std = actor_apply(actor, traj.obs)
        eps = np.asarray((traj.action - mean) / np.exp(log_std))  # [steps, envs, 6]
        same_episode = np.asarray(traj.done[:-1] == 0)  # step t and t+1 in one episode
        a, b = eps[:-1][same_episode], eps[1:][same_episode]
        corr = float(np.mean(a * b) / np.sqrt(np.mean(a * a) * np.mean(b * b)))
        assert abs(corr - rho) < 0.1, (rho, corr)
        assert abs(float(np.var(eps)) - 1.0) < 0.35, (rho, np.var(eps))
    for bad in (1.0, -0.1, True, float("nan")):
        with pytest.raises(ValueError, match="noise_correlation"):
            dataclasses.replace(base, noise_correlation=bad)


def test_run_study_as_a_library_call(runs, tmp_path, monkeypatch):
    """hnppo_jax.study.run_study, without a folder, returns the numbers the CLI wrote, writes nothing, and
    reports every chunk and task to on_progress."""
    from hnppo_jax.study import run_study

    _, outs = runs
    cli = _load(outs["hnppo"])
    parser = run_cl.build_parser()
    config = run_cl.build_config(parser.parse_args(["--method", "hnppo", "--out", "x", *SMOKE]), parser)
    events = []
    monkeypatch.chdir(tmp_path)
    got = run_study(config, (0, 1), (1, 2), on_progress=events.append)
    assert list(tmp_path.iterdir()) == []
    numbers = ("accuracy_matrix", "door_angle_matrix", "distance_matrix", "metrics", "after_training_success",
               "curves", "env_steps", "env_steps_per_task", "nonfinite_updates", "nonfinite_resets")
    for k in numbers:
        assert got[k] == cli[k], k
    assert got["config"] == cli["config"] and got["method"] == "hnppo" and got["per_task_eval"] == "current"
    chunks = [e for e in events if e["kind"] == "chunk"]
    tasks = [e for e in events if e["kind"] == "task"]
    assert len(chunks) == 2 * config.chunks(0) and [e["task"] for e in tasks] == [0, 1]
    assert tasks[1]["row"] == np.asarray(cli["accuracy_matrix"])[:, 1, :].tolist()
    assert chunks[-1]["success"] == [c[-1] for c in cli["curves"][1]["success"]]
    for bad, message in (({"per_task_eval": "mine"}, "per_task_eval"), ({"resume": True}, "needs the study's folder")):
        with pytest.raises(ValueError, match=message):
            run_study(config, (0, 1), (1, 2), **bad)
    with pytest.raises(ValueError, match="at least one task"):
        run_study(config, (), (1,))


def test_resume_skips_a_damaged_checkpoint_and_refuses_when_none_loads(runs, capsys):
    """A cut checkpoint (the files halved) is skipped: the study goes on from the one before and ends with the
    uninterrupted numbers; with every checkpoint cut, --resume stops with a one-line error."""
    import shutil

    root, outs = runs
    out = root / "ppo-damaged"
    shutil.copytree(outs["ppo"], out)
    (out / "results.json").unlink()

    def cut(ck):
        for f in ck.rglob("*"):
            if f.is_file() and f.stat().st_size > 8:
                f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])

    cut(out / "checkpoints" / "after_task_1")
    _run(out, "ppo", "--resume")
    assert _numbers(_load(out)) == _numbers(_load(outs["ppo"]))
    cut(out / "checkpoints" / "after_task_0")
    cut(out / "checkpoints" / "after_task_1")
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    with pytest.raises(SystemExit) as exc:
        _run(out, "ppo", "--resume")
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "no checkpoint of" in err and "after_task_1" in err and "after_task_0" in err and "Traceback" not in err
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before


def test_full_disk_ends_with_a_message_and_resume_continues(runs, capsys, monkeypatch):
    """ENOSPC while the task-1 checkpoint is written, then while results.json is written: each ends the run with
    one line naming the file, the intact checkpoint and --resume, leaves no partial file, and a --resume after
    space is freed ends with the uninterrupted numbers."""
    import errno
    from pathlib import Path

    root, outs = runs
    out = root / "ppo-full-disk"
    _copy_without_task_1(outs["ppo"], out)
    def task_0_files():
        return {p: p.read_bytes() for p in (out / "checkpoints").rglob("*") if p.is_file() and "after_task_0" in str(p)}

    first = task_0_files()
    real_write_text = Path.write_text

    def disk_full_at(name):
        def write_text(self, *a, **k):
            if self.name == name:
                raise OSError(errno.ENOSPC, "No space left on device", str(self))
            return real_write_text(self, *a, **k)
        monkeypatch.setattr(Path, "write_text", write_text)

    for name, what in (("after_task_1.progress.tmp", "checkpoint"), ("results.json.tmp", "outputs")):
        disk_full_at(name)
        with pytest.raises(SystemExit) as exc:
            _run(out, "ppo", "--resume")
        assert exc.value.code == 1
        err = capsys.readouterr().err
        assert f"writing {'the ' if what == 'outputs' else ''}{what}" in err and "No space left on device (ENOSPC)" in err
        assert "after_task_0" in err if what == "checkpoint" else "after_task_1" in err
        assert "free space and rerun the same command with --resume" in err and "Traceback" not in err
        assert not [p for p in out.rglob("*") if ".tmp" in p.name or "orbax-checkpoint-tmp" in p.name]
        assert not (out / "results.json").exists()
        assert task_0_files() == first
        assert (out / "checkpoints" / "after_task_1").is_dir() == (what == "outputs")
        monkeypatch.undo()
    stale = [out / "checkpoints" / "after_task_1.orbax-checkpoint-tmp-99", out / "results.json.tmp"]
    stale[0].mkdir()
    stale[1].write_text("{")  # what a SIGKILL leaves: removed on --resume
    _run(out, "ppo", "--resume")
    assert _numbers(_load(out)) == _numbers(_load(outs["ppo"]))
    assert not any(p.exists() for p in stale)


def test_resume_skips_a_foreign_or_nonfinite_checkpoint(runs, capsys):
    """A task-1 checkpoint of the same shape from another study (ppo-finetune's), then one with a NaN in its
    parameters: each is skipped, and the study goes on from task 0 to the uninterrupted numbers (reusing
    either would change them)."""
    import shutil

    import jax
    import jax.numpy as jnp

    root, outs = runs
    assert _load(outs["ppo"])["distance_matrix"] != _load(outs["ppo-finetune"])["distance_matrix"]
    out = root / "ppo-foreign"
    _copy_without_task_1(outs["ppo"], out)
    ck = out / "checkpoints" / "after_task_1"
    shutil.copytree(outs["ppo-finetune"] / "checkpoints" / "after_task_1", ck)
    shutil.copyfile(study_lib.progress_path(outs["ppo-finetune"] / "checkpoints" / "after_task_1"),
                    study_lib.progress_path(ck))
    loud = ["--method", "ppo", "--out", str(out), *[a for a in SMOKE if a != "--quiet"], "--resume"]
    run_cl.main(loud)
    assert "after_task_1 could not be loaded (ValueError: it was written by another study" in capsys.readouterr().out
    assert _numbers(_load(out)) == _numbers(_load(outs["ppo"]))

    (out / "results.json").unlink()
    parser = run_cl.build_parser()
    config = run_cl.build_config(parser.parse_args(["--method", "ppo", "--out", "x", *SMOKE]), parser)
    progs = study_lib.agent_programs(config)
    template = progs["init"](jnp.asarray([1, 2], jnp.uint32))
    agents, actors, progress = study_lib.load_checkpoint(ck, template, progs["actor"](template, 0))
    leaves, treedef = jax.tree_util.tree_flatten(agents)
    i = next(k for k, x in enumerate(leaves) if jnp.issubdtype(x.dtype, jnp.floating))
    leaves[i] = leaves[i].at[(0,) * leaves[i].ndim].set(jnp.nan)
    study_lib.save_checkpoint(ck, jax.tree_util.tree_unflatten(treedef, leaves), actors, progress)
    run_cl.main(loud)
    assert "after_task_1 could not be loaded (ValueError: it holds non-finite parameters)" in capsys.readouterr().out
    assert _numbers(_load(out)) == _numbers(_load(outs["ppo"]))


def test_nonfinite_learner_state_is_rolled_back_for_that_seed_only(runs, monkeypatch):
    """NaN written into seed 1's parameters and its envs' velocities before the second chunk of task 0: the
    envs restart (counted in nonfinite_resets), the parameters are restored from before the chunk (counted in
    nonfinite_rollbacks, the evaluation repeats the first chunk's), and seed 2 ends with the numbers of the
    study nobody touched."""
    import jax
    import jax.numpy as jnp

    _, outs = runs
    clean = _load(outs["ppo"])
    parser = run_cl.build_parser()
    config = run_cl.build_config(parser.parse_args(["--method", "ppo", "--out", "x", *SMOKE]), parser)
    assert config.chunks(0) >= 2
    real = study_lib.chunk_program(config.program_key())
    calls = []

    def poisoned(carry, slot, task):
        calls.append(task)
        if len(calls) == 2:
            nan_seed0 = lambda x: x.at[0].set(jnp.nan) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
            data = carry.env_state.data
            carry = carry.replace(agent=jax.tree_util.tree_map(nan_seed0, carry.agent),
                                  env_state=carry.env_state.replace(data=data.replace(qvel=nan_seed0(data.qvel))))
        return real(carry, slot, task)

    monkeypatch.setattr(study_lib, "chunk_program", lambda key: poisoned)
    got = study_lib.run_study(config, (0, 1), (1, 2))
    assert got["nonfinite_rollbacks"] == [[1, 0], [0, 0]]
    assert got["nonfinite_resets"][0][0] >= 1 and got["nonfinite_resets"][0][1] == clean["nonfinite_resets"][0][1]
    c0 = got["curves"][0]
    assert c0["success"][0][1] == c0["success"][0][0] and c0["distance"][0][1] == c0["distance"][0][0]
    assert np.all(np.isfinite(got["accuracy_matrix"])) and np.all(np.isfinite(got["distance_matrix"]))
    for k in ("accuracy_matrix", "distance_matrix", "door_angle_matrix", "after_training_success"):
        assert got[k][1] == clean[k][1], k
    assert [c["distance"][1] for c in got["curves"]] == [c["distance"][1] for c in clean["curves"]]


def test_select_seeds_takes_each_seeds_slice_from_the_chosen_tree():
    import jax.numpy as jnp

    a = {"w": jnp.arange(6.0).reshape(3, 2), "n": None, "k": jnp.array([1, 2, 3], jnp.uint32)}
    b = {"w": -jnp.arange(6.0).reshape(3, 2), "n": None, "k": jnp.array([7, 8, 9], jnp.uint32)}
    got = study_lib.select_seeds(jnp.array([True, False, True]), a, b)
    np.testing.assert_array_equal(got["w"], [[0, 1], [-2, -3], [4, 5]])
    np.testing.assert_array_equal(got["k"], [1, 8, 3])
    assert got["n"] is None


def test_a_checkpoint_from_before_an_off_option_s_state_field_loads_and_a_missing_array_does_not():
    """A state field added later with its option off (None) is absent from older checkpoints: it loads as
    None; an absent field that holds an array in the template is still an error."""
    import jax.numpy as jnp
    from flax import serialization, struct

    from hnppo_jax.study import _absent_as_none

    @struct.dataclass
    class State:
        theta: jnp.ndarray
        heads: object = None

    template = State(theta=jnp.zeros(3))
    saved = {"theta": jnp.ones(3)}
    with pytest.raises(ValueError, match="Missing field heads"):
        serialization.from_state_dict(template, saved)
    loaded = serialization.from_state_dict(template, _absent_as_none(template, saved))
    assert loaded.heads is None and float(loaded.theta.sum()) == 3.0
    with pytest.raises(ValueError, match="Missing field theta"):
        serialization.from_state_dict(template, _absent_as_none(template, {"heads": None}))
