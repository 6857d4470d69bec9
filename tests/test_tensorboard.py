"""TensorBoard curves from run_cl (hnppo_jax.tensorboard), read back with TensorBoard's own reader."""

import errno
import json

import pytest

from experiments import run_cl

SMOKE = ["--method", "ppo", "--tasks", "0,1", "--seeds", "1,2", "--preset", "smoke", "--protocol", "paper", "--quiet"]
SCALARS = ("eval_success", "train_success", "train_reward", "restarts", "nonfinite_updates", "nonfinite_resets")


def _read(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


@pytest.mark.slow
def test_a_study_writes_every_curve_and_a_resume_appends_without_a_duplicated_step(tmp_path):
    """Per seed, every scalar at every chunk (step: the seed's policy steps), the steps/s, and the R matrix
    as an image after each task; a study stopped after task 0 (and a chunk of task 1 written past the
    checkpoint, as a kill leaves it) then resumed has each step once, with the resumed run's value."""
    from hnppo_jax.tensorboard import TensorBoardLog

    out = tmp_path / "study"
    run_cl.main([*SMOKE, "--out", str(out), "--stop-after-task", "0"])
    TensorBoardLog(out / "tensorboard", [1, 2])({  # what a run killed in task 1's first chunk left
        "kind": "chunk", "env_steps": 192, "position": 1, "steps_per_s": 1.0, "success": [7.0, 7.0],
        "train_success": [7.0, 7.0], "reward": [7.0, 7.0], "restarts": [0, 0], "nonfinite_updates": [0, 0],
        "nonfinite_resets": [0, 0]})
    run_cl.main([*SMOKE, "--out", str(out), "--resume"])
    results = json.loads((out / "results.json").read_text())
    acc = _read(out / "tensorboard")
    tags = set(acc.Tags()["scalars"])
    for seed in (1, 2):
        for name in SCALARS:
            assert f"seed_{seed}/{name}" in tags, (seed, name)
    assert "policy_steps_per_s" in tags and acc.Tags()["images"] == ["R_matrix"]
    for s, seed in enumerate((1, 2)):
        got = acc.Scalars(f"seed_{seed}/eval_success")
        assert [e.step for e in got] == [64, 128, 192, 256]  # 2 chunks of 64 policy steps per task, each once
        want = [v for c in results["curves"] for v in c["success"][s]]
        assert [e.value for e in got] == pytest.approx(want)
        reward = [e.value for e in acc.Scalars(f"seed_{seed}/train_reward")]
        assert reward == pytest.approx([v for c in results["curves"] for v in c["reward"][s]])
    images = acc.Images("R_matrix")
    assert [e.step for e in images] == [128, 256] and images[-1].width == images[-1].height == 2 * 24


@pytest.mark.slow
def test_no_tensorboard_and_a_full_disk(tmp_path, capsys, monkeypatch):
    """--no-tensorboard writes no events; ENOSPC while writing them ends the run with one line naming the
    events and --resume, as for every other output, and the resume goes on."""
    from hnppo_jax.tensorboard import TensorBoardLog

    off = tmp_path / "off"
    run_cl.main([*SMOKE, "--out", str(off), "--no-tensorboard", "--tasks", "0"])
    assert (off / "results.json").is_file() and not (off / "tensorboard").exists()
    full = tmp_path / "full"
    real = TensorBoardLog._write

    def no_space(self, event):
        if event.HasField("summary") and event.step >= 128:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, event)

    monkeypatch.setattr(TensorBoardLog, "_write", no_space)
    with pytest.raises(SystemExit) as exc:
        run_cl.main([*SMOKE, "--out", str(full)])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "writing the TensorBoard events in" in err and "No space left on device (ENOSPC)" in err
    assert "--resume" in err and "Traceback" not in err
    monkeypatch.undo()
    run_cl.main([*SMOKE, "--out", str(full), "--resume"])
    assert (full / "results.json").is_file()
    steps = [e.step for e in _read(full / "tensorboard").Scalars("seed_1/eval_success")]
    assert steps == sorted(set(steps)) and steps[-1] == 256


def test_a_terminal_gets_a_progress_bar_and_a_log_gets_plain_lines(tmp_path, monkeypatch, capsys):
    """On a terminal (and without --quiet) the lines go above a tqdm bar that follows the policy steps; in a
    log file, or with --quiet, there is no bar."""
    import sys

    parser = run_cl.build_parser()
    args = parser.parse_args([*SMOKE[:-1], "--out", str(tmp_path / "s"), "--no-tensorboard"])
    plain = print
    log, on_progress, close = run_cl.progress_callbacks(args, plain)
    assert log is plain and on_progress.bar is None  # pytest's captured stdout is not a terminal
    close()
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True, raising=False)
    log, on_progress, close = run_cl.progress_callbacks(args, plain)
    bar = on_progress.bar
    assert log is not plain and bar is not None and log == bar.write
    on_progress({"kind": "start", "env_steps": 64, "resumed": True, "rows": []})
    on_progress({"kind": "chunk", "env_steps": 128, "total_env_steps": 256})
    assert (bar.n, bar.total) == (128, 256)
    close()
    quiet = parser.parse_args([*SMOKE, "--out", str(tmp_path / "q"), "--no-tensorboard"])
    assert run_cl.progress_callbacks(quiet, plain)[0] is plain
