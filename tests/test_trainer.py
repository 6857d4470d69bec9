"""The continual-learning trainer and its CLI (experiments.run_cl), on the smoke preset.

A module-scoped fixture runs each method once (two tasks, two seeds, in-process ``main(argv)``); the tests
inspect those outputs. Programs are cached per config inside run_cl, so reruns (same seed twice, resume)
reuse the compiled programs. Budget: ~3 chunk programs + 1 eval + 1 env-reset compile.
"""

import dataclasses
import json

import numpy as np
import pytest

from experiments import run_cl
from hnppo_jax import study as study_lib
from hnppo_jax.metrics import cl_metrics

METHODS = ("ppo", "ppo-finetune", "ppo-stored", "hnppo-fresh", "hnppo", "hnppo-fc")
SMOKE = ["--tasks", "0,1", "--seeds", "1,2", "--preset", "smoke", "--protocol", "paper", "--quiet"]
# hnppo-fc runs with the transfer-gated start: its gate is then covered end to end at no extra compile
# (hnppo-fc has its own chunk program either way).
EXTRA = {"hnppo-fc": ["--task-start", "transfer-gated"]}


def _run(out, method, *extra):
    return run_cl.main(["--method", method, "--out", str(out), *SMOKE, *extra])


def _load(out):
    return json.loads((out / "results.json").read_text())


def _numbers(results):
    """Everything but the wall time."""
    return {k: v for k, v in results.items() if k != "wall_time_s"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    outs = {}
    for m in METHODS:
        outs[m] = root / m
        _run(outs[m], m, *EXTRA.get(m, []))
    return root, outs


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


def test_transfer_gated_start_records_each_seeds_measured_transfer(runs):
    """The gated study (hnppo-fc here) measures, at task 1's start, task 0's network on task 1's training
    worlds, and records it per seed; a study with another start records nothing."""
    _, outs = runs
    gated = _load(outs["hnppo-fc"])
    assert gated["config"]["hnppo"]["task_start"] == "transfer-gated"
    assert gated["start_transfer"][0] is None  # the first task has no previous network
    second = gated["start_transfer"][1]
    assert len(second) == 2 and all(0.0 <= t <= 1.0 for t in second)
    assert _load(outs["hnppo"])["start_transfer"] == [None, None]


def test_transfer_gate_keeps_or_resets_on_the_measured_success():
    """make_agent's gated begin: the recorded transfer is the previous slot's actor's success on the new
    task's training worlds (the same function, the same key), and the threshold picks between the previous
    start and the output-reset start exactly."""
    import jax

    from door_mjx.env import EnvConfig
    from hnppo_jax import train
    from hnppo_jax.evaluate import make_train_world_success
    from hnppo_jax.hnppo import HNPPOConfig, start_task, task_params
    env_config = EnvConfig(episode_length=8, backend="mujoco")
    hn = HNPPOConfig(hypernet_hidden=(8,), hnet_init="bias", task_start="transfer-gated", transfer_worlds=3)
    cfg = train.TrainConfig(method="hnppo", env=env_config, hnppo=hn, num_envs=2, rollout_steps=4, minibatches=1,
                            updates_per_task=1, eval_every=1)
    agent = train.make_agent(cfg)
    state = start_task(agent.init(jax.random.PRNGKey(0)), 0, jax.random.PRNGKey(1), hn, transfer=0.0)
    key = jax.random.PRNGKey(5)
    began = jax.jit(agent.begin)(state, 1, key, 2)
    k_init, k_start = jax.random.split(key)
    env = study_lib.get_env(env_config)
    expect = make_train_world_success(env, 3)(task_params(state, 0, hn)[0], 2, jax.random.fold_in(k_init, 7))
    assert float(began.start_transfer) == float(expect)
    for transfer, other_start in ((1.0, "previous"), (0.0, "previous-output-reset")):
        gated = start_task(state, 1, k_start, hn, transfer=transfer)
        plain = start_task(state, 1, k_start, dataclasses.replace(hn, task_start=other_start))
        for a, b in zip(jax.tree.leaves(gated.theta), jax.tree.leaves(plain.theta)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_transfer_gate_refuses_bad_settings(capsys):
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, start_task
    import jax

    for bad in (-0.1, 1.5, True, "0.5"):
        with pytest.raises(ValueError, match="transfer_threshold"):
            HNPPOConfig(task_start="transfer-gated", transfer_threshold=bad)
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="transfer_worlds"):
            HNPPOConfig(transfer_worlds=bad)
    gated = HNPPOConfig(task_start="transfer-gated", hypernet_hidden=(8,))
    with pytest.raises(ValueError, match="needs the measured transfer"):
        start_task(hnppo_init(jax.random.PRNGKey(0), gated), 0, jax.random.PRNGKey(1), gated)
    plain = HNPPOConfig(task_start="previous", hypernet_hidden=(8,))
    with pytest.raises(ValueError, match="applies only"):
        start_task(hnppo_init(jax.random.PRNGKey(0), plain), 0, jax.random.PRNGKey(1), plain, transfer=1.0)
    with pytest.raises(SystemExit) as exc:
        run_cl.main(["--method", "hnppo-fresh", "--out", "x", *SMOKE, "--task-start", "transfer-gated"])
    assert exc.value.code == 2 and "no previous network" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        run_cl.main(["--method", "hnppo", "--out", "x", *SMOKE, "--transfer-threshold", "0.3"])
    assert exc.value.code == 2 and "--task-start transfer-gated" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        run_cl.main(["--method", "hnppo", "--out", "x", *SMOKE, "--task-start", "transfer-gated",
                     "--transfer-threshold", "2"])
    assert exc.value.code == 2 and "transfer_threshold" in capsys.readouterr().err


def _close(a, b, path="results"):
    """Two results trees: the same structure and numbers within float32 rounding (XLA may sum a different
    number of seeds per program in a different order)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if k != "wall_time_s":
                _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-5, abs=1e-6), path
    else:
        assert a == b, path


def _seed_slice(r, seeds):
    """The per-seed numbers of a results dict, for the seeds at positions ``seeds``."""
    pick = lambda rows: [rows[s] for s in seeds]  # noqa: E731
    return {"accuracy_matrix": pick(r["accuracy_matrix"]), "door_angle_matrix": pick(r["door_angle_matrix"]),
            "distance_matrix": pick(r["distance_matrix"]), "per_seed": pick(r["metrics"]["per_seed"]),
            "curves": [{k: pick(c[k]) for k in ("success", "door_angle", "distance", "train_success", "reward")}
                       for c in r["curves"]],
            "nonfinite_updates": [pick(t) for t in r["nonfinite_updates"]]}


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


def test_devices_refused_before_anything_runs(tmp_path, capsys):
    from hnppo_jax.layout import SeedLayout

    for argv, message in ((["--devices", "0"], "--devices must be >= 1"),
                          (["--devices", "3"], "do not split evenly over --devices 3"),
                          (["--devices", "2"], "device(s) are visible")):
        with pytest.raises(SystemExit) as exc:
            run_cl.main(["--method", "ppo", "--out", str(tmp_path / "x"), *SMOKE, *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError, match="SeedLayout.devices"):
            SeedLayout(bad)
    with pytest.raises(ValueError, match="device\\(s\\) are visible"):
        SeedLayout(2).check(2)  # this process sees one CPU device


OUTPUT_RULE = ["--update-rule", "output", "--hnet-init", "bias", "--lr", "1e-3", "--max-grad-norm", "0.5",
               "--adam-flavor", "torch"]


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


BAD = [
    (["--method", "sac"], "unknown method"),
    (["--preset", "huge"], "unknown preset"),
    (["--tasks", "0,7"], "task ids must be in"),
    (["--tasks", "0,0"], "must not repeat"),
    (["--tasks", "3-1"], "bad task range"),
    (["--seeds", ""], "--seeds is empty"),
    (["--seeds", ","], "--seeds is empty"),
    (["--updates-per-task", "0"], "must be positive"),
    (["--steps-per-task", "-5"], "must be positive"),
    (["--num-envs", "0"], "must be positive"),
    (["--eval-worlds", "0"], "must be positive"),
    (["--minibatches", "3"], "does not divide into 3 minibatches"),
    (["--updates-per-task", "3", "--eval-every", "2"], "multiples of eval_every"),
    (["--noise-correlation", "1.0"], "noise_correlation must be in [0, 1)"),
    (["--noise-correlation", "nan"], "noise_correlation must be in [0, 1)"),
    (["--restart-every", "-1"], "restart_every must be an int >= 0"),
    (["--restart-below", "1.5"], "restart_below must be a training success rate in [0, 1]"),
    (["--restart-check", "window-best"], "set restart_every too"),
    (["--restart-check", "best"], "invalid choice"),
    (["--updates-per-task", "2,2"], "expected one value or 6"),
    (["--updates-per-task", "2,2,x,2,2,2"], "expected an int or 6 comma-separated ints"),
    (["--restart-start", "previous"], "set restart_every too"),
    (["--method", "ppo", "--restart-every", "2", "--restart-start", "previous"], "cannot take restart_start"),
    (["--method", "ppo", "--restart-every", "2", "--restart-source", "earlier"], "cannot take restart_source"),
    (["--method", "ppo-finetune", "--restart-every", "2", "--restart-start", "transfer-gated"],
     "cannot take restart_start='transfer-gated'"),
    (["--method", "hnppo-fc", "--critic-reset"], "critic is new at every task already"),
    (["--protocol", "fancy"], "unknown protocol 'fancy'; choose one of paper, adaptive"),
    (["--no-schedule"], "--no-schedule is gone"),
    (["--restart-every", "2", "--restart-start", "drawn", "--task-start", "previous", "--critic-start", "reset"],
     "not 'drawn'"),
    (["--end-task-at", "0"], "end_task_at must be a training success rate in (0, 1]"),
    (["--end-task-at", "1.5"], "end_task_at must be a training success rate in (0, 1]"),
    (["--carry-budget"], "set end_task_at too"),
    (["--critic-start", "reset", "--task-start", "drawn"], "not 'drawn'"),
    (["--method", "hnppo-fc", "--task-start", "previous", "--critic-start", "reset"], "--critic-start applies to hnppo"),
    (["--method", "ppo", "--critic-start", "reset"], "--critic-start applies to hnppo, not ppo"),
    (["--updates-per-task", "2,2,2,2,2,0"], "--updates-per-task must be positive"),
]


@pytest.mark.parametrize("extra,message", BAD)
def test_bad_input(tmp_path, capsys, extra, message):
    out = tmp_path / "study"
    argv = ["--method", "hnppo", "--out", str(out), "--tasks", "0,1", "--seeds", "1", "--preset", "smoke",
            "--protocol", "paper"]
    # later flags win in argparse; put the bad one last
    with pytest.raises(SystemExit) as exc:
        run_cl.main(argv + extra)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_out_with_other_study(runs, capsys):
    _, outs = runs
    out = outs["hnppo"]
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    with pytest.raises(SystemExit):
        _run(out, "hnppo", "--lr", "0.001")
    assert "holds a different study" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _run(out, "hnppo", "--lr", "0.001", "--resume")
    assert "holds a different study" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _run(out, "hnppo")  # the same study without --resume
    assert "pass --resume" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before


def test_study_identity_ignores_sections_a_method_never_reads(tmp_path, capsys):
    """A plain-PPO study resumes after HN-PPO's defaults change; an HN-PPO study does not, nor does a PPO
    study whose PPO settings changed."""
    def record(method, *extra):
        argv = ["--method", method, "--out", str(tmp_path / method), "--tasks", "0,1", "--seeds", "1",
                "--preset", "smoke", *extra]
        parser = run_cl.build_parser()
        args = parser.parse_args(argv)
        return run_cl.config_record(run_cl.build_config(args, parser), args), parser

    for method, same in (("ppo", True), ("hnppo", False)):
        old, parser = record(method)
        out = tmp_path / method
        out.mkdir()
        (out / "study.json").write_text(json.dumps(old))
        changed = json.loads(json.dumps(old))
        changed["config"]["hnppo"]["lr"] *= 2  # as when HN-PPO's preset moves on
        if same:
            run_cl._check_out(out, changed, True, parser)
        else:
            with pytest.raises(SystemExit):
                run_cl._check_out(out, changed, True, parser)
            assert "holds a different study (differs in config.hnppo)" in capsys.readouterr().err
    old, parser = record("ppo")
    with pytest.raises(SystemExit):
        run_cl._check_out(tmp_path / "ppo", record("ppo", "--lr", "0.000777")[0], True, parser)
    assert "differs in config.ppo)" in capsys.readouterr().err
    # a study from before the window-best check is named, with the flag that repeats it
    sched = ("--restart-every", "1")
    old, parser = record("hnppo", *sched, "--restart-check", "last")
    out = tmp_path / "check"
    out.mkdir()
    (out / "study.json").write_text(json.dumps(old))
    with pytest.raises(SystemExit):
        run_cl._check_out(out, record("hnppo", *sched, "--restart-check", "window-best")[0], True, parser)
    assert "differs in config.protocol); choose another --out; a study run before the task protocol was one " \
           "object repeats with --protocol paper" in capsys.readouterr().err


def test_report_renders_tables_from_results(runs, tmp_path, capsys):
    from experiments import report

    root, outs = runs
    md, png = tmp_path / "RESULTS.md", tmp_path / "curves.png"
    text = report.main([str(outs["hnppo"]), str(outs["ppo"]), "--out", str(md), "--plot", str(png)])
    assert md.read_text() == text and png.stat().st_size > 1000
    assert report.r_matrix_path(png).stat().st_size > 1000  # the R heatmaps beside the curves
    r = _load(outs["hnppo"])
    acc = np.mean([cl_metrics(m)["accuracy"] for m in r["accuracy_matrix"]])
    assert f"{acc:.3f} +- " in text and "(0.81)" in text  # ours next to the paper's A for HN-PPO
    # success, metrics, 2 curve rows, and the steps-to-0.9 table's header (ppo: and its two readings of R)
    assert text.count("| hnppo `") == 5 and text.count("| ppo `") == 7
    assert "steps to 0.9" in text and f"R matrix of hnppo `{outs['hnppo']}`" in text
    h = r["config"]["hnppo"]
    rule = "on the generated network, head solved" if h["update_rule"] == "output" else "on theta"
    assert (f"{h['update_rule']} rule, {h['hnet_init']} init: {h['adam_flavor']} Adam lr {h['lr']} {rule}, "
            f"clip {h['max_grad_norm']}, beta {h['beta']}") in text
    assert "## Steps to 0.9 per task" in text
    # ppo (a new agent per task) under both readings of R; the generated-by line repeats the whole command
    assert f"| ppo `{outs['ppo']}` | current agent |" in text and f"| ppo `{outs['ppo']}` | own agent |" in text
    assert f"--out {md} --plot {png}`" in text.splitlines()[2]
    with pytest.raises(SystemExit, match="results.json not found"):
        report.main([str(tmp_path / "nothing")])
    notes = tmp_path / "notes.md"
    notes.write_text("## Why\n\nhand-written\n")
    titled = report.main([str(outs["ppo"]), "--title", "The comparison", "--notes", str(notes)])
    assert titled.startswith("# The comparison\n") and titled.rstrip().endswith("## Why\n\nhand-written")
    capsys.readouterr()
    for bad, message in ((["--notes", str(tmp_path / "none.md")], "none.md not found"),
                         (["--out", str(tmp_path)], "is a directory; name the markdown file to write")):
        with pytest.raises(SystemExit):
            report.main([str(outs["ppo"]), *bad])
        assert message in capsys.readouterr().err


def test_own_agent_reading_is_the_diagonal_kept(runs, tmp_path):
    """hnppo-fresh with --per-task-eval own scores task 0 after task 1 with task 0's agent: exactly what that
    agent scored when task 0 ended (deterministic evaluation), so the report's derived reading of a
    "current" study (own_agent_matrix) is the matrix an "own" study records."""
    from experiments import report
    from hnppo_jax.metrics import own_agent_matrix

    _, outs = runs
    out = tmp_path / "own"
    _run(out, "hnppo-fresh", "--per-task-eval", "own")
    own, current = _load(out), _load(outs["hnppo-fresh"])
    assert own["per_task_eval"] == "own"
    for key in ("accuracy_matrix", "door_angle_matrix", "distance_matrix"):
        o, c = np.asarray(own[key]), np.asarray(current[key])
        assert np.array_equal(o[:, 1, 0], c[:, 0, 0]), key  # task 0's own agent, later
        assert np.array_equal(o[:, 0], c[:, 0]) and np.array_equal(o[:, 1, 1], c[:, 1, 1]), key
    # the two readings differ where the scores are continuous (smoke successes and door angles are all 0)
    assert not np.array_equal(np.asarray(current["distance_matrix"])[:, 1, 0],
                              np.asarray(current["distance_matrix"])[:, 0, 0])
    for o, c in zip(own["accuracy_matrix"], current["accuracy_matrix"]):
        assert np.array_equal(own_agent_matrix(c), o)
    loaded = report.load_run(out)
    assert loaded["own_metrics"] is loaded["metrics"] and loaded["current_metrics"] is None
    derived = report.load_run(outs["hnppo-fresh"])
    assert derived["own_metrics"]["mean"] == loaded["metrics"]["mean"]
    assert derived["current_metrics"] is derived["metrics"]
    assert "own_metrics" not in report.load_run(outs["hnppo"])  # one agent through the sequence: one reading


def test_own_agent_matrix_keeps_each_earlier_tasks_diagonal():
    from hnppo_jax.metrics import cl_metrics, own_agent_matrix

    R = np.array([[0.9, 0.1, 0.0], [0.2, 0.8, 0.3], [0.0, 0.4, 0.7]])
    own = own_agent_matrix(R)
    assert np.array_equal(own, [[0.9, 0.1, 0.0], [0.9, 0.8, 0.3], [0.9, 0.8, 0.7]])
    assert cl_metrics(own)["remembering"] == 1.0 and cl_metrics(R)["remembering"] < 1.0
    assert R[1, 0] == 0.2  # the input is not changed
    with pytest.raises(ValueError, match="square"):
        own_agent_matrix(np.zeros((2, 3)))
    # the report keeps its own copy of the trainer's list (importing the trainer costs the report ~3 s of jax)
    from experiments import report
    from hnppo_jax import train
    assert report.FRESH_PER_TASK == train.FRESH_PER_TASK


def test_paper_gap_table_says_where_ours_and_the_paper_part():
    from experiments import report

    def run(label, folder, acc, sem, seeds=(1, 2, 3)):
        metrics = {"accuracy": acc, "forward_transfer": 0.0, "bwt_plus": 0.0, "remembering": 1.0}
        return {"label": label, "folder": folder, "tasks": list(range(6)), "seeds": list(seeds),
                "accuracy_matrix": [np.eye(6).tolist()] * len(seeds), "wall_time_s": 600.0,
                "metrics": {"mean": metrics, "sem": {k: sem if k == "accuracy" else 0.0 for k in metrics}}}

    text = "\n".join(report.paper_gap_table([run("hnppo", "a", 0.84, 0.01), run("hnppo", "a1", 0.5, 0.0, seeds=(1,)),
                                             run("hnppo-fc", "b", 0.93, 0.11), run("ppo-finetune", "c", 0.10, 0.01)]))
    assert "| hnppo | `a` | A | 0.840 +- 0.010 | 0.81 | +0.030 | agrees |" in text  # within 0.05
    assert "`a1`" not in text  # the method's run with the most seeds speaks for it
    assert "| hnppo-fc | `b` | A | 0.930 +- 0.110 | 0.73 | +0.200 | agrees |" in text  # within 2 SEM
    assert "| ppo-finetune | `c` | A | 0.100 +- 0.010 | 0.20 | -0.100 | lower |" in text
    assert "| hnppo | `a` | FT | 0.000 +- 0.000 | 0.052 | -0.052 | lower |" in text  # the paper's own digits
    assert "| hnppo | `a` | after-training success, avg of 6 | 1.000 +- 0.000 | 0.69 | +0.310 | higher |" in text
    assert "30.0 min** of wall time" in "\n".join(report.wall_time_line([run("hnppo", "a", 0.8, 0.0),
                                                                        run("ppo", "p", 0.2, 0.0),
                                                                        run("hnppo-fc", "b", 0.8, 0.0)]))
    assert report.paper_gap_table([dict(run("hnppo", "a", 0.8, 0.0), tasks=[0, 1])]) == []


def test_findings_table_checks_each_claim_on_the_runs_that_test_it():
    from experiments import report

    def run(label, folder, rem, ft=0.0, seeds=(1, 2, 3), tasks=range(6)):
        metrics = {"remembering": rem, "forward_transfer": ft}
        return {"label": label, "folder": folder, "tasks": list(tasks), "seeds": list(seeds),
                "metrics": {"mean": metrics, "sem": {k: 0.01 for k in metrics}}}

    rows = report.findings_table([run("hnppo", "a", 1.0), run("hnppo-fc", "b", 0.995),
                                  run("hnppo-fc-beta0", "c", 0.9), run("ppo-finetune", "d", 0.995, seeds=(1,)),
                                  run("hnppo-fresh", "e", 1.0, tasks=range(2))])
    text = "\n".join(rows)
    assert "| HN-PPO remembers: REM >= 0.99 | `a` (3 seeds) | 1.000 +- 0.010 | yes |" in text
    assert "| `c` (3 seeds) against `b` (0.995) | 0.900 +- 0.010 | no |" in text  # less than 0.1 below fc's
    assert "| `d` (1 seed) | 0.995 +- 0.010 | no |" in text  # this fine-tuning run did not forget
    assert "transfers nothing: FT <= 0.05 | not run |" in text  # a two-task run does not count
    forgets = report.findings_table([run("hnppo-fc", "b", 0.995), run("hnppo-fc", "b1", 0.9, seeds=(1,)),
                                     run("hnppo-fc-beta0", "c", 0.5)])
    assert "| `c` (3 seeds) against `b` (0.995) | 0.500 +- 0.010 | yes |" in "\n".join(forgets)  # the 3-seed fc
    alone = report.findings_table([run("hnppo-fc-beta0", "c", 0.5)])
    assert "| 0.500 +- 0.010 | no HN-PPO+fc run to compare |" in "\n".join(alone)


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


def _config(*argv):
    parser = run_cl.build_parser()
    return run_cl.build_config(parser.parse_args(["--out", "x", *argv]), parser)


def test_presets_carry_their_hnppo_optimizer():
    """cpu: optax Adam at the preset's lr/clip/beta; paper: the reference values; flags win over both."""
    from experiments.presets import CPU
    from hnppo_jax.hnppo import HNPPOConfig

    cpu = _config("--method", "hnppo").hnppo
    assert (cpu.adam_flavor, cpu.lr, cpu.max_grad_norm, cpu.beta, cpu.critic_lr) == (
        CPU.hnppo_adam_flavor, CPU.hnppo_lr, CPU.hnppo_max_grad_norm, CPU.hnppo_beta, CPU.hnppo_critic_lr)
    paper, ref = _config("--method", "hnppo", "--preset", "paper").hnppo, HNPPOConfig()
    assert (paper.adam_flavor, paper.lr, paper.max_grad_norm, paper.beta, paper.critic_lr) == (
        ref.adam_flavor, ref.lr, ref.max_grad_norm, ref.beta, ref.critic_lr)
    flags = _config("--method", "hnppo-fc", "--adam-flavor", "torch", "--lr", "0.005", "--beta", "0.001").hnppo
    assert (flags.adam_flavor, flags.lr, flags.beta, flags.max_grad_norm) == ("torch", 0.005, 0.001, 0.5)
    assert _config("--method", "hnppo-fc-beta0").hnppo.beta == 0.0
    assert _config("--method", "hnppo-fc", "--critic-lr", "3e-4").hnppo.critic_lr == 3e-4
    assert _config("--method", "hnppo", "--update-rule", "paper", "--head-lr", "1e-5").hnppo.head_lr == 1e-5
    paced = _config("--method", "hnppo", "--update-rule", "paper", "--hidden-lr", "1e-7", "--head-bias-lr", "5e-4",
                    "--embedding-lr", "1e-4").hnppo
    assert (paced.hidden_lr, paced.head_bias_lr, paced.embedding_lr) == (1e-7, 5e-4, 1e-4)
    assert _config("--method", "ppo").ppo.lr == 1e-3  # the presets' HN-PPO values never reach the PPO baselines
    rules = _config("--method", "hnppo", "--update-rule", "paper", "--hnet-init", "hyperfan").hnppo
    assert (rules.update_rule, rules.hnet_init) == ("paper", "hyperfan")
    assert (paper.update_rule, paper.hnet_init) == ("paper", "torch")  # the paper preset keeps the reference
    assert paper.loss == ref.loss and (paper.task_start, cpu.task_start) == ("drawn", "previous")
    assert cpu.loss == CPU.hnppo_loss and cpu.loss.ent_coef == 0.0


def test_partial_results_of_a_finished_study_equal_its_results(runs, tmp_path, capsys):
    from experiments.reliability import partial_results

    _, outs = runs
    for method in ("hnppo", "ppo"):
        part = partial_results.main([str(outs[method]), "--out", str(tmp_path / method)])
        assert part.pop("partial") == {"done_tasks": 2, "of": 2}
        assert part == _load(outs[method])
    with pytest.raises(SystemExit):
        partial_results.main([str(tmp_path / "none")])
    assert "study.json not found" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "study.json").write_text("{}")
    with pytest.raises(SystemExit):
        partial_results.main([str(tmp_path / "empty")])
    assert "has no finished task" in capsys.readouterr().err


def test_probe_task_start_refuses_what_it_cannot_continue(tmp_path, capsys):
    from experiments.probes import task_start as probe_task_start

    with pytest.raises(SystemExit):
        probe_task_start.main([str(tmp_path), "--after-task", "0", "--task-start", "previous"])
    assert "study.json not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        probe_task_start.main([str(tmp_path), "--after-task", "0", "--task-start", "previous",
                               "--mean-bound-coef", "-0.5"])
    assert "--mean-bound-coef must be >= 0" in capsys.readouterr().err
    (tmp_path / "study.json").write_text(json.dumps({"method": "hnppo", "tasks": [0, 1], "config": {}}))
    with pytest.raises(SystemExit):
        probe_task_start.main([str(tmp_path), "--after-task", "0", "--task-start", "previous"])
    assert "is not a finished checkpoint" in capsys.readouterr().err
    for bad in ("1,x", "-1", "1,1", ""):
        with pytest.raises(SystemExit):
            probe_task_start.main([str(tmp_path), "--after-task", "0", "--task-start", "previous", "--attempts", bad])
        assert "--attempts must be distinct integers >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        probe_task_start.main([str(tmp_path), "--after-task", "0", "--task-start", "previous", "--task", "6"])
    assert "--task must be a task id in [0, 6)" in capsys.readouterr().err


def test_probe_attempt_0_repeats_the_study_and_a_restart_attempt_draws_other_keys(runs, tmp_path, capsys):
    from experiments.probes import task_start as probe_task_start

    _, outs = runs
    with pytest.raises(SystemExit):
        probe_task_start.main([str(outs["hnppo"]), "--after-task", "0", "--task-start", "drawn", "--task", "0"])
    assert "task 0 was trained before position 1" in capsys.readouterr().err
    r = _load(outs["hnppo"])
    probe = probe_task_start.main([str(outs["hnppo"]), "--after-task", "0", "--task-start", "drawn",
                                   "--attempts", "0,1", "--chunks", "1", "--out", str(tmp_path / "probe.json")])
    assert json.loads((tmp_path / "probe.json").read_text()) == probe
    first, again = probe["attempts"]
    assert (first["attempt"], again["attempt"]) == (0, 1) and probe["curve"] == first["curve"]
    # The smoke study's chunk is 1 update, so its task-1 curve point 0 is what attempt 0 must repeat.
    study_reward = [r["curves"][1]["reward"][s][0] for s in range(2)]
    assert first["curve"][0]["reward"] == pytest.approx(study_reward, rel=1e-6)
    assert first["curve"][0]["success"] == [r["curves"][1]["success"][s][0] for s in range(2)]
    assert not np.allclose(again["curve"][0]["reward"], study_reward)
    other = probe_task_start.main([str(outs["hnppo"]), "--after-task", "0", "--task-start", "drawn", "--task", "2",
                                   "--chunks", "1"])
    assert other["task"] == 2 and list(other["earlier_tasks_success"]) == ["0"] and "attempts" not in other
    assert not np.allclose(other["curve"][0]["reward"], study_reward)


def test_probe_task_start_refuses_a_bad_noise_correlation(runs, capsys):
    from experiments.probes import task_start as probe_task_start

    _, outs = runs
    with pytest.raises(SystemExit) as exc:
        probe_task_start.main([str(outs["hnppo"]), "--after-task", "0", "--task-start", "previous",
                               "--noise-correlation", "1.5"])
    assert exc.value.code == 2 and "noise_correlation must be in [0, 1)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        probe_task_start.main([str(outs["hnppo"]), "--after-task", "0", "--task-start", "previous",
                               "--ent-coef", "-0.01"])
    assert exc.value.code == 2 and "ent_coef must be >= 0" in capsys.readouterr().err


def test_steps_to_level_per_seed_and_the_pace_table():
    from experiments import report

    curve = {"task": 2, "env_steps": [10, 20, 30], "success": [[0.1, 0.95, 1.0], [0.0, 0.5, 0.9], [0.0, 0.0, 0.2]]}
    assert report.steps_to_level(curve, 0.9) == [20, 30, None]
    ppo = {"label": "ppo", "folder": "p", "tasks": [2], "curves": [dict(curve, success=[[0.9, 1, 1], [0, 0.9, 1]])]}
    hn = {"label": "hnppo", "folder": "h", "tasks": [0, 2],
          "curves": [dict(curve, success=[[0, 0.9, 1], [0, 0, 0.95]])]}
    tuning = {"label": "hnppo", "folder": "t", "tasks": [2], "curves": [curve]}  # single-task runs: not a column
    text = "\n".join(report.pace_table([hn, tuning, ppo]))
    assert "`t`" not in text
    assert "| 2 | 0.00M +- 0.00M (2/2) | 0.00M +- 0.00M (2/2), 1.67x ppo |" in text  # (20+30)/2 over (10+20)/2


def test_adam_flavor_only_for_hnppo_methods(capsys):
    with pytest.raises(SystemExit):
        _config("--method", "ppo", "--adam-flavor", "optax")
    assert "--adam-flavor apply to the hnppo methods, not ppo" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "ppo", "--adam-flavor", "optax", "--hnet-init", "bias")
    assert "--adam-flavor/--hnet-init apply to the hnppo methods" in capsys.readouterr().err  # the flags given
    with pytest.raises(SystemExit):
        _config("--method", "ppo", "--update-rule", "output")
    assert "apply to the hnppo methods" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--update-rule", "sgd")
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--hnet-init", "xavier")
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "ppo-finetune", "--task-start", "previous")
    assert "apply to the hnppo methods" in capsys.readouterr().err
    assert _config("--method", "hnppo", "--task-start", "previous").hnppo.task_start == "previous"
    assert _config("--method", "hnppo", "--task-start", "previous-shrink-perturb",
                   "--start-keep", "0.8").hnppo.start_keep == 0.8
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--task-start", "previous", "--start-keep", "0.8")
    assert "--start-keep applies to the previous-shrink-perturb start" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--task-start", "previous-shrink-perturb", "--start-keep", "1")
    assert "start_keep" in capsys.readouterr().err
    assert _config("--method", "hnppo", "--value-loss", "clipped_mse").hnppo.loss.value_loss == "clipped_mse"
    assert _config("--method", "hnppo", "--mean-bound-coef", "0.5").hnppo.loss.mean_bound_coef == 0.5
    assert _config("--method", "ppo", "--mean-bound-coef", "0.5").ppo.loss.mean_bound_coef == 0.5
    with pytest.raises(SystemExit):
        _config("--method", "ppo", "--mean-bound-coef", "-1")
    assert "mean_bound_coef must be >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--value-loss", "huber")
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a config error is a parser error too
        _config("--method", "hnppo", "--update-rule", "output", "--head-lr", "1e-5")
    assert "do not apply with update_rule='output'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--adam-flavor", "sgd")
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize("method", ("ppo", "ppo-finetune", "ppo-stored", "hnppo"))
def test_evaluate_cli_reproduces_the_study_row(runs, method, capsys):
    from experiments import evaluate

    _, outs = runs
    r = _load(outs[method])
    got = evaluate.main([str(outs[method])])
    assert got["after_task"] == 1
    for q, t in enumerate((0, 1)):
        row = got["tasks"][str(t)]
        assert row["success"] == pytest.approx(np.asarray(r["accuracy_matrix"])[:, 1, q].tolist())
        assert row["distance"] == pytest.approx(np.asarray(r["distance_matrix"])[:, 1, q].tolist(), rel=1e-5)
        assert row["lever_angle"] == row["lever_pressed"] == row["latch_cleared"] == [0.0, 0.0]  # pull doors
        assert np.asarray(row["action_mean"]).shape == (2, 6) and np.all(np.isfinite(row["action_mean"]))
    assert "pull-left-pull" in capsys.readouterr().out
    first = evaluate.main([str(outs[method]), "--after-task", "0", "--tasks", "0"])
    assert first["tasks"]["0"]["distance"] == pytest.approx(
        np.asarray(r["distance_matrix"])[:, 0, 0].tolist(), rel=1e-5)


def test_evaluate_cli_other_worlds_and_noise(runs, tmp_path):
    from experiments import evaluate

    _, outs = runs
    base = evaluate.main([str(outs["hnppo"]), "--tasks", "1"])["tasks"]["1"]["distance"]
    other = evaluate.main([str(outs["hnppo"]), "--tasks", "1", "--world-seed", "7"])["tasks"]["1"]["distance"]
    noisy = evaluate.main([str(outs["hnppo"]), "--tasks", "1", "--stochastic", "--out", str(tmp_path / "e.json")])
    assert other != base and noisy["tasks"]["1"]["distance"] != base
    assert json.loads((tmp_path / "e.json").read_text()) == noisy
    again = evaluate.main([str(outs["hnppo"]), "--tasks", "1", "--stochastic"])
    assert again["tasks"] == noisy["tasks"]  # the noise is seeded


def test_evaluate_cli_refusals(runs, tmp_path, capsys):
    import shutil

    from experiments import evaluate

    _, outs = runs
    src = outs["ppo"]

    def refused(argv, message):
        with pytest.raises(SystemExit) as exc:
            evaluate.main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err

    refused([str(tmp_path / "nowhere")], "study.json not found")
    refused([str(src), "--after-task", "5"], "the study has 2 task positions")
    refused([str(src), "--tasks", "3"], "not trained by task position 1")
    refused([str(src), "--after-task", "0", "--tasks", "1"], "not trained by task position 0")
    refused([str(src), "--worlds", "0"], "--worlds must be positive")
    refused([str(src), "--tasks", "a"], "comma-separated task ids")
    foreign = tmp_path / "foreign"
    shutil.copytree(src, foreign)
    study = json.loads((foreign / "study.json").read_text())
    study["config"]["hnppo"]["a_field_from_the_future"] = 1
    (foreign / "study.json").write_text(json.dumps(study))
    refused([str(foreign)], "not a study this version can read")
    damaged = tmp_path / "damaged"
    shutil.copytree(src, damaged)
    for f in (damaged / "checkpoints" / "after_task_1").rglob("*"):
        if f.is_file() and f.stat().st_size > 8:
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    refused([str(damaged)], "could not be loaded")
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copyfile(src / "study.json", empty / "study.json")
    refused([str(empty)], "has no finished task")


def test_render_cli_writes_gif_and_mp4(runs, tmp_path, capsys):
    from PIL import Image

    from experiments import render

    _, outs = runs
    small = ["--steps", "3", "--width", "64", "--height", "48"]
    info = render.main([str(outs["hnppo"]), "--task", "1", "--seed", "2", *small, "--out", str(tmp_path / "d.gif")])
    assert info["frames"] == 4 and info["seed"] == 2 and info["after_task"] == 1
    with Image.open(tmp_path / "d.gif") as im:
        assert im.format == "GIF" and im.n_frames == 4 and im.size == (64, 48)
    render.main([str(outs["ppo"]), "--task", "0", *small, "--out", str(tmp_path / "d.mp4")])
    import imageio.v2 as imageio

    with imageio.get_reader(tmp_path / "d.mp4", format="FFMPEG") as reader:
        frames = [f for f in reader]  # not list(reader): its length hint is inf for ffmpeg
    assert len(frames) == 4 and frames[0].shape == (48, 64, 3)
    assert not list(tmp_path.glob("*.tmp*"))

    def refused(argv, message):
        with pytest.raises(SystemExit) as exc:
            render.main([str(outs["hnppo"]), *argv])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err

    refused(["--task", "1", "--out", str(tmp_path / "d.avi")], "must end in .gif or .mp4")
    refused(["--task", "4", "--out", str(tmp_path / "x.gif")], "not trained by task position 1")
    refused(["--task", "1", "--seed", "9", "--out", str(tmp_path / "x.gif")], "not one of the study's seeds")
    refused(["--task", "1", "--world", "100000", "--out", str(tmp_path / "x.gif")], "--world must be <")
    (tmp_path / "dir.gif").mkdir()
    refused(["--task", "1", "--out", str(tmp_path / "dir.gif")], "is a directory")
    assert not (tmp_path / "x.gif").exists()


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


def _copy_without_task_1(src, out):
    """A copy of a finished smoke study as it was after task 0 (its task-1 checkpoint and outputs removed)."""
    import shutil

    shutil.copytree(src, out)
    for name in ("results.json", "curves.csv", "curves.png", "accuracy_matrix.png"):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "checkpoints" / "after_task_1")
    study_lib.progress_path(out / "checkpoints" / "after_task_1").unlink()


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


def test_soak_repeats_give_the_same_numbers_in_bounded_memory(runs, tmp_path, capsys):
    """experiments.reliability.soak, small: the smoke study twice in one process (its programs already compiled by the
    fixture): the same numbers and no memory growth beyond the bound; bad input refused before any work."""
    from experiments.reliability import soak

    report = soak.main(["--method", "ppo", "--tasks", "0,1", "--seeds", "1,2", "--repeats", "2",
                        "--out", str(tmp_path / "soak.json")])
    assert report["ok"] and all(r["same_numbers"] for r in report["repeats"])
    assert [len(r["rss_mb_after_task"]) for r in report["repeats"]] == [2, 2]
    assert json.loads((tmp_path / "soak.json").read_text()) == report
    for argv, message in ((["--repeats", "1"], "--repeats must be >= 2"), (["--bound-mb", "0"], "must be positive"),
                          (["--out", str(tmp_path)], "is a directory")):
        with pytest.raises(SystemExit) as exc:
            soak.main(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_kill_resume_classifies_where_a_kill_landed_and_refuses_bad_input(tmp_path, capsys):
    """experiments.reliability.kill_resume's bookkeeping (the kills themselves: its own run, docs/RELIABILITY.md)."""
    from experiments.reliability import kill_resume

    ck = tmp_path / "study" / "checkpoints"
    ck.mkdir(parents=True)
    assert kill_resume.landed(tmp_path / "study") == "between"
    (ck / "after_task_0").mkdir()
    assert kill_resume.landed(tmp_path / "study") == "checkpoint"  # orbax folder committed, progress not yet
    (ck / "after_task_0.progress.json").write_text("{}")
    assert kill_resume.landed(tmp_path / "study") == "between"
    (tmp_path / "study" / "results.json.tmp").write_text("{")
    assert kill_resume.landed(tmp_path / "study") == "output"
    (ck / "after_task_1.orbax-checkpoint-tmp-123").mkdir()
    assert kill_resume.landed(tmp_path / "study") == "checkpoint"
    killed_at_once = tmp_path / "killed-while-writing-study-json"
    killed_at_once.mkdir()
    (killed_at_once / "study.json.tmp").write_text('{"conf')  # all a kill in the first write leaves
    run_cl._check_out(killed_at_once, {}, False, run_cl.build_parser())  # a fresh start is allowed there
    for argv, message in ((["--kills", "0", "--out", str(tmp_path / "k")], "--kills must be positive"),
                          (["--out", str(tmp_path / "study")], "is not an empty folder")):
        with pytest.raises(SystemExit) as exc:
            kill_resume.main(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "k").exists()


def test_stall_restart_begins_a_stalled_seed_again_and_is_inert_when_nothing_stalls(runs, tmp_path):
    """--restart-every: below the threshold a seed begins the task again with new keys (the first chunk's
    numbers are the plain study's, the second chunk's are a new attempt's); a threshold nothing is below
    changes no number. Per-task budgets come from one --updates-per-task value per task id."""
    _, outs = runs
    plain = _load(outs["hnppo"])
    never = tmp_path / "never"
    _run(never, "hnppo", "--restart-every", "1", "--restart-below", "0")
    never = _load(never)
    assert never["config"]["protocol"]["restart_every"] == 1 and never["restarts"] == [[[], []], [[], []]]
    for k in ("accuracy_matrix", "curves", "metrics", "env_steps"):
        assert never[k] == plain[k], k
    always = tmp_path / "always"
    _run(always, "hnppo", "--restart-every", "1", "--restart-below", "1")
    always = _load(always)
    assert always["restarts"] == [[[1], [1]], [[1], [1]]]  # after chunk 1 of 2, both seeds, both tasks
    assert plain["restarts"] == [[[], []], [[], []]]
    first, restarted = always["curves"][0], plain["curves"][0]
    for s in range(2):
        assert first["reward"][s][0] == restarted["reward"][s][0]
    assert any(first["reward"][s][1] != restarted["reward"][s][1] for s in range(2))
    assert always["env_steps"] == plain["env_steps"]  # a restart spends the task's own budget
    # --restart-start: the restarted attempt begins with another task start (task 0 has no previous network,
    # so only task 1 can differ, and only after its restart).
    other = tmp_path / "other-start"
    _run(other, "hnppo", "--restart-every", "1", "--restart-below", "1", "--restart-start", "previous-output-reset")
    other = _load(other)
    assert other["restarts"] == always["restarts"] and other["curves"][0] == always["curves"][0]
    for s in range(2):
        assert other["curves"][1]["reward"][s][0] == always["curves"][1]["reward"][s][0]
    assert any(other["curves"][1]["reward"][s][1] != always["curves"][1]["reward"][s][1] for s in range(2))
    budgets = tmp_path / "budgets"
    _run(budgets, "ppo", "--updates-per-task", "2,4,2,2,2,2")
    got = _load(budgets)
    assert got["env_steps_per_task"] == [2 * 64, 4 * 64] and len(got["curves"][1]["env_steps"]) == 4


def test_restart_source_reset_then_earlier_alternates_the_starts(runs, tmp_path, capsys):
    """--restart-source reset-then-earlier: restart 1 is the --restart-start at the previous network (the same
    numbers as the plain restart with that start), restart K >= 2 the task start at position (p - K) mod p's
    network (at position 2, restart 2: task 0's, kept), so task 2's third chunk differs and nothing before it
    does. Settings where the two starts are one, or the task start is drawn, are refused."""
    from hnppo_jax import train

    restart = ["--tasks", "0-2", "--updates-per-task", "2,2,3,2,2,2", "--task-start", "previous",
               "--restart-every", "1", "--restart-below", "1", "--restart-start", "previous-output-reset"]
    plain, alternating = tmp_path / "plain", tmp_path / "alternating"
    _run(plain, "hnppo", *restart)
    _run(alternating, "hnppo", *restart, "--restart-source", "reset-then-earlier")
    plain, alternating = _load(plain), _load(alternating)
    assert alternating["config"]["protocol"]["restart_source"] == "reset-then-earlier"
    assert alternating["restarts"] == plain["restarts"] == [[[1], [1]], [[1], [1]], [[1, 2], [1, 2]]]
    assert alternating["curves"][:2] == plain["curves"][:2]
    for s in range(2):
        assert alternating["curves"][2]["reward"][s][:2] == plain["curves"][2]["reward"][s][:2]
    assert any(alternating["curves"][2]["reward"][s][2] != plain["curves"][2]["reward"][s][2] for s in range(2))
    # The probe of such a study: restart 1 of task 2 (the reset start, attempt 1's keys) repeats its chunk.
    from experiments.probes import task_start as probe_task_start

    probe = probe_task_start.main([str(tmp_path / "alternating"), "--after-task", "1", "--task-start",
                                   "previous-output-reset", "--attempts", "1", "--chunks", "1"])
    assert probe["curve"][0]["reward"] == pytest.approx(
        [alternating["curves"][2]["reward"][s][1] for s in range(2)], rel=1e-6)
    cfg = _config("--method", "hnppo", "--restart-every", "2", "--task-start", "previous",
                  "--restart-start", "previous-output-reset", "--restart-source", "reset-then-earlier")
    plans = [cfg.protocol.restart_plan(cfg.task_start, p, k) for p, k in ((0, 1), (0, 2), (1, 1), (1, 2), (2, 1), (2, 2), (2, 3),
                                                        (4, 1), (4, 2), (4, 5))]
    reset, kept = "previous-output-reset", "previous"
    assert plans == [(reset, None), (reset, None), (reset, None), (kept, 0), (reset, None), (kept, 0), (kept, 1),
                     (reset, None), (kept, 2), (kept, 3)]
    assert cfg.protocol.restart_plan(cfg.task_start, 4, 2)[1] == 2
    for argv, message in ((("--method", "hnppo", "--protocol", "paper", "--restart-every", "2", "--task-start", "previous",
                            "--restart-source", "reset-then-earlier"), "other than the task start"),
                          (("--method", "hnppo", "--protocol", "paper", "--restart-every", "2",
                            "--task-start", "drawn", "--restart-start", "previous", "--restart-source",
                            "reset-then-earlier"), "cannot be 'drawn'")):
        with pytest.raises(SystemExit):
            _config(*argv)
        assert message in capsys.readouterr().err, argv


def test_restart_source_earlier_restarts_from_an_older_network(runs, tmp_path, capsys):
    """--restart-source earlier: restart K of the task at position p starts from position (p - 1 - K) mod p.
    At position 1 that is the previous task anyway (the same numbers as the plain restart); at position 2 the
    first restart starts from task 0's network, so that task's restarted chunk differs and nothing before
    it does. Settings without a restart, or whose restart starts at no earlier network, are refused."""
    from hnppo_jax import train

    restart = ["--tasks", "0-2", "--restart-every", "1", "--restart-below", "1", "--restart-start", "previous"]
    plain, earlier = tmp_path / "plain", tmp_path / "earlier"
    _run(plain, "hnppo", *restart)
    _run(earlier, "hnppo", *restart, "--restart-source", "earlier")
    plain, earlier = _load(plain), _load(earlier)
    assert earlier["config"]["protocol"]["restart_source"] == "earlier" and earlier["restarts"] == plain["restarts"]
    assert earlier["curves"][:2] == plain["curves"][:2]
    for s in range(2):
        assert earlier["curves"][2]["reward"][s][0] == plain["curves"][2]["reward"][s][0]
    assert any(earlier["curves"][2]["reward"][s][1] != plain["curves"][2]["reward"][s][1] for s in range(2))
    cfg = _config("--method", "hnppo", "--restart-every", "2", "--task-start", "previous",
                  "--restart-source", "earlier")
    from hnppo_jax.protocol import RESTART_SOURCES

    assert [cfg.protocol.restart_plan(cfg.task_start, p, k)[1] for p, k in ((0, 1), (1, 1), (2, 1), (2, 2), (4, 1),
                                                                             (4, 4))] == [None, 0, 0, 1, 2, 3]
    previous = dataclasses.replace(cfg.protocol, restart_source="previous")
    assert previous.restart_plan(cfg.task_start, 4, 1)[1] is None
    assert set(RESTART_SOURCES) == {"previous", "earlier", "reset-then-earlier"}
    for argv, message in ((("--method", "hnppo", "--protocol", "paper", "--task-start", "previous", "--restart-source",
                            "earlier"), "set restart_every too"),
                          (("--method", "ppo", "--restart-every", "2", "--restart-source", "earlier"),
                           "cannot take restart_source"),
                          (("--method", "hnppo", "--protocol", "paper", "--restart-every", "2",
                            "--task-start", "drawn", "--restart-source", "earlier"), "not 'drawn'")):
        with pytest.raises(SystemExit):
            _config(*argv)
        assert message in capsys.readouterr().err, argv


def test_a_branch_repeats_its_sources_first_tasks_and_trains_the_rest_on_its_own_schedule(runs, tmp_path, capsys):
    """--branch-from / --branch-after: a study that differs from a finished one only in the schedule (here
    task 1's budget) starts from its checkpoint after task 0: task 0's numbers are the source's, task 1 runs
    its own budget and begins as the source's task 1 did. A schedule that would have decided otherwise on
    the shared tasks (a restart the source never made), another config, other tasks or a used --out are
    refused before anything is written."""
    from hnppo_jax.study import study_identity

    _, outs = runs
    src = outs["hnppo"]
    plain = _load(src)
    branch = tmp_path / "branch"
    _run(branch, "hnppo", "--branch-from", str(src), "--branch-after", "0", "--updates-per-task", "2,4,2,2,2,2")
    got = _load(branch)
    assert got["branched_from"] == {"run": str(src), "after_task": 0}
    assert json.loads((branch / "study.json").read_text())["branched_from"] == got["branched_from"]
    assert got["curves"][0] == plain["curves"][0]
    assert np.asarray(got["accuracy_matrix"])[:, 0].tolist() == np.asarray(plain["accuracy_matrix"])[:, 0].tolist()
    assert got["curves"][1]["env_steps"] == [64, 128, 192, 256]
    for s in range(2):
        assert got["curves"][1]["reward"][s][:2] == plain["curves"][1]["reward"][s]
    assert got["task_chunks"][1] == {"budget": 4, "run": 4, "ended_early": False}
    assert study_identity(got) != study_identity(plain)  # another study, with its own record
    # A branch of a three-task study with its first two tasks is the two-task study, R's rows cut to them.
    three, cut = tmp_path / "three", tmp_path / "cut"
    _run(three, "hnppo", "--tasks", "0-2")
    _run(cut, "hnppo", "--branch-from", str(three), "--branch-after", "0")
    cut = _load(cut)
    assert cut.pop("branched_from") == {"run": str(three), "after_task": 0}
    assert _numbers(cut) == _numbers(plain)
    # a resume of the branch keeps where it came from
    parser = run_cl.build_parser()
    args = parser.parse_args(["--out", str(branch), "--method", "hnppo", *SMOKE, "--updates-per-task", "2,4,2,2,2,2",
                              "--resume"])
    run_cl._check_out(branch, run_cl.config_record(run_cl.build_config(args, parser), args), True, parser)
    bad = [
        (["--branch-after", "0", "--restart-every", "1", "--restart-below", "1"], "the source restarted after chunks"),
        (["--branch-after", "0", "--eval-worlds", "3"], "differ in eval_worlds"),
        (["--branch-after", "0", "--updates-per-task", "1,2,2,2,2,2"], "would run 1"),
        (["--branch-after", "0", "--clip", "0.1"], "differ in hnppo"),
        (["--branch-after", "0", "--updates-per-task", "4,2,2,2,2,2"], "would run more"),
        (["--branch-after", "1"], "no task after position 1"),
        (["--branch-after", "0", "--tasks", "1,0"], "a branch's must be the same or their first ones"),
        (["--branch-after", "0", "--tasks", "0-2"], "a branch's must be the same or their first ones"),
        (["--branch-after", "0", "--seeds", "1,3"], "its seeds"),
    ]
    for extra, message in bad:
        out = tmp_path / "refused"
        with pytest.raises(SystemExit):
            _run(out, "hnppo", "--branch-from", str(src), *extra)
        assert message in capsys.readouterr().err, extra
        assert not out.exists(), extra
    with pytest.raises(SystemExit):
        _run(tmp_path / "r", "hnppo", "--branch-from", str(src))
    assert "--branch-from and --branch-after go together" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _run(tmp_path / "r", "hnppo", "--branch-from", str(tmp_path / "none"), "--branch-after", "0")
    assert "study.json not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _run(branch, "hnppo", "--branch-from", str(src), "--branch-after", "0", "--updates-per-task", "2,4,2,2,2,2")
    assert "already holds this study" in capsys.readouterr().err


def test_early_end_passes_the_unspent_budget_on(runs, monkeypatch, tmp_path):
    """--end-task-at / --carry-budget, with the chunk's training success replaced (a smoke run opens
    nothing): tasks 0 and 1 end after their first chunk when every seed clears the threshold, what they
    left unspent is added to the next task's budget (counted once: task 1's budget already holds task 0's
    leftover), and no seed runs more policy steps than the budgets sum to, resumed or not. One seed below
    the threshold keeps the task going for both; without --carry-budget each task keeps its own budget.
    The early end is host-side scheduling: the study's compiled programs are shared."""
    _, outs = runs
    parser = run_cl.build_parser()
    argv = ["--method", "ppo", "--out", "x", *SMOKE, "--updates-per-task", "2,4,2,2,2,2"]
    config = run_cl.build_config(parser.parse_args(argv + ["--end-task-at", "0.5", "--carry-budget"]), parser)
    assert config.program_key() == run_cl.build_config(parser.parse_args(argv), parser).program_key()
    real = study_lib.chunk_program(config.program_key())
    solved = {"seeds": (1.0, 1.0)}

    def chunk(carry, slot, task):
        carry, m = real(carry, slot, task)
        if int(task) in (0, 1):  # tasks 0 and 1 "solved" at the level given; task 2 never
            m = {**m, "train_success": np.broadcast_to(np.asarray(solved["seeds"])[:, None], m["train_success"].shape)}
        return carry, m

    monkeypatch.setattr(study_lib, "chunk_program", lambda key: chunk)
    tasks, seeds = (0, 1, 2), (1, 2)
    got = study_lib.run_study(config, tasks, seeds)
    assert got["task_chunks"] == [{"budget": 2, "run": 1, "ended_early": True},
                                  {"budget": 5, "run": 1, "ended_early": True},
                                  {"budget": 6, "run": 6, "ended_early": False}]
    assert got["env_steps_per_task"] == [64, 64, 6 * 64] and got["env_steps"] == 8 * 64  # the budgets' sum
    assert got["curves"][2]["env_steps"] == [64 * (c + 1) for c in range(6)]
    out = tmp_path / "resumed"
    study_lib.run_study(config, tasks, seeds, out, stop_after_task=1)
    resumed = study_lib.run_study(config, tasks, seeds, out, resume=True)
    assert _numbers(resumed) == _numbers(got)  # the carried chunks are read back from the record
    kept = study_lib.run_study(dataclasses.replace(config, protocol=dataclasses.replace(config.protocol,
                                                                                    carry_budget=False)), tasks, seeds)
    assert [c["budget"] for c in kept["task_chunks"]] == [2, 4, 2] and kept["env_steps"] == 4 * 64
    assert kept["curves"][:2] == got["curves"][:2]  # the same first chunks, then the same ends
    solved["seeds"] = (1.0, 0.4)
    one_short = study_lib.run_study(config, tasks, seeds)
    assert [(c["budget"], c["run"], c["ended_early"]) for c in one_short["task_chunks"]] == [
        (2, 2, False), (4, 4, False), (2, 2, False)]
    # The fixture's study, without the early end, reads as every task run whole.
    plain = _load(outs["ppo"])
    assert plain["task_chunks"] == [{"budget": 2, "run": 2, "ended_early": False}] * 2


def test_select_seeds_takes_each_seeds_slice_from_the_chosen_tree():
    import jax.numpy as jnp

    a = {"w": jnp.arange(6.0).reshape(3, 2), "n": None, "k": jnp.array([1, 2, 3], jnp.uint32)}
    b = {"w": -jnp.arange(6.0).reshape(3, 2), "n": None, "k": jnp.array([7, 8, 9], jnp.uint32)}
    got = study_lib.select_seeds(jnp.array([True, False, True]), a, b)
    np.testing.assert_array_equal(got["w"], [[0, 1], [-2, -3], [4, 5]])
    np.testing.assert_array_equal(got["k"], [1, 8, 3])
    assert got["n"] is None


def test_restart_check_window_best_reads_every_chunk_of_the_window():
    """restart_check='window-best': a seed restarts only where every chunk of the window is below
    restart_below; 'last' reads the window's last chunk alone. Both check only at the window's end, and the
    branch's replay of a recorded curve decides as the study loop does."""
    from hnppo_jax import branch
    from hnppo_jax.protocol import TaskProtocol
    from hnppo_jax.train import TrainConfig

    last, best = (TrainConfig(method="hnppo", protocol=TaskProtocol(restart_every=3, restart_check=k))
                  for k in ("last", "window-best"))
    stalled_seeds = lambda c, *a: c.protocol.stalled_seeds(*a)  # noqa: E731
    # seed 0 found something mid-window then dropped (the hnppo-fc-sched seed 31415 case); seed 1 never did;
    # seed 2 stalled in window 1 and found it early in window 2 only
    curves = [[0.0, 0.0, 0.0, 0.02, 0.04, 0.001], [0.0] * 6, [0.0, 0.0, 0.0, 0.3, 0.0, 0.0]]
    upto = lambda c: [s[:c] for s in curves]
    assert stalled_seeds(last, 3, 9, upto(3)) == stalled_seeds(best, 3, 9, upto(3)) == [True, True, True]
    assert stalled_seeds(last, 6, 9, upto(6)) == [True, True, True]
    assert stalled_seeds(best, 6, 9, upto(6)) == [False, True, False]
    assert stalled_seeds(best, 5, 9, upto(5)) == [False] * 3  # not a window's end
    assert stalled_seeds(best, 6, 6, upto(6)) == [False] * 3  # the task's last chunk restarts nothing
    with pytest.raises(ValueError, match="needs every chunk of the task"):
        stalled_seeds(best, 6, 9, [s[-1:] for s in curves])
    # the replay over a 7-chunk task (checks after chunks 3 and 6)
    curves = [c + [0.0] for c in curves]
    seven = lambda c: dataclasses.replace(c, updates_per_task=(7 * c.eval_every,) * 6)
    progress = {"curves": [{"train_success": curves}], "restarts": [[[3, 6], [3, 6], [3, 6]]],
                "task_chunks": [{"budget": 7, "run": 7, "ended_early": False}]}
    assert branch.replay_schedule(seven(last), [0], progress, 0)[1] == [[[3, 6], [3, 6], [3, 6]]]
    with pytest.raises(branch.BranchError, match="restarted after chunks"):
        branch.replay_schedule(seven(best), [0], progress, 0)
    progress["restarts"] = [[[3], [3, 6], [3]]]
    assert branch.replay_schedule(seven(best), [0], progress, 0)[1] == [[[3], [3, 6], [3]]]
    with pytest.raises(ValueError, match="restart_check must be one of"):
        TaskProtocol(restart_every=3, restart_check="best")


@pytest.mark.parametrize("method, folder", [("hnppo", "hnppo-alternate-0-5-3s"), ("hnppo-fc", "hnppo-fc-window-0-5-3s"),
                                            ("hnppo", "hnppo-heldout-0-5-3s"), ("ppo-stored", "ppo-stored-heldout-0-5-3s"),
                                            ("hnppo-fc", "hnppo-fc-heldout-0-5-3s")])
def test_the_adaptive_protocol_decides_as_the_committed_studies_did(method, folder):
    """The committed adaptive studies are what the main command gives (on the machine that ran them): the
    adaptive protocol, replayed on each committed study's training curves, ends every task and restarts
    every seed after the recorded chunks, each restart begun with the recorded start and network."""
    from pathlib import Path

    from hnppo_jax import branch

    run = Path(__file__).resolve().parent.parent / "docs" / "runs" / folder
    recorded = json.loads((run / "results.json").read_text())
    config = _config("--method", method)
    assert config.protocol.name == "adaptive"
    chunks, restarts = branch.replay_schedule(config, recorded["tasks"], recorded, len(recorded["tasks"]) - 1)
    assert chunks == recorded["task_chunks"] and restarts == recorded["restarts"]
    study_config = study_lib.config_from_study(json.loads((run / "study.json").read_text()))
    last = len(recorded["tasks"]) - 1
    assert branch._fired_restarts_start(config, recorded, last) == branch._fired_restarts_start(study_config, recorded, last)
    assert study_lib.study_identity(json.loads((run / "study.json").read_text()))["config"]["method"] == method


def test_a_branch_compares_the_attempt_a_fired_restart_would_be():
    """A restart after chunk 6 is attempt 2 at restart_every 3 and attempt 1 at 6 (other keys): a branch
    across that is refused; across an earlier/previous source that picks the same network it is not."""
    from hnppo_jax import branch
    from hnppo_jax.protocol import TaskProtocol
    from hnppo_jax.train import TrainConfig

    progress = {"restarts": [[[6], []], [[], []], [[6], []]]}
    every3, every6 = (TrainConfig(method="hnppo", protocol=TaskProtocol(restart_every=k)) for k in (3, 6))
    assert branch._fired_restarts_start(every3, progress, 0) != branch._fired_restarts_start(every6, progress, 0)
    hn = dataclasses.replace(every6.hnppo, task_start="previous")
    previous, earlier = (dataclasses.replace(every6, hnppo=hn, protocol=dataclasses.replace(every6.protocol, restart_source=s))
                         for s in ("previous", "earlier"))
    # position 0 has no earlier network: the same either way; position 2, attempt 1: task 1's vs task 0's
    assert branch._fired_restarts_start(previous, progress, 1) == branch._fired_restarts_start(earlier, progress, 1)
    assert branch._fired_restarts_start(previous, progress, 2) != branch._fired_restarts_start(earlier, progress, 2)


def test_compare_runs_each_method_as_run_cl_does_then_reports_and_resumes(runs, tmp_path, capsys):
    """experiments.compare: each method's study is run_cl's own (the same numbers as the fixture's), the report
    and compare.json come after; a second call resumes the finished studies (same numbers, no training). A
    bad method list, a bad flag or a folder holding another study stops it before anything is written."""
    from experiments import compare

    _, outs = runs
    argv = ["--methods", "ppo,hnppo", "--tasks", "0,1", "--seeds", "1,2", "--preset", "smoke", "--protocol", "paper",
            "--quiet"]
    out = tmp_path / "cmp"
    got = compare.main([*argv, "--out", str(out)])
    for m in ("ppo", "hnppo"):
        assert _numbers(_load(out / m)) == _numbers(_load(outs[m])), m
    assert "cmp/ppo" in (out / "RESULTS.md").read_text() and (out / "curves.png").is_file()
    summary = json.loads((out / "compare.json").read_text())["summary"]
    assert summary["hnppo"]["accuracy"] == got["results"]["hnppo"]["metrics"]["mean"]["accuracy"]
    again = compare.main([*argv, "--out", str(out)])
    assert _numbers(again["results"]["hnppo"]) == _numbers(got["results"]["hnppo"])
    assert "--resume" in compare.method_argv(compare.build_parser().parse_args([*argv, "--out", str(out)]), "ppo")
    capsys.readouterr()
    for bad, message in ((["--methods", "ppo,sac"], "unknown sac"), (["--methods", "ppo,ppo"], "twice"),
                         (["--methods", ","], "names no method"), (["--methods", "ppo", "--preset", "huge"],
                                                                   "unknown preset")):
        with pytest.raises(SystemExit):
            compare.main([*argv, *bad, "--out", str(tmp_path / "never")])
        assert message in capsys.readouterr().err, bad
    assert not (tmp_path / "never").exists()
    # hnppo's folder holds another study (other seeds): refused before ppo's study is begun
    other = tmp_path / "other"
    (other / "hnppo").mkdir(parents=True)
    study = json.loads((out / "hnppo" / "study.json").read_text())
    (other / "hnppo" / "study.json").write_text(json.dumps({**study, "seeds": [5, 6]}))
    with pytest.raises(SystemExit):
        compare.main([*argv, "--out", str(other)])
    assert "holds a different study" in capsys.readouterr().err and not (other / "ppo").exists()
