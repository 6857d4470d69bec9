"""The replay that says whether another protocol would have changed a finished study (no training)."""

import dataclasses
import json
from pathlib import Path

import pytest

RUNS = Path(__file__).resolve().parent.parent / "docs" / "runs"


def test_a_protocol_that_decides_alike_on_a_run_would_repeat_it_and_one_that_does_not_names_where():
    """The store's tuning row under adaptive-by-door: every fired restart begins alike, so the probe says
    the run repeats, and the committed run under that protocol (same machine) is indeed the same numbers.
    H16's rerun under the embedding form parts at its first restart at task 2. A schedule that restarts
    at other chunks parts where the replay of the training success first differs."""
    from experiments.probes.same_attempts import compare, main
    from hnppo_jax.branch import first_parting
    from hnppo_jax.study import config_from_study

    store = compare(RUNS / "ppo-stored-0-5-3s", "adaptive-by-door")
    assert store["same"] and store["parts"] is None and store["recorded_protocol"] == "adaptive"
    ran = [json.loads((RUNS / f / "results.json").read_text()) for f in ("ppo-stored-0-5-3s", "ppo-stored-bydoor-0-5-3s")]
    for key in ("accuracy_matrix", "curves", "restarts", "task_chunks"):
        assert ran[0][key] == ran[1][key], key
    rows = main([str(RUNS / "compact-fc-base-gated-heads-rerun-0-5-3s"), "--protocol", "adaptive-embedding-by-door"])
    assert not rows[0]["same"]
    assert rows[0]["parts"].startswith("task position 2 (task 2): the restart after chunk 6 began as attempt 1 "
                                       "with start drawn")
    assert "would begin as attempt 1 with start previous-embedding" in rows[0]["parts"]
    assert compare(RUNS / "compact-fc-base-gated-heads-bydoor-0-5-3s", "adaptive-embedding-by-door")["same"]
    progress = json.loads((RUNS / "ppo-stored-0-5-3s" / "results.json").read_text())
    old = config_from_study(json.loads((RUNS / "ppo-stored-0-5-3s" / "study.json").read_text()))
    every3 = dataclasses.replace(old, protocol=dataclasses.replace(old.protocol, restart_every=3))
    assert "the source restarted after chunks" in first_parting(old, every3, progress["tasks"], progress, 5)


def test_the_replay_refuses_what_it_cannot_compare(tmp_path, capsys):
    from experiments.probes.same_attempts import main

    def refused(*argv):
        with pytest.raises(SystemExit):
            main([*argv])
        return capsys.readouterr().err

    assert "results.json not found" in refused(str(tmp_path), "--protocol", "adaptive")
    assert "scales the budgets otherwise" in refused(str(RUNS / "ppo-stored-0-5-3s"), "--protocol", "paper")
    err = refused(str(RUNS / "compact-fc-base-gated-heads-rerun-0-5-3s"), "--protocol", "adaptive-by-door")
    assert "compact-fc-base-gated-heads-rerun-0-5-3s" in err and "chunked hypernetwork" in err
    assert "invalid choice" in refused(str(RUNS / "ppo-stored-0-5-3s"), "--protocol", "nope")
