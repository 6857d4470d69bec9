"""The smoke studies the study, CLI, schedule, report and tool tests share: the settings, and helpers that run and
read them. The studies themselves are run once per test session by the ``runs`` fixture (tests/conftest.py)."""

import json

import pytest

from experiments import run_cl
from hnppo_jax import study as study_lib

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


OUTPUT_RULE = ["--update-rule", "output", "--hnet-init", "bias", "--lr", "1e-3", "--max-grad-norm", "0.5",
               "--adam-flavor", "torch"]


def _copy_without_task_1(src, out):
    """A copy of a finished smoke study as it was after task 0 (its task-1 checkpoint and outputs removed)."""
    import shutil

    shutil.copytree(src, out)
    for name in ("results.json", "curves.csv", "curves.png", "accuracy_matrix.png"):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "checkpoints" / "after_task_1")
    study_lib.progress_path(out / "checkpoints" / "after_task_1").unlink()


def _config(*argv):
    parser = run_cl.build_parser()
    return run_cl.build_config(parser.parse_args(["--out", "x", *argv]), parser)
