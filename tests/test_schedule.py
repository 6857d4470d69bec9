"""The task protocol's decisions inside a study: stall restarts and their sources, the early end, the transfer
gate, branches, and replays of the committed studies.

The six smoke studies are the session fixture ``runs`` (tests/conftest.py)."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import run_cl
from experiments.presets import PRESETS
from hnppo_jax import study as study_lib

from smoke_studies import SMOKE, _config, _run, _load, _numbers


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


@pytest.mark.slow
def test_transfer_gate_keeps_or_resets_on_the_measured_success():
    """make_agent's gated begin: the recorded transfer is the previous slot's actor's success on the new
    task's training worlds (the same function, the same key), and the threshold picks between the previous
    start and the output-reset start exactly."""
    import jax

    from door_mjx.env import EnvConfig
    from hnppo_jax.evaluate import make_train_world_success
    from hnppo_jax import train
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
    does. Settings where the two starts are one, or the task start is drawn, are refused. With
    --pull-restart-start the start is the door's (a pull door keeps the previous network, a push door takes
    --restart-start), checked against the probe's repeat of each first restart."""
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
    # By the kind of door (H18): tasks 0, 4, 2 put a push door between two pull doors. Each first restart
    # is the one the probe repeats from the checkpoint with that door's start and attempt 1's keys: the
    # output reset at the push door (position 1), the previous network kept whole at the pull door after it.
    by_door = tmp_path / "by-door"
    _run(by_door, "hnppo", *restart[2:], "--tasks", "0,4,2", "--pull-restart-start", "previous")
    got = _load(by_door)
    assert got["config"]["protocol"]["pull_restart_start"] == "previous"
    assert got["restarts"] == [[[1], [1]], [[1], [1]], [[1, 2], [1, 2]]]
    assert got["curves"][0] == plain["curves"][0]  # position 0 has no earlier network: restarts as before
    for after, start in ((0, "previous-output-reset"), (1, "previous")):
        probe = probe_task_start.main([str(by_door), "--after-task", str(after), "--task-start", start,
                                       "--attempts", "1", "--chunks", "1"])
        assert probe["curve"][0]["reward"] == pytest.approx(
            [got["curves"][after + 1]["reward"][s][1] for s in range(2)], rel=1e-6), start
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


# Issue 30 target 1's configuration: the full hypernetwork under the paper rule (its pilot and its study).
PAPER_FULL_FLAGS = ("--protocol", "adaptive-embedding", "--update-rule", "paper", "--hnet-init", "bias", "--task-start",
                    "previous-embedding", "--head-lr", "1.5e-5", "--head-bias-lr", "1e-3", "--hidden-lr", "1e-7",
                    "--embedding-lr", "1e-4")
# The flags a replayed study ran with beside its preset (H10: compact-base at a softer penalty; H11: the
# task's own log std; H15: a stored mean layer per task).
REPLAYED_FLAGS = {"compact-fc-base-beta05-0-5-3s": ("--beta", "0.5"),
                  "compact-fc-base-beta05-heldout-0-5-3s": ("--beta", "0.5"),
                  "compact-fc-base-ownstd-0-2-3s": ("--own-log-std",),
                  "compact-fc-base-ownstd-heldout-0-2-3s": ("--own-log-std",),
                  "compact-fc-base-drawn-0-2-3s": ("--task-start", "drawn", "--restart-source", "previous"),
                  "compact-fc-base-drawn-heldout-0-5-3s": ("--task-start", "drawn", "--restart-source", "previous"),
                  "compact-fc-base-drawn-fresh-0-2-3s": ("--task-start", "drawn", "--restart-source", "previous"),
                  "compact-fc-base-drawn-fresh-0-5-3s": ("--task-start", "drawn", "--restart-source", "previous"),
                  "compact-fc-base-drawn-ownstd-0-5-3s": ("--task-start", "drawn", "--restart-source", "previous",
                                                          "--own-log-std"),
                  "compact-fc-base-drawn-heads-0-5-3s": ("--task-start", "drawn", "--restart-source", "previous",
                                                         "--own-log-std", "--task-heads"),
                  "compact-fc-base-drawn-heads-third-0-5-3s": ("--task-start", "drawn", "--restart-source",
                                                               "previous", "--own-log-std", "--task-heads"),
                  "compact-fc-base-gated-heads-0-5-3s": ("--task-start", "embedding-gated", "--transfer-threshold",
                                                         "0.9", "--restart-source", "previous", "--own-log-std",
                                                         "--task-heads"),
                  "compact-fc-base-heads-0-5-3s": ("--own-log-std", "--task-heads"),
                  "compact-fc-base-heads-fifth-0-5-3s": ("--own-log-std", "--task-heads"),
                  "compact-fc-base-gated-heads-fourth-0-5-3s": ("--task-start", "embedding-gated",
                                                                "--transfer-threshold", "0.9", "--restart-source",
                                                                "previous", "--own-log-std", "--task-heads"),
                  "compact-fc-base-gated-heads-fifth-0-5-3s": ("--task-start", "embedding-gated",
                                                               "--transfer-threshold", "0.9", "--restart-source",
                                                               "previous", "--own-log-std", "--task-heads"),
                  "compact-fc-base-gated-heads-bydoor-0-5-3s": ("--task-start", "embedding-gated",
                                                                "--transfer-threshold", "0.9", "--own-log-std",
                                                                "--task-heads", "--protocol",
                                                                "adaptive-embedding-by-door"),
                  "compact-fc-base-gated-heads-rerun-0-5-3s": ("--task-start", "embedding-gated",
                                                               "--transfer-threshold", "0.9", "--restart-source",
                                                               "previous", "--own-log-std", "--task-heads"),
                  "ppo-stored-bydoor-0-5-3s": ("--protocol", "adaptive-by-door"),
                  "compact-fc-base-gated-heads-seventh-0-5-3s": ("--task-start", "embedding-gated",
                                                                 "--transfer-threshold", "0.9", "--restart-source",
                                                                 "previous", "--own-log-std", "--task-heads"),
                  "compact-fc-base-gated-heads-pushreset-seventh-0-5-3s": (
                      "--task-start", "embedding-gated", "--transfer-threshold", "0.9", "--own-log-std",
                      "--task-heads", "--protocol", "adaptive-embedding-push-reset"),
                  "compact-fc-base-gated-heads-pushreset-sixth-0-5-3s": (
                      "--task-start", "embedding-gated", "--transfer-threshold", "0.9", "--own-log-std",
                      "--task-heads", "--protocol", "adaptive-embedding-push-reset"),
                  "compact-fc-base-gated-heads-eighth-0-5-3s": ("--task-start", "embedding-gated",
                                                                "--transfer-threshold", "0.9", "--restart-source",
                                                                "previous", "--own-log-std", "--task-heads"),
                  "compact-fc-base-gated-heads-pushreset-eighth-0-5-3s": (
                      "--task-start", "embedding-gated", "--transfer-threshold", "0.9", "--own-log-std",
                      "--task-heads", "--protocol", "adaptive-embedding-push-reset"),
                  "paper-full-0-5-3s": PAPER_FULL_FLAGS,
                  "paper-full-0-1-3s": PAPER_FULL_FLAGS,
                  "compact-fc-base-gated-heads-sixth-0-5-3s": ("--task-start", "embedding-gated",
                                                               "--transfer-threshold", "0.9", "--restart-source",
                                                               "previous", "--own-log-std", "--task-heads"),
                  "compact-fc-base-gated-0-2-3s": ("--task-start", "embedding-gated", "--transfer-threshold", "0.9",
                                                   "--restart-source", "previous"),
                  "compact-fc-base-gated-heldout-0-5-3s": ("--task-start", "embedding-gated", "--transfer-threshold",
                                                           "0.9", "--restart-source", "previous")}


@pytest.mark.parametrize("method, folder, preset", [("hnppo", "hnppo-alternate-0-5-3s", "cpu"), ("hnppo-fc", "hnppo-fc-window-0-5-3s", "cpu"),
                                            ("hnppo", "hnppo-heldout-0-5-3s", "cpu"), ("ppo-stored", "ppo-stored-heldout-0-5-3s", "cpu"),
                                            ("ppo-stored", "ppo-stored-fifth-0-5-3s", "cpu"),
                                            ("ppo-stored", "ppo-stored-fourth-0-5-3s", "cpu"),
                                            ("ppo-stored", "ppo-stored-0-5-3s", "cpu"),
                                            ("ppo-stored", "ppo-stored-bydoor-0-5-3s", "cpu"),
                                            ("ppo-stored", "ppo-stored-sixth-0-5-3s", "cpu"),
                                            ("ppo-stored", "ppo-stored-seventh-0-5-3s", "cpu"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-sixth-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "hnppo-fc-heldout-0-5-3s", "cpu"),
                                            ("ppo-finetune", "ppo-finetune-heldout-0-5-3s", "cpu"),
                                            ("ppo", "ppo-heldout-0-5-3s", "cpu"),
                                            ("hnppo-fresh", "hnppo-fresh-heldout-0-5-3s", "cpu"),
                                            ("hnppo-fc-beta0", "hnppo-fc-beta0-heldout-0-5-3s", "cpu"),
                                            ("hnppo-fc", "compact-fc-adaptive-0-5-3s", "compact-adaptive"),
                                            ("hnppo-fc", "compact-fc-heldout-0-5-3s", "compact-adaptive"),
                                            ("hnppo-fc", "compact-fc-base-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-heldout-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-beta05-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-beta05-heldout-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-ownstd-0-2-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-ownstd-heldout-0-2-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-drawn-0-2-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-drawn-heldout-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-drawn-fresh-0-2-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-drawn-fresh-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-drawn-ownstd-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-drawn-heads-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-drawn-heads-third-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-0-2-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heldout-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-fourth-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-fifth-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-heads-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-heads-fifth-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-bydoor-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-rerun-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-pushreset-sixth-0-5-3s",
                                             "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-seventh-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-pushreset-seventh-0-5-3s",
                                             "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-eighth-0-5-3s", "compact-base"),
                                            ("hnppo-fc", "compact-fc-base-gated-heads-pushreset-eighth-0-5-3s",
                                             "compact-base"),
                                            ("ppo-stored", "ppo-stored-eighth-0-5-3s", "cpu"),
                                            ("hnppo-fc", "paper-full-0-1-3s", "cpu"),
                                            ("hnppo-fc", "paper-full-0-5-3s", "cpu"),
                                            # ran as flags on cpu, which are --preset paper-full
                                            # (tests/test_cli.py::test_the_paper_full_preset_is_the_h20_runs_flags)
                                            ("hnppo-fc", "paper-full-h20-0-5-3s", "paper-full"),
                                            ("hnppo-fc", "paper-full-h20-ninth-0-5-3s", "paper-full"),
                                            ("ppo-stored", "ppo-stored-ninth-0-5-3s", "cpu"),
                                            ("hnppo-fc", "paper-full-tenth-0-5-3s", "paper-full"),
                                            ("ppo-stored", "ppo-stored-tenth-0-5-3s", "cpu")])
def test_the_adaptive_protocol_decides_as_the_committed_studies_did(method, folder, preset):
    """The committed adaptive studies are what the main command gives (on the machine that ran them): the
    adaptive protocol (for the compact network, adaptive-embedding), replayed on each committed study's
    training curves, ends every task and restarts every seed after the recorded chunks, each restart begun
    with the recorded start and network."""
    from pathlib import Path

    from hnppo_jax import branch

    run = Path(__file__).resolve().parent.parent / "docs" / "runs" / folder
    recorded = json.loads((run / "results.json").read_text())
    flags = REPLAYED_FLAGS.get(folder, ())
    config = _config("--method", method, "--preset", preset, *flags)
    # A protocol field set on the command line makes the protocol the report's "custom" one.
    named_protocol = PRESETS[preset].protocol
    if "--protocol" in flags:
        named_protocol = flags[flags.index("--protocol") + 1]
    assert config.protocol.name == ("custom" if "--restart-source" in flags else named_protocol)
    chunks, restarts = branch.replay_schedule(config, recorded["tasks"], recorded, len(recorded["tasks"]) - 1)
    assert chunks == recorded["task_chunks"] and restarts == recorded["restarts"]
    study_config = study_lib.config_from_study(json.loads((run / "study.json").read_text()))
    last = len(recorded["tasks"]) - 1
    assert (branch._fired_restarts_start(config, recorded["tasks"], recorded, last)
            == branch._fired_restarts_start(study_config, recorded["tasks"], recorded, last))
    identity = study_lib.study_identity(json.loads((run / "study.json").read_text()))["config"]
    assert identity["method"] == config.method  # hnppo-fc-beta0 is hnppo-fc at beta 0
    assert "hnppo" not in identity or identity["hnppo"]["beta"] == config.hnppo.beta


def test_a_branch_compares_the_attempt_a_fired_restart_would_be():
    """A restart after chunk 6 is attempt 2 at restart_every 3 and attempt 1 at 6 (other keys): a branch
    across that is refused; across an earlier/previous source that picks the same network it is not."""
    from hnppo_jax import branch
    from hnppo_jax.protocol import TaskProtocol
    from hnppo_jax.train import TrainConfig

    progress = {"restarts": [[[6], []], [[], []], [[6], []]]}
    every3, every6 = (TrainConfig(method="hnppo", protocol=TaskProtocol(restart_every=k)) for k in (3, 6))
    tasks = [0, 1, 2]
    assert branch._fired_restarts_start(every3, tasks, progress, 0) != branch._fired_restarts_start(every6, tasks, progress, 0)
    hn = dataclasses.replace(every6.hnppo, task_start="previous")
    previous, earlier = (dataclasses.replace(every6, hnppo=hn, protocol=dataclasses.replace(every6.protocol, restart_source=s))
                         for s in ("previous", "earlier"))
    # position 0 has no earlier network: the same either way; position 2, attempt 1: task 1's vs task 0's
    assert branch._fired_restarts_start(previous, tasks, progress, 1) == branch._fired_restarts_start(earlier, tasks, progress, 1)
    assert branch._fired_restarts_start(previous, tasks, progress, 2) != branch._fired_restarts_start(earlier, tasks, progress, 2)
    # by the kind of door: task 2 (a pull door) restarts at the kept previous network, task 4 (push) at its
    # output reset, so the same fired restart is another attempt start at task 2 than under the plain source
    by_door = dataclasses.replace(previous, protocol=dataclasses.replace(
        previous.protocol, restart_start="previous-output-reset", pull_restart_start="previous"))
    reset = dataclasses.replace(by_door, protocol=dataclasses.replace(by_door.protocol, pull_restart_start=None))
    assert branch._fired_restarts_start(by_door, tasks, progress, 2) != branch._fired_restarts_start(reset, tasks, progress, 2)
    assert branch._fired_restarts_start(by_door, [0, 1, 4], progress, 2) == branch._fired_restarts_start(reset, [0, 1, 4], progress, 2)
