"""experiments.discovery: attempts split at stall restarts, transfers left out, the per-window hazard."""

import json

import pytest

from experiments import discovery


def _results(success, restarts=None, task=2):
    """One task, one curve per seed."""
    return {"method": "hnppo", "tasks": [task], "seeds": list(range(len(success))), "wall_time_s": 1.0,
            "env_steps": 1, "accuracy_matrix": [[[0.0]] for _ in success],
            "curves": [{"task": task, "success": success}], **({} if restarts is None else {"restarts": [restarts]})}


def test_attempts_split_at_restarts_and_found_counts_from_each_attempts_start():
    r = _results([[0, 0, 0, 0.6, 1.0, 1.0], [0, 0, 0.9, 1, 1, 1], [1, 1, 1, 1, 1, 1]], restarts=[[2], [], []])
    got = discovery.attempts(r, (2,), level=0.5)
    assert [(a["seed"], a["attempt"], a["chunks"], a["found"]) for a in got] == [
        (0, 0, 2, None), (0, 1, 4, 2), (1, 0, 6, 3), (2, 0, 6, 1)]
    assert discovery.attempts(r, (3,)) == []  # another task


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
    assert "| 1-3 | 2 | 1 | 0.50 |" in capsys.readouterr().out
    for bad, message in ((["--level", "0"], "--level"), (["--window", "0"], "--window")):
        with pytest.raises(SystemExit):
            discovery.main([str(run), *bad])
        assert message in capsys.readouterr().err
