"""experiments.probes.discovery: attempts split at stall restarts, transfers left out, the per-window hazard."""

import json

import pytest

from experiments.probes import discovery


def _results(success, restarts=None, task=2, train=None):
    """One task, one curve per seed."""
    curve = {"task": task, "success": success, **({} if train is None else {"train_success": train})}
    return {"method": "hnppo", "tasks": [task], "seeds": list(range(len(success))), "wall_time_s": 1.0,
            "env_steps": 1, "accuracy_matrix": [[[0.0]] for _ in success],
            "curves": [curve], **({} if restarts is None else {"restarts": [restarts]})}


def test_attempts_split_at_restarts_and_found_counts_from_each_attempts_start():
    r = _results([[0, 0, 0, 0.6, 1.0, 1.0], [0, 0, 0.9, 1, 1, 1], [1, 1, 1, 1, 1, 1]], restarts=[[2], [], []])
    got = discovery.attempts(r, (2,), level=0.5)
    assert [(a["seed"], a["attempt"], a["chunks"], a["found"]) for a in got] == [
        (0, 0, 2, None), (0, 1, 4, 2), (1, 0, 6, 3), (2, 0, 6, 1)]
    assert discovery.attempts(r, (3,)) == []  # another task
    assert discovery.by_attempt(got) == [
        {"attempt": 0, "attempts": 3, "transfers": 1, "found_later": 1, "never": 1, "found_fraction": 2 / 3},
        {"attempt": 1, "attempts": 1, "transfers": 0, "found_later": 1, "never": 0, "found_fraction": 1.0}]
    later = [{"attempt": k, "found": None} for k in (3, 4, 7)] + [{"attempt": 2, "found": 1}]
    assert [(r["attempt"], r["attempts"], r["never"]) for r in discovery.by_attempt(later)] == [(2, 1, 0), ("3+", 3, 3)]


def test_hazard_leaves_out_transfers_and_attempts_too_short_for_a_window():
    items = [{"found": 1, "chunks": 6}, {"found": 2, "chunks": 6}, {"found": None, "chunks": 6},
             {"found": 5, "chunks": 6}, {"found": None, "chunks": 2}]
    rows = discovery.hazard(items, window=3)
    assert rows == [{"chunks": "1-3", "at_risk": 3, "found": 1, "hazard": pytest.approx(1 / 3)},
                    {"chunks": "4-6", "at_risk": 2, "found": 1, "hazard": 0.5}]


def test_cli_on_run_folders(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(_results([[0, 0, 0.6], [0, 0, 0]])))
    out = tmp_path / "d.json"
    summary = discovery.main([str(run), "--window", "3", "--out", str(out)])
    assert summary["found_later"] == 1 and summary["hazard"][0]["hazard"] == 0.5
    assert json.loads(out.read_text())["attempts"][0]["found"] == 3
    printed = capsys.readouterr().out
    assert "| 1-3 | 2 | 1 | 0.50 |" in printed and "| 0 | 2 | 0 | 1 | 1 | 0.50 |" in printed
    for bad, message in ((["--level", "0"], "--level"), (["--window", "0"], "--window")):
        with pytest.raises(SystemExit):
            discovery.main([str(run), *bad])
        assert message in capsys.readouterr().err


def test_early_check_counts_the_finds_it_would_cut_and_the_stalls_it_would_restart(tmp_path, capsys):
    """--check-at F: over attempts longer than F that did not transfer and were not found by F, a window-best
    check after chunk F cuts a later find whose training success stayed below the threshold, and restarts a
    never-found attempt below it, saving its chunks after F."""
    success = [[0, 0, 0, 0, 0.6, 1.0], [0, 0, 0, 0, 0.7, 1.0], [0] * 6, [0] * 6, [1.0] * 6, [0, 0.6, 1, 1, 1, 1]]
    train = [[0, 0.002, 0.003, 0.02, 0.5, 0.9], [0, 0.05, 0.0, 0.1, 0.6, 0.9], [0] * 6, [0, 0, 0.02, 0, 0, 0],
             [0.9] * 6, [0, 0.5, 0.9, 0.9, 0.9, 0.9]]
    items = discovery.attempts(_results(success, train=train), (2,))
    assert items[0]["train_success"] == train[0]
    got = discovery.early_check(items, at=3, below=0.01)
    # seed 4 transfers and seed 5 is found by chunk 3: neither counts
    assert got == {"at": 3, "below": 0.01, "found_after": 2, "cut": 1, "never": 2, "restarted": 1, "saved_chunks": 3}
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(_results(success, train=train)))
    assert discovery.main([str(run), "--check-at", "3"])["early_check"] == got
    assert "of 2 attempts that found the door later it cuts 1" in capsys.readouterr().out
    (run / "results.json").write_text(json.dumps(_results(success)))  # no training success recorded
    for bad, message in (([], "needs the training success"), (["--check-at", "0"], "--check-at"),
                         (["--check-at", "3", "--check-below", "2"], "--check-below")):
        with pytest.raises(SystemExit):
            discovery.main([str(run), *(bad if bad else ["--check-at", "3"])])
        assert message in capsys.readouterr().err


def test_doors_opened_counts_seeds_per_task_and_per_door_kind(tmp_path, capsys):
    """A door counts as opened where R[t][t] reaches the level; the kinds follow the task table (tasks 0-1
    pull bars, 2-3 lever pulls, 4-5 lever pushes); a level outside (0, 1] is refused before anything runs."""
    from experiments.probes import doors_opened

    assert [doors_opened.door_kind(t) for t in range(6)] == ["pull bar"] * 2 + ["lever pull"] * 2 + ["lever push"] * 2
    eye = [[1.0 if i == j else 0.0 for j in range(6)] for i in range(6)]
    half = [[0.49 if i == j and i >= 4 else v for j, v in enumerate(row)] for i, row in enumerate(eye)]
    r = {"method": "hnppo-fc", "tasks": list(range(6)), "seeds": [100, 200], "wall_time_s": 1.0, "env_steps": 1,
         "accuracy_matrix": [eye, half]}
    assert doors_opened.opened(r) == {0: 2, 1: 2, 2: 2, 3: 2, 4: 1, 5: 1}
    assert doors_opened.opened(r, level=0.4) == {t: 2 for t in range(6)}
    assert doors_opened.by_kind([r, r]) == {"pull bar": (8, 8), "lever pull": (8, 8), "lever push": (4, 8)}
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "results.json").write_text(json.dumps(r))
    assert doors_opened.main([str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "task 4 1/2" in out and "lever push: 2 of 4 (50%)" in out
    with pytest.raises(SystemExit):
        doors_opened.main([str(tmp_path / "run"), "--level", "0"])


def test_each_attempt_is_labelled_with_the_start_its_protocol_gave_it():
    """The cpu preset's adaptive protocol (reset-then-earlier): a task's own start, then restart 1 at the
    previous network with its output reset, restart K >= 2 at the network K positions back; the label comes
    from the restart's chunk (its attempt number), not from its index among the seed's attempts."""
    from smoke_studies import _config

    config = _config("--method", "ppo-stored", "--preset", "cpu", "--protocol", "adaptive")
    tasks = [0, 1, 2, 3]
    assert discovery.start_label(config, tasks, 2, 0) == "task start: previous"
    assert discovery.start_label(config, tasks, 2, 6) == "restart: previous-output-reset"
    assert discovery.start_label(config, tasks, 2, 12) == "restart: previous from task 0's network"
    assert discovery.start_label(config, tasks, 3, 12) == "restart: previous from task 1's network"
    fresh = _config("--method", "ppo", "--preset", "cpu", "--protocol", "adaptive")
    assert discovery.start_label(fresh, tasks, 2, 6) == "restart: fresh"
    items = [{"start": "restart: fresh", "found": None}, {"start": "task start: previous", "found": 1},
             {"start": "task start: previous", "found": 4}, {"start": "restart: fresh", "found": 2}]
    assert discovery.by_start(items) == [
        {"start": "task start: previous", "attempts": 2, "transfers": 1, "found_later": 1, "never": 0,
         "found_fraction": 1.0},
        {"start": "restart: fresh", "attempts": 2, "transfers": 0, "found_later": 1, "never": 1,
         "found_fraction": 0.5}]
