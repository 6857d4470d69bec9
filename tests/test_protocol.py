"""The task protocol (hnppo_jax.protocol): named entries, what each method takes of them, the CLI's refusals,
legacy records, and the stored-network reference (ppo-stored) against hnppo-fc."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from experiments import run_cl
from hnppo_jax import protocol as protocol_lib
from hnppo_jax.protocol import ADAPTIVE, PAPER, TaskProtocol

RUNS = Path(__file__).resolve().parent.parent / "docs" / "runs"


def _config(*argv):
    parser = run_cl.build_parser()
    return run_cl.build_config(parser.parse_args(["--out", "x", *argv]), parser)


def test_named_protocols_are_frozen():
    """A named protocol's meaning never changes (a changed one gets a new name): the entries as defined."""
    assert dataclasses.asdict(PAPER) == {
        "name": "paper", "budget_scale": None, "end_task_at": None, "carry_budget": False, "restart_every": 0,
        "restart_below": 0.01, "restart_check": "last", "restart_start": None, "restart_source": "previous",
        "pull_restart_start": None, "critic_reset": False}
    assert dataclasses.asdict(ADAPTIVE) == {
        "name": "adaptive", "budget_scale": (1.0, 1.0, 5 / 3, 4 / 3, 7 / 6, 7 / 6), "end_task_at": 0.9,
        "carry_budget": True, "restart_every": 6, "restart_below": 0.01, "restart_check": "window-best",
        "restart_start": "previous-output-reset", "restart_source": "reset-then-earlier", "pull_restart_start": None,
        "critic_reset": True}
    assert dataclasses.asdict(protocol_lib.ADAPTIVE_EMBEDDING) == {
        **dataclasses.asdict(ADAPTIVE), "name": "adaptive-embedding", "restart_start": "drawn", "critic_reset": False}
    assert dataclasses.asdict(protocol_lib.ADAPTIVE_BY_DOOR) == {
        **dataclasses.asdict(ADAPTIVE), "name": "adaptive-by-door", "restart_source": "previous",
        "pull_restart_start": "previous"}
    assert dataclasses.asdict(protocol_lib.ADAPTIVE_EMBEDDING_BY_DOOR) == {
        **dataclasses.asdict(protocol_lib.ADAPTIVE_EMBEDDING), "name": "adaptive-embedding-by-door",
        "restart_source": "previous", "pull_restart_start": "previous-embedding"}
    assert dataclasses.asdict(protocol_lib.ADAPTIVE_EMBEDDING_PUSH_RESET) == {
        **dataclasses.asdict(protocol_lib.ADAPTIVE_EMBEDDING), "name": "adaptive-embedding-push-reset",
        "restart_source": "previous", "restart_start": "previous-embedding-head-reset", "pull_restart_start": "drawn"}
    assert dataclasses.asdict(protocol_lib.ADAPTIVE_EMBEDDING_OUTPUT_RESET) == {
        **dataclasses.asdict(protocol_lib.ADAPTIVE_EMBEDDING), "name": "adaptive-embedding-output-reset",
        "restart_source": "previous", "restart_start": "previous-output-reset", "pull_restart_start": "drawn"}
    assert set(protocol_lib.PROTOCOLS) == {"paper", "adaptive", "adaptive-embedding", "adaptive-by-door",
                                           "adaptive-embedding-by-door", "adaptive-embedding-push-reset",
                                           "adaptive-embedding-output-reset"}
    # the cpu preset's budgets, and the smoke preset's, rounded to whole chunks
    assert ADAPTIVE.budgets((144,) * 6, 12) == (144, 144, 240, 192, 168, 168)
    assert ADAPTIVE.budgets((2,) * 6, 1) == (2, 2, 3, 3, 2, 2)
    assert PAPER.budgets((144,) * 6, 12) == (144,) * 6
    with pytest.raises(ValueError, match="unknown protocol 'x'; choose one of paper, adaptive, adaptive-embedding"):
        protocol_lib.named("x")


BAD_PROTOCOLS = [
    (dict(restart_check="window-best"), "set restart_every too"),
    (dict(restart_source="earlier"), "set restart_every too"),
    (dict(carry_budget=True), "set end_task_at too"),
    (dict(end_task_at=0.0), "end_task_at must be a training success rate in (0, 1]"),
    (dict(restart_below=2.0), "restart_below must be a training success rate in [0, 1]"),
    (dict(budget_scale=(1.0, 2.0)), "budget_scale needs 6 positive factors"),
    (dict(budget_scale=(1.0,) * 5 + (0.0,)), "budget_scale needs 6 positive factors"),
    (dict(restart_every=-1), "restart_every must be an int >= 0"),
    (dict(critic_reset=1), "critic_reset must be a bool"),
    (dict(pull_restart_start="previous"), "pull_restart_start is part of the stall restart: set restart_every too"),
]


@pytest.mark.parametrize("fields, message", BAD_PROTOCOLS)
def test_a_protocol_refuses_bad_fields(fields, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[").replace("]", r"\]")):
        TaskProtocol(name="custom", **fields)


def test_a_protocol_reaches_every_method():
    """The default protocol (adaptive) gives every method the same budgets, early end and stall restart;
    what a method cannot take (a restart start and source for a new agent per task, a critic reset where
    the critic is new anyway) is dropped from the named entry. --protocol paper gives every method the
    preset's fixed budgets and no schedule. An override makes it ``custom`` unless it equals a named one."""
    budgets = (144, 144, 240, 192, 168, 168)
    for method in run_cl.METHOD_CHOICES:
        c = _config("--method", method)
        p = c.protocol
        assert p.name == "adaptive" and c.updates_per_task == budgets, method
        assert (p.end_task_at, p.carry_budget, p.restart_every, p.restart_check) == (0.9, True, 6, "window-best")
        fresh = method in ("ppo", "hnppo-fresh")
        assert (p.restart_start, p.restart_source) == ((None, "previous") if fresh else
                                                       ("previous-output-reset", "reset-then-earlier")), method
        assert p.critic_reset == (method in ("hnppo", "ppo-finetune")), method
        paper = _config("--method", method, "--protocol", "paper")
        assert paper.protocol == PAPER and paper.updates_per_task == (144,) * 6, method
    assert _config("--method", "hnppo").hnppo.critic_start == "reset"
    assert _config("--method", "hnppo", "--protocol", "paper").hnppo.critic_start == "previous"
    assert _config("--method", "hnppo", "--restart-check", "last").protocol.name == "custom"
    assert _config("--method", "hnppo", "--restart-check", "window-best").protocol.name == "adaptive"
    assert _config("--method", "hnppo", "--protocol", "paper", "--critic-reset").protocol.name == "custom"
    off = _config("--method", "hnppo", "--restart-every", "0").protocol
    assert (off.restart_start, off.restart_source, off.restart_check, off.end_task_at) == (None, "previous", "last", 0.9)
    none = _config("--method", "hnppo", "--end-task-at", "off").protocol
    assert (none.end_task_at, none.carry_budget) == (None, False)
    # --updates-per-task sets the preset's budgets, which the protocol scales (2 chunks of 12: 2, 2, 3, 3, 2, 2)
    assert _config("--method", "ppo", "--updates-per-task", "24").updates_per_task == (24, 24, 36, 36, 24, 24)
    # the chunk program never reads the protocol: studies under either share it
    assert (_config("--method", "ppo-finetune").program_key()
            == _config("--method", "ppo-finetune", "--protocol", "paper").program_key())


def test_restarts_by_the_kind_of_door_keep_a_network_at_a_pull_door_and_reset_it_at_a_push_door():
    """H18 (docs/DECISIONS.md): at a pull door (tasks 0-3) every restart keeps an earlier network whole, the
    previous task's first and then older ones; at a push door (4, 5) the protocol's own restart start at the
    previous network; position 0 has no earlier network, so it restarts as before. The door is the task
    id's, not the position's."""
    store = protocol_lib.named("adaptive-by-door").for_method("ppo-stored")
    plans = {(p, k): store.restart_plan("previous", p, k, task=p) for p in range(6) for k in (1, 2, 3)}
    assert plans[0, 1] == plans[0, 2] == ("previous-output-reset", None)
    assert [plans[3, k] for k in (1, 2, 3)] == [("previous", None), ("previous", 1), ("previous", 0)]
    assert [plans[2, k] for k in (1, 2, 3)] == [("previous", None), ("previous", 0), ("previous", 1)]
    assert {plans[p, k] for p in (4, 5) for k in (1, 2, 3)} == {("previous-output-reset", None)}
    # a push door early in the sequence (tasks 4, 2): its restarts reset; the pull door after it keeps
    assert store.restart_plan("previous", 1, 1, task=4) == ("previous-output-reset", None)
    assert store.restart_plan("previous", 1, 2, task=2) == ("previous", 0)
    emb = protocol_lib.named("adaptive-embedding-by-door")
    assert emb.restart_plan("embedding-gated", 2, 1, task=2) == ("previous-embedding", None)
    assert emb.restart_plan("embedding-gated", 4, 2, task=4) == ("drawn", None)
    # without the door the plan cannot be made (a protocol that ignores doors needs none)
    with pytest.raises(ValueError, match="restarts by the kind of door: restart_plan needs the task id"):
        emb.restart_plan("embedding-gated", 2, 1)
    assert ADAPTIVE.restart_plan("previous", 2, 2) == ("previous", 0)
    # H19: a drawn pull-door restart reads no earlier slot; the push doors take the head reset
    push = protocol_lib.named("adaptive-embedding-push-reset")
    assert {push.restart_plan("embedding-gated", p, k, task=t) for p in (1, 3) for k in (1, 2) for t in range(4)} == {
        ("drawn", None)}
    assert {push.restart_plan("embedding-gated", p, k, task=t) for p in (1, 4) for k in (1, 2) for t in (4, 5)} == {
        ("previous-embedding-head-reset", None)}
    heads = ["--method", "hnppo-fc", "--preset", "compact-base", "--task-start", "embedding-gated"]
    assert _config(*heads, "--task-heads", "--own-log-std", "--protocol", "adaptive-embedding-push-reset"
                   ).protocol == push
    with pytest.raises(SystemExit):  # the head reset needs task heads, refused before anything is built
        _config(*heads, "--protocol", "adaptive-embedding-push-reset")
    # the CLI: the named entries, the flag, and what each method refuses
    assert _config("--method", "ppo-stored", "--protocol", "adaptive-by-door").protocol == store
    flagged = _config("--method", "ppo-stored", "--restart-source", "previous", "--pull-restart-start", "previous")
    assert flagged.protocol.name == "adaptive-by-door"
    assert _config("--method", "ppo", "--protocol", "adaptive-by-door").protocol.pull_restart_start is None
    assert _config("--method", "ppo-stored", "--protocol", "adaptive-by-door", "--restart-every", "0"
                   ).protocol.pull_restart_start is None
    for argv, message in ((["--method", "ppo-stored", "--pull-restart-start", "drawn"],
                           "ppo-stored cannot take pull_restart_start='drawn'"),
                          (["--method", "ppo", "--pull-restart-start", "previous"],
                           "ppo starts a new agent at every task .* cannot take pull_restart_start='previous'"),
                          (["--method", "hnppo", "--pull-restart-start", "embedding-gated"],
                           "pull_restart_start='embedding-gated' measures the previous network's transfer")):
        with pytest.raises(SystemExit):
            _config(*argv)
        with pytest.raises(ValueError, match=message):
            p = dataclasses.replace(ADAPTIVE, name="custom", critic_reset=False, restart_start=None,
                                    restart_source="previous", pull_restart_start=argv[-1])
            p.check_method(argv[1], "fresh" if argv[1] == "ppo" else "previous")


def test_committed_studies_name_the_protocol_they_ran():
    """A study recorded before the protocol was one object is read with its schedule moved into one and
    named by what it ran: the fixed-budget baselines 'paper', the window-best HN studies 'adaptive', the
    older HN studies (their stall check read the window's last chunk) 'custom'."""
    from hnppo_jax.study import config_from_study

    want = {"ppo-144-0-5-3s": "paper", "ppo-finetune-0-5-3s": "paper", "hnppo-fresh-0-5-3s": "paper",
            "hnppo-0-5-3s": "paper", "hnppo-fc-0-5-3s": "paper", "hnppo-fc-window-0-5-3s": "adaptive",
            "hnppo-fc-beta0-0-5-3s": "adaptive", "hnppo-alternate-0-5-3s": "custom",
            "archive/hnppo-critic-0-5-3s": "custom"}
    for folder, name in want.items():
        config = config_from_study(json.loads((RUNS / folder / "study.json").read_text()))
        assert config.protocol.name == name, folder
    alternate = config_from_study(json.loads((RUNS / "hnppo-alternate-0-5-3s" / "study.json").read_text()))
    assert dataclasses.replace(alternate.protocol, name="adaptive", restart_check="window-best") == ADAPTIVE
    # the same configs as today's commands give
    from hnppo_jax.study import study_identity

    for folder, argv in (("hnppo-fc-window-0-5-3s", ["--method", "hnppo-fc"]),
                         ("ppo-144-0-5-3s", ["--method", "ppo", "--protocol", "paper"]),
                         ("hnppo-0-5-3s", ["--method", "hnppo", "--protocol", "paper"])):
        recorded = json.loads((RUNS / folder / "study.json").read_text())
        parser = run_cl.build_parser()
        args = parser.parse_args([*argv, "--tasks", "0-5", "--seeds", "1,27182,31415", "--out", "x"])
        assert study_identity(run_cl.config_record(run_cl.build_config(args, parser), args)) == study_identity(recorded)


def _record(tmp_path, *argv):
    parser = run_cl.build_parser()
    args = parser.parse_args(["--method", "ppo", "--out", str(tmp_path / "study"), "--tasks", "0,1", "--seeds", "1",
                              "--preset", "smoke", *argv])
    return run_cl.config_record(run_cl.build_config(args, parser), args)


def test_a_study_resumes_with_the_protocol_it_ran(tmp_path, capsys):
    """--resume without --protocol takes the recorded one; with another protocol it is refused in one line
    before anything is compiled or written."""
    out = tmp_path / "study"
    out.mkdir()
    record = _record(tmp_path, "--protocol", "paper")
    assert record["protocol"] == "paper" and record["config"]["protocol"]["name"] == "paper"
    (out / "study.json").write_text(json.dumps(record))
    before = (out / "study.json").read_text()
    assert _record(tmp_path, "--resume")["config"] == record["config"]  # the recorded protocol
    argv = ["--method", "ppo", "--out", str(out), "--tasks", "0,1", "--seeds", "1", "--preset", "smoke", "--resume"]
    with pytest.raises(SystemExit) as exc:
        run_cl.main([*argv, "--protocol", "adaptive"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "ran protocol 'paper', not 'adaptive': resume it with --resume and no --protocol" in err
    assert (out / "study.json").read_text() == before and sorted(p.name for p in out.iterdir()) == ["study.json"]


@pytest.mark.slow
def test_finetune_begin_stores_each_network_and_starts_from_the_one_asked_for():
    """The fine-tuning agent keeps the network each task ended with; a start reads the previous copy or an
    earlier one (source), resets the actor's output layer (hidden layers kept) or shrinks the actor toward a
    fresh draw, and with fresh_critic draws a new critic; the first slot keeps the initial network. Under
    the paper protocol (previous, no critic reset) it is PPO-finetuning's old task start exactly."""
    import jax
    import jax.numpy as jnp

    from hnppo_jax.ppo_agent import (PPOAgentConfig, finetune_begin, finetune_params, ppo_agent_init,
                                     ppo_agent_reset_optimizer)

    pc = PPOAgentConfig()
    s0 = ppo_agent_init(jax.random.PRNGKey(0), pc, stored_slots=4)
    leaves = lambda t: jax.tree_util.tree_leaves(t)  # noqa: E731
    same = lambda a, b: all(bool(jnp.array_equal(x, y)) for x, y in zip(leaves(a), leaves(b)))  # noqa: E731
    key = jax.random.PRNGKey(1)
    first = finetune_begin(s0, 0, key, pc, start="previous-output-reset", fresh_critic=True)
    assert same(first.actor, s0.actor) and same(first.critic, s0.critic) and int(first.position) == 0
    # paper protocol: the old start (keep the networks, restart Adam)
    plain = finetune_begin(s0, 1, key, pc)
    old = ppo_agent_reset_optimizer(s0, pc)
    assert same((plain.actor, plain.critic, plain.opt_state), (old.actor, old.critic, old.opt_state))
    assert same(jax.tree_util.tree_map(lambda x: x[0], plain.stored_actor), s0.actor)
    # a trained network for task 1, then task 2 begins
    moved = plain.replace(actor=jax.tree_util.tree_map(lambda x: x + 1.0, plain.actor))
    reset = finetune_begin(moved, 2, key, pc, start="previous-output-reset", fresh_critic=True)
    assert same(jax.tree_util.tree_map(lambda x: x[1], reset.stored_actor), moved.actor)
    assert same(reset.actor["hidden_0"], moved.actor["hidden_0"])
    assert not same(reset.actor["mean"], moved.actor["mean"]) and not same(reset.critic, moved.critic)
    assert bool(jnp.all(reset.actor["log_std"] == 0.0))  # PPO's init
    earlier = finetune_begin(moved, 2, key, pc, source=0)
    assert same(earlier.actor, s0.actor) and same(earlier.critic, s0.critic)
    shrunk = finetune_begin(moved, 2, key, pc, start="previous-shrink-perturb", start_keep=1.0)
    assert all(bool(jnp.allclose(x, y)) for x, y in zip(leaves(shrunk.actor), leaves(moved.actor)))
    # scoring: an earlier slot reads its copy, the current and later slots the current network
    assert same(finetune_params(reset, 0)[0], s0.actor) and same(finetune_params(reset, 1)[0], moved.actor)
    assert same(finetune_params(reset, 2)[0], reset.actor) and same(finetune_params(reset, 5)[0], reset.actor)
    with pytest.raises(ValueError, match="unknown start"):
        finetune_begin(moved, 2, key, pc, start="drawn")


@pytest.mark.slow
def test_ppo_stored_is_hnppo_fc_up_to_rounding():
    """ppo-stored (fine-tuning, a copy per task, its keys laid out as hnppo-fc's) and hnppo-fc under the
    output rule with PPO's optimizer settings are one computation: on a smoke study whose every chunk ends
    in a stall restart (restart 1 the output reset, restart 2 task 0's network kept) their rewards, R,
    door angles and distances agree to float rounding. Where they differ by construction: hnppo-fc clips
    by ``max_norm / (norm + 1e-6)`` (PyTorch's), PPO by ``max_norm / norm``; the head solve realizes each
    step and holds each earlier network up to its relative ridge (1e-6) and float32 rounding."""
    from door_mjx.env import EnvConfig
    from hnppo_jax import study
    from hnppo_jax.hnppo import HNPPOConfig
    from hnppo_jax.ppo_agent import PPO_BASELINE_LOSS
    from hnppo_jax.train import TrainConfig

    proto = TaskProtocol(name="custom", restart_every=1, restart_below=1.0, restart_start="previous-output-reset",
                         restart_source="reset-then-earlier")
    hn = HNPPOConfig(adam_flavor="torch", lr=1e-3, max_grad_norm=0.5, beta=5.0, critic_lr=1e-3, hnet_init="bias",
                     update_rule="output", task_start="previous", loss=PPO_BASELINE_LOSS)
    base = dict(env=EnvConfig(episode_length=16, backend="mujoco"), hnppo=hn, num_envs=4, rollout_steps=16,
                updates_per_task=(3,) * 6, epochs=1, minibatches=2, eval_every=1, eval_worlds=2, protocol=proto)
    fc, stored = (study.run_study(TrainConfig(method=m, **base), (0, 1, 2), (1, 2)) for m in ("hnppo-fc", "ppo-stored"))
    assert fc["restarts"] == stored["restarts"] == [[[1, 2], [1, 2]]] * 3
    for key in ("accuracy_matrix", "door_angle_matrix", "distance_matrix"):
        np.testing.assert_allclose(stored[key], fc[key], rtol=1e-4, atol=1e-5, err_msg=key)
    reward = lambda r: np.array([c["reward"] for c in r["curves"]])  # noqa: E731
    np.testing.assert_allclose(reward(stored), reward(fc), rtol=1e-4, atol=1e-5)
    assert np.abs(reward(fc)).max() > 0.01  # the rewards compared are not all zero
    # the R readings: each earlier task with its own network, as hnppo-fc's min(i, j) embedding
    plain = study.run_study(TrainConfig(method="ppo-finetune", **base), (0, 1, 2), (1, 2))
    assert plain["restarts"] == stored["restarts"]


def test_footprint_counts_what_each_method_keeps():
    """The reference's sizes (the paper's appendix): 5,580 actor and 5,249 critic numbers, hypernetworks of
    3,992,780 (+fc) and 7,357,389 numbers; a stored network per task grows by one actor and is exact for any
    task count, the output rule's head for at most its features + 1."""
    from hnppo_jax.footprint import exact_text, human_bytes, kept_after_training, target_numbers

    net = {"obs_dim": 15, "action_dim": 6, "hidden": [64, 64]}
    assert target_numbers(net) == (5580, 5249)
    hn = {"network": net, "hypernet_hidden": [640, 640], "embedding_dim": 8, "update_rule": "output"}
    fc = kept_after_training({"method": "hnppo-fc", "hnppo": hn}, 6)
    assert fc["numbers"] == 3_992_780 + 6 * 8 and fc["exact_up_to"] == 641 and fc["per_task"] == 8
    gen = kept_after_training({"method": "hnppo", "hnppo": {**hn, "update_rule": "paper"}}, 6)
    assert gen["numbers"] == 7_357_389 + 48 and exact_text(gen["exact_up_to"]) == "not exact (soft penalty)"
    stored = kept_after_training({"method": "ppo-stored", "ppo": {"network": net}}, 6)
    assert (stored["numbers"], stored["per_task"], stored["exact_up_to"]) == (6 * 5580, 5580, None)
    assert kept_after_training({"method": "ppo-finetune", "ppo": {"network": net}}, 6)["exact_up_to"] == 1
    assert human_bytes(4 * 33_480) == "134 KB" and human_bytes(4 * 3_992_828) == "16 MB"


def test_interval_estimates_are_rliables_iqm_with_a_reproducible_interval():
    from hnppo_jax.metrics import interval_estimates

    est = interval_estimates([0.2, 0.9, 1.0, 1.0])
    assert est["iqm"] == pytest.approx(0.95)  # the middle two of four
    assert est["low"] <= est["iqm"] <= est["high"] and est["mean"] == pytest.approx(0.775)
    assert interval_estimates([0.2, 0.9, 1.0, 1.0]) == est  # the bootstrap's draws are seeded
    # whatever numpy's global generator holds (rliable draws from it), and that generator is left as it was
    window = [0.9780952107338678, 0.9880952011971247, 0.9866666311309451]
    np.random.seed(0)
    want = interval_estimates(window)
    for outside in (0, 2982, 3644):  # 2982 and 3644 moved the low end to 0.981 when only random_state was seeded
        np.random.seed(outside)
        before = np.random.get_state()[1].copy()
        assert interval_estimates(window) == want, outside
        assert (np.random.get_state()[1] == before).all()
    assert interval_estimates([0.5, 0.5, 0.5])["low"] == 0.5
    with pytest.raises(ValueError, match="finite per-seed values"):
        interval_estimates([0.5, float("nan")])


def test_report_tables_by_protocol_and_the_stored_network_row(tmp_path):
    """The report groups six-task runs by (protocol, seed group), scores A and REM with rliable's IQM and
    interval beside mean +- SEM, counts what each method keeps, sets each HN method against the stored-
    network row of the same group, and embeds the figures it draws."""
    from experiments import report
    from hnppo_jax.metrics import interval_estimates

    window = json.loads((RUNS / "hnppo-fc-window-0-5-3s" / "results.json").read_text())
    stored = tmp_path / "stored"  # a stand-in stored-network run: hnppo-fc's numbers under ppo-stored's name
    stored.mkdir()
    rec = {**window, "method": "ppo-stored",
           "config": {**window["config"], "method": "ppo-stored", "ppo": {"network": window["config"]["hnppo"]["network"]}}}
    (stored / "results.json").write_text(json.dumps(rec))
    md, png = tmp_path / "page" / "C.md", tmp_path / "C.png"
    text = report.main([str(RUNS / "ppo-144-0-5-3s"), str(RUNS / "hnppo-fc-window-0-5-3s"), str(stored),
                        "--out", str(md), "--plot", str(png)])
    assert "| method | paper, tuning seeds: A | REM | adaptive, tuning seeds: A | REM |" in text
    a = interval_estimates([d["accuracy"] for d in window["metrics"]["per_seed"]])
    assert f"| hnppo-fc |  |  | {a['iqm']:.3f} [{a['low']:.3f}, {a['high']:.3f}]" in text
    assert "3,992,828 (16 MB) | +8 per task | N <= 641 |" in text and "33,480 (134 KB) | +5,580 per task | any N |" in text
    row = next(line for line in text.splitlines() if line.startswith("| hnppo-fc `") and "stored`" in line)
    assert "= +0.000 |" in row and "(119x)" in row  # the same numbers, 119 times the memory
    assert "![Learning curves" in text and "](../C.png)" in text and "](../C_R.png)" in text
    assert report.run_protocol(json.loads((RUNS / "hnppo-alternate-0-5-3s" / "results.json").read_text())) == "custom"
    # recorded as custom before an entry named exactly what it ran: read under that entry's name
    h20 = json.loads((RUNS / "paper-full-h20-0-5-3s" / "results.json").read_text())
    assert h20["config"]["protocol"]["name"] == "custom"
    assert report.run_protocol(h20) == "adaptive-embedding-output-reset"


def test_seed_groups_name_the_tuning_held_out_and_fresh_sets():
    """A report's columns are split by seed group, so a run on the second held-out set sits apart from one
    on the first (docs/DECISIONS.md, "Tuning and held-out seeds")."""
    from experiments.seeds import (EIGHTH_SEEDS, FRESH_SEEDS, HELD_OUT_SEEDS, NINTH_SEEDS, SEED_SETS,
                                   SEVENTH_SEEDS, TENTH_SEEDS, THIRD_SEEDS, TUNING_SEEDS, seed_group)

    assert seed_group(TUNING_SEEDS) == "tuning" and seed_group([1]) == "tuning"
    assert seed_group(HELD_OUT_SEEDS) == "held-out" and seed_group(FRESH_SEEDS) == "fresh held-out"
    assert seed_group([100, 400]) == "held-out"  # both held out, from two sets
    assert seed_group([1, 100]) == "mixed"
    assert seed_group(THIRD_SEEDS) == "third held-out" and seed_group([700, 400]) == "held-out"
    assert seed_group(SEVENTH_SEEDS) == "seventh held-out" and seed_group([2100, 1800]) == "held-out"
    assert seed_group(EIGHTH_SEEDS) == "eighth held-out" and seed_group([2200, 2100]) == "held-out"
    assert seed_group([2400]) == "eighth held-out" and seed_group([2500]) == "ninth held-out"
    assert seed_group(NINTH_SEEDS) == "ninth held-out" and seed_group([2500, 2400]) == "held-out"
    assert seed_group(TENTH_SEEDS) == "tenth held-out" and seed_group([2800, 2700]) == "held-out"
    assert seed_group([3100]) == "held-out"
    for name, members in SEED_SETS.items():
        assert seed_group(members) == name and seed_group(members[:1]) == name
    assert list(SEED_SETS)[-1] == "tenth held-out"  # the newest set last
    sets = [set(members) for members in SEED_SETS.values()]
    assert sum(map(len, sets)) == len(set().union(*sets))  # no seed in two sets
