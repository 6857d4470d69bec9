"""The programs around a study: evaluate, render, partial results, the task-start probe, soak and kill-resume.

The six smoke studies are the session fixture ``runs`` (tests/conftest.py)."""

import json

import numpy as np
import pytest

from experiments import run_cl

from smoke_studies import _load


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


def test_same_numbers_names_the_keys_that_differ_and_refuses_an_unknown_commit(capsys):
    from experiments.reliability import same_numbers

    assert same_numbers.compare({"a": 1, "b": [1, 2]}, {"a": 1, "b": [1, 2]}) == []
    assert same_numbers.compare({"a": 1, "b": [1, 2]}, {"a": 2, "b": [1, 2], "c": 0}) == ["a", "c"]
    assert same_numbers.after_over_before(200.0, 100.0) == 0.5 and same_numbers.after_over_before(None, 1.0) is None
    # A config field only the working tree has (an option added since the commit) is listed, not a difference;
    # a changed or dropped one is.
    old = {"config": {"hnppo": {"beta": 5.0}}, "a": 1}
    grown = {"config": {"hnppo": {"beta": 5.0, "own_log_std": False}}, "a": 1}
    assert same_numbers.compare(old, grown) == []
    assert same_numbers.config_changes(old["config"], grown["config"]) == ([], ["hnppo.own_log_std"])
    assert same_numbers.compare(grown, old) == ["config"]
    assert same_numbers.compare(old, {"config": {"hnppo": {"beta": 0.5}}, "a": 1}) == ["config"]
    # Rounds alternate their order, so a drift over the session weighs on both sides.
    assert [same_numbers.round_order(r) for r in range(3)] == [("before", "after"), ("after", "before"),
                                                               ("before", "after")]
    for argv, message in ((["--before", "no-such-revision-xyz"], "not a commit"),
                          (["--before", "HEAD", "--rounds", "0"], "--rounds must be positive")):
        with pytest.raises(SystemExit) as exc:
            same_numbers.main(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_step_size_probe_measures_every_actor_layer_and_refuses_bad_input(runs, tmp_path, capsys):
    import jax.numpy as jnp

    from experiments.probes import step_size
    from smoke_studies import SMOKE

    # the relative change: ||a - b|| / ||b|| per seed, averaged; a zero layer is divided by 1
    before = {"w": jnp.ones((2, 4)), "b": jnp.zeros((2, 3))}
    after = {"w": jnp.stack([jnp.ones(4) * 2, jnp.ones(4)]), "b": jnp.ones((2, 3))}
    np.testing.assert_allclose(list(step_size.layer_changes(before, after).values()), [np.sqrt(3), 0.5], rtol=1e-6)
    rows = step_size.main(["--chunks", "2", "--out", str(tmp_path / "p.json"), "--", "--method", "ppo", *SMOKE])
    assert [r["chunk"] for r in rows] == [1, 2] and json.loads((tmp_path / "p.json").read_text())["chunks"] == rows
    assert all(np.isfinite(r["approx_kl"]) for r in rows)
    assert rows[0]["relative_change"]["mean/weight"] > 0 and len(rows[0]["train_success"]) == 2
    with pytest.raises(SystemExit):
        step_size.main(["--chunks", "0", "--", "--method", "ppo", *SMOKE])
    assert "--chunks must be >= 1" in capsys.readouterr().err


def test_start_action_probe_reads_each_kept_network_at_the_next_tasks_reset_and_refuses_what_it_cannot(runs, capsys):
    """experiments.probes.start_action: what it reports for a kept network is the mean action, at the next
    task's fresh envs, of that task's network as the checkpoint holds it (the next task's start keeps it),
    per seed; a PPO study, a missing checkpoint and bad attempts are refused in a line."""
    import jax

    from experiments.probes import start_action
    from hnppo_jax import study as study_lib
    from hnppo_jax.networks import actor_apply

    _, outs = runs
    got = start_action.main([str(outs["hnppo"]), "--after", "0", "--attempts", "0,1"])
    assert [a["attempt"] for a in got["attempts"]] == [0, 1] and got["task"] == 1
    assert np.array(got["attempts"][0]["new"]).shape == (2, 6) and list(got["attempts"][0]["kept"]) == [0]
    study = json.loads((outs["hnppo"] / "study.json").read_text())
    config = study_lib.config_from_study(study).without_schedule()
    seeds = jax.numpy.asarray(study["seeds"], jax.numpy.uint32)
    progs = study_lib.agent_programs(config)
    agents = progs["init"](seeds)
    agents, _, _ = study_lib.load_checkpoint(outs["hnppo"] / "checkpoints" / "after_task_0", agents,
                                             progs["actor"](agents, 0))
    kept = progs["actor"](agents, 0)  # task 0's network as the checkpoint holds it, before any start
    for a in got["attempts"]:
        carry, _ = study_lib.begin_task(config, progs, study_lib.reset_program(config.env, config.num_envs), seeds,
                                        agents, 1, 1, attempt=a["attempt"])
        stored = np.asarray(jax.vmap(actor_apply)(kept, carry.env_state.obs)[0]).mean(1)
        np.testing.assert_allclose(a["kept"][0], stored, atol=2e-3)  # the probe rounds to 3 places
    assert got["ppo_init_size"] < 0.05 and "attempt 1 seed 2" in capsys.readouterr().out
    for argv, message in (([str(outs["ppo"]), "--after", "0"], "a ppo study"),
                          ([str(outs["hnppo"]), "--after", "4"], "not a finished checkpoint"),
                          ([str(outs["hnppo"]), "--after", "1"], "no task after position 1")):
        with pytest.raises(SystemExit, match=message):
            start_action.main(argv)
    with pytest.raises(SystemExit):
        start_action.main([str(outs["hnppo"]), "--after", "0", "--attempts", "x"])
    assert "--attempts must be integers" in capsys.readouterr().err


def test_log_std_probe_reads_the_std_each_task_generates_and_refuses_what_it_cannot_read(runs, capsys):
    """experiments.probes.log_std: task 1's start records task 0's network as theta left it, so the probe's
    task-0 figure after task 0 (generated from that checkpoint's theta and embedding) is the log std of
    the record in the next checkpoint, read from the flat vector's layout; a PPO study and a missing
    checkpoint are refused in a line."""
    import orbax.checkpoint as ocp

    from experiments.probes import log_std
    from hnppo_jax import study as study_lib

    _, outs = runs
    got = log_std.main([str(outs["hnppo"]), "--after", "1"])
    assert got["after"] == 1 and np.array(got["per_seed"]).shape == (2, 2) and got["base"] is None
    got = log_std.main([str(outs["hnppo"]), "--after", "0"])
    assert np.array(got["per_seed"]).shape == (2, 1)
    agents = ocp.PyTreeCheckpointer().restore((outs["hnppo"] / "checkpoints" / "after_task_1").absolute())["agents"]
    config = study_lib.config_from_study(json.loads((outs["hnppo"] / "study.json").read_text()))
    record = np.asarray(agents["targets"])[:, 0, log_std.log_std_slice(config.hnppo.network)].mean(-1)
    np.testing.assert_allclose(np.array(got["per_seed"])[:, 0], record, atol=1e-4)  # the probe rounds to 4 places
    assert "seed 1: task 0" in capsys.readouterr().out
    for argv, message in (([str(outs["ppo"])], "a ppo study"), ([str(outs["hnppo"]), "--after", "4"], "no checkpoint after task 4")):
        with pytest.raises(SystemExit, match=message):
            log_std.main(argv)
