"""The report and compare programs: tables, readings and the comparison run from results.json files.

The six smoke studies are the session fixture ``runs`` (tests/conftest.py)."""

import json

import numpy as np
import pytest

from hnppo_jax.metrics import cl_metrics

from smoke_studies import _run, _load, _numbers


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
    # the report reads the trainer's method lists without importing the trainer (no jax at its import)
    import subprocess
    import sys
    code = "import sys, experiments.report; print('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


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


def test_a_run_with_the_base_vector_gets_its_own_row_label():
    """compact-base's runs are hnppo-fc with a base vector: labelled apart, so a protocol table shows them
    beside compact-adaptive's hnppo-fc instead of one replacing the other."""
    from experiments.report import run_label

    def run(method, **hn):
        return {"method": method, "config": {"hnppo": {"beta": 5.0, **hn}}}

    assert run_label(run("hnppo-fc", base_vector=True)) == "hnppo-fc+base"
    assert run_label(run("hnppo-fc", base_vector=False)) == "hnppo-fc"
    assert run_label(run("hnppo-fc", beta=0.0)) == "hnppo-fc-beta0"
    # A compact run whose beta is not its preset's (H10's 0.5 on compact-base's 5) gets a row of its own.
    compact = {"chunk_size": 256, "base_vector": True}
    assert run_label({**run("hnppo-fc", **compact, beta=0.5), "preset": "compact-base"}) == \
        "hnppo-fc+base (beta 0.5)"
    assert run_label({**run("hnppo-fc", **compact), "preset": "compact-base"}) == "hnppo-fc+base"
    # and one with the task's own log std (H11)
    assert run_label({**run("hnppo-fc", **compact, own_log_std=True), "preset": "compact-base"}) == \
        "hnppo-fc+base+own-std"
    # and one with a stored mean layer per task (H15)
    assert run_label({**run("hnppo-fc", **compact, task_heads=True), "preset": "compact-base"}) == \
        "hnppo-fc+base+heads"
    # and one whose tasks start at a drawn embedding under restarts (H12); the compact preset's drawn start
    # under the paper protocol is that preset's own row
    def with_protocol(r, name):
        return {**r, "config": {**r["config"], "protocol": {"name": name}}, "preset": "compact-base"}

    assert run_label(with_protocol(run("hnppo-fc", **compact, task_start="drawn"), "custom")) == \
        "hnppo-fc+base (drawn start)"
    assert run_label(with_protocol(run("hnppo-fc", **compact, task_start="previous-embedding"), "custom")) == \
        "hnppo-fc+base"
    assert run_label(with_protocol(run("hnppo", chunk_size=256, task_start="drawn"), "paper")) == "hnppo"
    # and one whose tasks start at the previous embedding only where it transfers (H13)
    assert run_label(with_protocol(run("hnppo-fc", **compact, task_start="embedding-gated"), "custom")) == \
        "hnppo-fc+base (gated start)"
    assert run_label({"method": "ppo", "config": {}}) == "ppo"


def test_held_out_sets_of_one_configuration_are_pooled_and_nothing_else_is():
    """A configuration run on both held-out seed sets is read on their seeds together; a rerun on the same
    seeds, a tuning-seed run, another config or a shorter study stays out of the pooled row."""
    from experiments.report import pooled_held_out, pooled_table
    from hnppo_jax.metrics import interval_estimates

    def run(folder, seeds, acc, beta=5.0, tasks=range(6)):
        return {"label": "hnppo-fc+base", "method": "hnppo-fc", "preset": "compact-base", "folder": folder,
                "config": {"hnppo": {"beta": beta}, "protocol": {"name": "custom"}}, "tasks": list(tasks),
                "seeds": list(seeds),
                "metrics": {"per_seed": [{"accuracy": a, "remembering": 1.0 - a / 10} for a in acc]}}

    first = run("a", (100, 200, 300), (0.95, 0.53, 0.95))
    second = run("b", (400, 500, 600), (0.9, 0.7, 0.99))
    [p] = pooled_held_out([first, second])
    assert p["seeds"] == [100, 200, 300, 400, 500, 600] and p["folders"] == ["a", "b"]
    assert p["accuracy"] == interval_estimates([0.95, 0.53, 0.95, 0.9, 0.7, 0.99])
    assert p["accuracy"]["n"] == 6 and p["protocol"] == "custom"
    table = "\n".join(pooled_table([first, second]))
    assert "100,200,300,400,500,600" in table and f"{p['accuracy']['iqm']:.3f}" in table
    # the folders' order changes nothing: the row reads its seeds in seed order
    [q] = pooled_held_out([second, first])
    assert q["seeds"] == p["seeds"] and q["accuracy"] == p["accuracy"] and q["folders"] == ["b", "a"]
    # nothing to pool
    assert pooled_held_out([first]) == []
    assert pooled_held_out([first, run("c", (100, 200, 300), (1, 1, 1))]) == []  # the same seeds again
    assert pooled_held_out([first, run("d", (1, 27182, 31415), (1, 1, 1))]) == []  # tuning seeds
    assert pooled_held_out([first, run("e", (400, 500, 600), (1, 1, 1), beta=0.5)]) == []  # another config
    assert pooled_held_out([first, run("f", (400, 500, 600), (1, 1, 1), tasks=range(3))]) == []
    # the preset's name is not part of a configuration: its recorded config is
    [r] = pooled_held_out([first, {**run("g", (400, 500, 600), (1, 1, 1)), "preset": "cpu"}])
    assert r["seeds"] == [100, 200, 300, 400, 500, 600]
    assert pooled_table([first]) == []


def _six_task_folder(tmp_path, name, method, seeds, accuracy, drop_hnppo=()):
    """A results.json whose seed s has A = accuracy[i] and REM 1 (the lower triangle at that value), with
    the config of a committed ppo-stored study; ``drop_hnppo`` removes fields as a record from before them."""
    from pathlib import Path

    config = json.loads((Path(__file__).parents[1] / "docs/runs/ppo-stored-fifth-0-5-3s/results.json").read_text())["config"]
    for field in drop_hnppo:
        del config["hnppo"][field]
    folder = tmp_path / name
    folder.mkdir()
    matrices = [np.tril(np.full((6, 6), a)).tolist() for a in accuracy]
    (folder / "results.json").write_text(json.dumps({
        "method": method, "tasks": list(range(6)), "seeds": list(seeds), "preset": "cpu", "config": config,
        "accuracy_matrix": matrices, "env_steps": 1, "wall_time_s": 60.0}))
    return str(folder)


def test_paired_differences_read_two_configurations_seed_by_seed_and_refuse_mismatched_sides(tmp_path, capsys):
    """--paired pools each side over disjoint seeds (an older record with fewer config fields pools with a
    newer one), pairs the sides by seed, and refuses sides that cannot be paired before writing anything."""
    from pathlib import Path

    from experiments.report import load_run, main, paired_side
    from hnppo_jax.metrics import interval_estimates

    stored_a = _six_task_folder(tmp_path, "stored-a", "ppo-stored", (1000, 1100, 1200), (0.9, 0.8, 0.99))
    stored_b = _six_task_folder(tmp_path, "stored-b", "ppo-stored", (1300, 1400, 1500), (0.7, 0.85, 0.99),
                                drop_hnppo=("own_log_std", "task_heads"))
    tuned_a = _six_task_folder(tmp_path, "tuned-a", "ppo-finetune", (1000, 1100, 1200), (0.5, 0.5, 0.6))
    tuned_b = _six_task_folder(tmp_path, "tuned-b", "ppo-finetune", (1300, 1400, 1500), (0.6, 0.4, 0.5))
    out = tmp_path / "page.md"
    main([stored_a, tuned_a, "--paired", f"{stored_a},{stored_b}", f"{tuned_a},{tuned_b}", "--out", str(out)])
    text = out.read_text()
    from experiments.report import run_protocol

    protocol = run_protocol(load_run(Path(stored_a)))  # each side is named with its protocol
    row = next(line for line in text.splitlines() if line.startswith(f"| ppo-stored, {protocol} (`"))
    assert "1000,1100,1200,1300,1400,1500" in row and "+0.400 / +0.300 / +0.390 / +0.100 / +0.450 / +0.490" in row
    def own_a(*folders):  # each side's own A on the shared seeds, as the report reads it
        return interval_estimates([d["accuracy"] for f in folders for d in load_run(Path(f))["metrics"]["per_seed"]])

    stored, tuned = own_a(stored_a, stored_b), own_a(tuned_a, tuned_b)
    assert f"| {stored['iqm']:.3f} [{stored['low']:.3f}, {stored['high']:.3f}] | {tuned['iqm']:.3f} [" in row
    assert row.endswith(f"| ppo-stored, {protocol} ahead |") and "--paired" in text.splitlines()[2]
    side = paired_side([json.loads((tmp_path / "stored-a" / "results.json").read_text()) | {"folder": "a",
                        "label": "ppo-stored", "metrics": {"per_seed": [{"accuracy": 1, "remembering": 1}] * 3}}])
    assert side["accuracy"] == {1000: 1, 1100: 1, 1200: 1}

    def refused(*pair):
        target = tmp_path / "refused.md"
        with pytest.raises(SystemExit) as exit_:
            main([stored_a, "--paired", *pair, "--out", str(target)])
        assert not target.exists()
        return capsys.readouterr().err + str(exit_.value.code)

    assert "same seeds on both sides" in refused(stored_a, tuned_b)
    assert "one configuration only" in refused(f"{stored_a},{tuned_b}", f"{tuned_a},{stored_b}")
    assert "repeat a seed" in refused(f"{stored_a},{stored_a}", f"{tuned_a},{tuned_a}")
    short = tmp_path / "short"
    short.mkdir()
    (short / "results.json").write_text(json.dumps({**json.loads((tmp_path / "tuned-a" / "results.json").read_text()),
                                                    "tasks": [0, 1], "accuracy_matrix": [[[1, 0], [1, 1]]] * 3}))
    assert "six-task studies only" in refused(stored_a, str(short))
    assert "nowhere/results.json not found" in refused(stored_a, str(tmp_path / "nowhere"))
