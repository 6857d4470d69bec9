"""Test session setup.

Synchronous CPU dispatch, as experiments.run_cl uses: the host waits for every result anyway, and it keeps
one program running at a time on the 2-core machines. Offscreen OpenGL for the render tests.
"""

from experiments.render import choose_gl

choose_gl()  # MUJOCO_GL is read when mujoco is imported: set it (as the render command does) before that

import jax  # noqa: E402

jax.config.update("jax_cpu_enable_async_dispatch", False)

import pytest  # noqa: E402

from smoke_studies import EXTRA, METHODS, _run  # noqa: E402


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    """The smoke study of every method (two tasks, two seeds), run once per session and read by the study,
    CLI, schedule, report and tool tests. Returns (root, {method: folder})."""
    root = tmp_path_factory.mktemp("runs")
    outs = {}
    for m in METHODS:
        outs[m] = root / m
        _run(outs[m], m, *EXTRA.get(m, []))
    return root, outs


def pytest_collection_modifyitems(config, items):
    """A test that reads the session's smoke studies waits for all six of them: it is in the slow tier, and
    in one xdist group, so the studies run once, on one worker. Every other test is grouped by its file, so a
    module-scoped fixture or a module's compiled function is built once (pyproject: --dist loadgroup)."""
    for item in items:
        if "runs" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
            item.add_marker(pytest.mark.xdist_group("smoke-studies"))
        else:
            item.add_marker(pytest.mark.xdist_group(item.path.name))
