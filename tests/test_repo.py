"""The repository as a newcomer finds it: the run index in step with the folders, a one-screen README, no
pointer outside the clone, no study evidence in the library's docstrings."""

import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

from experiments import runs_index

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "docs" / "runs"


def _tracked_text_files():
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        paths = [ROOT / p for p in out.split()]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (an sdist): every file
        paths = [p for p in ROOT.rglob("*") if ".git" not in p.parts]
    return [p for p in paths if p.is_file() and p.suffix in {".py", ".md", ".toml", ".json", ".cfg", ".txt", ""}
            and "egg-info" not in str(p)]


def test_the_run_index_is_in_step_with_the_folders():
    assert runs_index.main(["--runs", str(RUNS), "--check"]) == 0


def test_the_run_index_names_what_is_out_of_step(tmp_path, capsys):
    runs = tmp_path / "runs"
    shutil.copytree(RUNS / "ppo-144-0-5-3s", runs / "ppo-144-0-5-3s")
    (runs / "archive").mkdir()
    (runs / "catalog.toml").write_text(
        '[ppo-144-0-5-3s]\nquestion = "q"\nstatus = "superseded"\nsuperseded_by = "gone"\ncommand = "c"\n'
        '[missing]\nquestion = "q"\nstatus = "fancy"\ncommand = "c"\n')
    (runs / "stray").mkdir()
    assert runs_index.main(["--runs", str(runs)]) == 1
    err = capsys.readouterr().err
    for line in ("folder stray has no entry", "catalog entry missing has no folder", "status 'fancy'",
                 "ppo-144-0-5-3s is superseded but outside archive/", "superseded by 'gone', which has no entry"):
        assert line in err, line
    assert not (runs / "INDEX.md").exists()  # nothing written on a problem
    (runs / "catalog.toml").write_text('[ppo-144-0-5-3s]\nquestion = "q"\nstatus = "current"\ncommand = "c"\n')
    shutil.rmtree(runs / "stray")
    assert runs_index.main(["--runs", str(runs), "--check"]) == 1  # no INDEX.md yet
    assert runs_index.main(["--runs", str(runs)]) == 0
    text = (runs / "INDEX.md").read_text()
    assert "| [`ppo-144-0-5-3s`](ppo-144-0-5-3s) | q | ppo | paper | 1,27182,31415 | A 0.289 / REM 0.414 |" in text
    assert runs_index.main(["--runs", str(runs), "--check"]) == 0
    (runs / "catalog.toml").write_text("[broken")
    with pytest.raises(SystemExit) as exc:
        runs_index.main(["--runs", str(runs)])
    assert exc.value.code == 2 and "catalog.toml" in capsys.readouterr().err


def test_every_current_run_is_a_study_and_every_superseded_one_names_its_successor():
    catalog = tomllib.loads((RUNS / "catalog.toml").read_text())
    for name, entry in catalog.items():
        if entry["status"] == "current":
            assert (RUNS / name / "results.json").is_file(), name
        if entry["status"] == "superseded":
            assert catalog[entry["superseded_by"]]["status"] in runs_index.STATUSES
            assert (RUNS / "archive" / name).is_dir(), name


def test_the_readme_is_a_front_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 15_000
    for command in ('pip install -e ".[dev]"', "python -m pytest -q", "python -m experiments.run_cl"):
        assert command in text
    for link in re.findall(r"\]\(([^)#]+)\)", text):  # every relative link resolves in the clone
        if not link.startswith("http"):
            assert (ROOT / link).exists(), link


def test_nothing_points_outside_the_repository():
    outside = "../" + "shared"  # spelled in two parts so that this file does not match itself
    offenders = [str(p.relative_to(ROOT)) for p in _tracked_text_files() if outside in p.read_text(errors="ignore")]
    assert offenders == []


def test_library_docstrings_name_no_run_folder():
    """Evidence (run folders, a study's numbers) lives in docs/DECISIONS.md; the library says what it does."""
    offenders = []
    for package in ("hnppo_jax", "door_mjx"):
        for path in (ROOT / package).rglob("*.py"):
            for i, line in enumerate(path.read_text().splitlines(), 1):
                if "docs/runs" in line or re.search(r"\b\w+-0-\d(-3s)?\b", line):
                    offenders.append(f"{path.relative_to(ROOT)}:{i}")
    assert offenders == []
