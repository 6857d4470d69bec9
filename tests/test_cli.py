"""run_cl's refusals and the config it builds: bad input gets one line before anything compiles or is written.

The six smoke studies are the session fixture ``runs`` (tests/conftest.py)."""

import json

import pytest

from experiments import run_cl

from smoke_studies import SMOKE, _config, _run


def test_transfer_gate_refuses_bad_settings(capsys):
    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, start_task
    import jax

    for bad in (-0.1, 1.5, True, "0.5"):
        with pytest.raises(ValueError, match="transfer_threshold"):
            HNPPOConfig(task_start="transfer-gated", transfer_threshold=bad)
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="transfer_worlds"):
            HNPPOConfig(transfer_worlds=bad)
    gated = HNPPOConfig(task_start="transfer-gated", hypernet_hidden=(8,))
    with pytest.raises(ValueError, match="needs the measured transfer"):
        start_task(hnppo_init(jax.random.PRNGKey(0), gated), 0, jax.random.PRNGKey(1), gated)
    plain = HNPPOConfig(task_start="previous", hypernet_hidden=(8,))
    with pytest.raises(ValueError, match="applies only"):
        start_task(hnppo_init(jax.random.PRNGKey(0), plain), 0, jax.random.PRNGKey(1), plain, transfer=1.0)
    with pytest.raises(SystemExit) as exc:
        run_cl.main(["--method", "hnppo-fresh", "--out", "x", *SMOKE, "--task-start", "transfer-gated"])
    assert exc.value.code == 2 and "no previous network" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        run_cl.main(["--method", "hnppo", "--out", "x", *SMOKE, "--transfer-threshold", "0.3"])
    assert exc.value.code == 2 and "a gated --task-start (transfer-gated, embedding-gated)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        run_cl.main(["--method", "hnppo-fresh", "--out", "x", *SMOKE, "--task-start", "embedding-gated"])
    assert exc.value.code == 2 and "no previous network for task_start='embedding-gated'" in capsys.readouterr().err
    # H13's flags: the gated embedding start takes the threshold; its restarts stay drawn
    cfg = _config("--method", "hnppo-fc", "--preset", "compact-base", "--task-start", "embedding-gated",
                  "--transfer-threshold", "0.9", "--restart-source", "previous")
    assert (cfg.hnppo.task_start, cfg.hnppo.transfer_threshold, cfg.protocol.restart_start,
            cfg.protocol.restart_source) == ("embedding-gated", 0.9, "drawn", "previous")
    with pytest.raises(SystemExit) as exc:
        run_cl.main(["--method", "hnppo", "--out", "x", *SMOKE, "--task-start", "transfer-gated",
                     "--transfer-threshold", "2"])
    assert exc.value.code == 2 and "transfer_threshold" in capsys.readouterr().err


def test_devices_refused_before_anything_runs(tmp_path, capsys):
    from hnppo_jax.layout import SeedLayout

    for argv, message in ((["--devices", "0"], "--devices must be >= 1"),
                          (["--devices", "3"], "do not split evenly over --devices 3"),
                          (["--devices", "2"], "device(s) are visible")):
        with pytest.raises(SystemExit) as exc:
            run_cl.main(["--method", "ppo", "--out", str(tmp_path / "x"), *SMOKE, *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError, match="SeedLayout.devices"):
            SeedLayout(bad)
    with pytest.raises(ValueError, match="device\\(s\\) are visible"):
        SeedLayout(2).check(2)  # this process sees one CPU device


BAD = [
    (["--method", "sac"], "unknown method"),
    (["--preset", "huge"], "unknown preset"),
    (["--tasks", "0,7"], "task ids must be in"),
    (["--tasks", "0,0"], "must not repeat"),
    (["--tasks", "3-1"], "bad task range"),
    (["--seeds", ""], "--seeds is empty"),
    (["--seeds", ","], "--seeds is empty"),
    (["--updates-per-task", "0"], "must be positive"),
    (["--steps-per-task", "-5"], "must be positive"),
    (["--num-envs", "0"], "must be positive"),
    (["--eval-worlds", "0"], "must be positive"),
    (["--minibatches", "3"], "does not divide into 3 minibatches"),
    (["--updates-per-task", "3", "--eval-every", "2"], "multiples of eval_every"),
    (["--noise-correlation", "1.0"], "noise_correlation must be in [0, 1)"),
    (["--noise-correlation", "nan"], "noise_correlation must be in [0, 1)"),
    (["--restart-every", "-1"], "restart_every must be an int >= 0"),
    (["--restart-below", "1.5"], "restart_below must be a training success rate in [0, 1]"),
    (["--restart-check", "window-best"], "set restart_every too"),
    (["--restart-check", "best"], "invalid choice"),
    (["--updates-per-task", "2,2"], "expected one value or 6"),
    (["--updates-per-task", "2,2,x,2,2,2"], "expected an int or 6 comma-separated ints"),
    (["--restart-start", "previous"], "set restart_every too"),
    (["--method", "ppo", "--restart-every", "2", "--restart-start", "previous"], "cannot take restart_start"),
    (["--method", "ppo", "--restart-every", "2", "--restart-source", "earlier"], "cannot take restart_source"),
    (["--method", "ppo-finetune", "--restart-every", "2", "--restart-start", "transfer-gated"],
     "cannot take restart_start='transfer-gated'"),
    (["--method", "hnppo-fc", "--critic-reset"], "critic is new at every task already"),
    (["--protocol", "fancy"], "unknown protocol 'fancy'; choose one of paper, adaptive"),
    (["--no-schedule"], "--no-schedule is gone"),
    (["--restart-every", "2", "--restart-start", "drawn", "--task-start", "previous", "--critic-start", "reset"],
     "not 'drawn'"),
    (["--end-task-at", "0"], "end_task_at must be a training success rate in (0, 1]"),
    (["--end-task-at", "1.5"], "end_task_at must be a training success rate in (0, 1]"),
    (["--carry-budget"], "set end_task_at too"),
    (["--critic-start", "reset", "--task-start", "drawn"], "not 'drawn'"),
    (["--method", "hnppo-fc", "--task-start", "previous", "--critic-start", "reset"], "--critic-start applies to hnppo"),
    (["--method", "ppo", "--critic-start", "reset"], "--critic-start applies to hnppo, not ppo"),
    (["--updates-per-task", "2,2,2,2,2,0"], "--updates-per-task must be positive"),
]


@pytest.mark.parametrize("extra,message", BAD)
def test_bad_input(tmp_path, capsys, extra, message):
    out = tmp_path / "study"
    argv = ["--method", "hnppo", "--out", str(out), "--tasks", "0,1", "--seeds", "1", "--preset", "smoke",
            "--protocol", "paper"]
    # later flags win in argparse; put the bad one last
    with pytest.raises(SystemExit) as exc:
        run_cl.main(argv + extra)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_out_with_other_study(runs, capsys):
    _, outs = runs
    out = outs["hnppo"]
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    with pytest.raises(SystemExit):
        _run(out, "hnppo", "--lr", "0.001")
    assert "holds a different study" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _run(out, "hnppo", "--lr", "0.001", "--resume")
    assert "holds a different study" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _run(out, "hnppo")  # the same study without --resume
    assert "pass --resume" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before


def test_study_identity_ignores_sections_a_method_never_reads(tmp_path, capsys):
    """A plain-PPO study resumes after HN-PPO's defaults change; an HN-PPO study does not, nor does a PPO
    study whose PPO settings changed."""
    def record(method, *extra):
        argv = ["--method", method, "--out", str(tmp_path / method), "--tasks", "0,1", "--seeds", "1",
                "--preset", "smoke", *extra]
        parser = run_cl.build_parser()
        args = parser.parse_args(argv)
        return run_cl.config_record(run_cl.build_config(args, parser), args), parser

    for method, same in (("ppo", True), ("hnppo", False)):
        old, parser = record(method)
        out = tmp_path / method
        out.mkdir()
        (out / "study.json").write_text(json.dumps(old))
        changed = json.loads(json.dumps(old))
        changed["config"]["hnppo"]["lr"] *= 2  # as when HN-PPO's preset moves on
        if same:
            run_cl._check_out(out, changed, True, parser)
        else:
            with pytest.raises(SystemExit):
                run_cl._check_out(out, changed, True, parser)
            assert "holds a different study (differs in config.hnppo)" in capsys.readouterr().err
    old, parser = record("ppo")
    with pytest.raises(SystemExit):
        run_cl._check_out(tmp_path / "ppo", record("ppo", "--lr", "0.000777")[0], True, parser)
    assert "differs in config.ppo)" in capsys.readouterr().err
    # a study from before the window-best check is named, with the flag that repeats it
    sched = ("--restart-every", "1")
    old, parser = record("hnppo", *sched, "--restart-check", "last")
    out = tmp_path / "check"
    out.mkdir()
    (out / "study.json").write_text(json.dumps(old))
    with pytest.raises(SystemExit):
        run_cl._check_out(out, record("hnppo", *sched, "--restart-check", "window-best")[0], True, parser)
    assert "differs in config.protocol); choose another --out; a study run before the task protocol was one " \
           "object repeats with --protocol paper" in capsys.readouterr().err


def test_presets_carry_their_hnppo_optimizer():
    """cpu: optax Adam at the preset's lr/clip/beta; paper: the reference values; flags win over both."""
    from experiments.presets import CPU
    from hnppo_jax.hnppo import HNPPOConfig

    cpu = _config("--method", "hnppo").hnppo
    assert (cpu.adam_flavor, cpu.lr, cpu.max_grad_norm, cpu.beta, cpu.critic_lr) == (
        CPU.hnppo_adam_flavor, CPU.hnppo_lr, CPU.hnppo_max_grad_norm, CPU.hnppo_beta, CPU.hnppo_critic_lr)
    paper, ref = _config("--method", "hnppo", "--preset", "paper").hnppo, HNPPOConfig()
    assert (paper.adam_flavor, paper.lr, paper.max_grad_norm, paper.beta, paper.critic_lr) == (
        ref.adam_flavor, ref.lr, ref.max_grad_norm, ref.beta, ref.critic_lr)
    flags = _config("--method", "hnppo-fc", "--adam-flavor", "torch", "--lr", "0.005", "--beta", "0.001").hnppo
    assert (flags.adam_flavor, flags.lr, flags.beta, flags.max_grad_norm) == ("torch", 0.005, 0.001, 0.5)
    assert _config("--method", "hnppo-fc-beta0").hnppo.beta == 0.0
    assert _config("--method", "hnppo-fc", "--critic-lr", "3e-4").hnppo.critic_lr == 3e-4
    assert _config("--method", "hnppo", "--update-rule", "paper", "--head-lr", "1e-5").hnppo.head_lr == 1e-5
    paced = _config("--method", "hnppo", "--update-rule", "paper", "--hidden-lr", "1e-7", "--head-bias-lr", "5e-4",
                    "--embedding-lr", "1e-4").hnppo
    assert (paced.hidden_lr, paced.head_bias_lr, paced.embedding_lr) == (1e-7, 5e-4, 1e-4)
    assert _config("--method", "ppo").ppo.lr == 1e-3  # the presets' HN-PPO values never reach the PPO baselines
    rules = _config("--method", "hnppo", "--update-rule", "paper", "--hnet-init", "hyperfan").hnppo
    assert (rules.update_rule, rules.hnet_init) == ("paper", "hyperfan")
    assert (paper.update_rule, paper.hnet_init) == ("paper", "torch")  # the paper preset keeps the reference
    assert paper.loss == ref.loss and (paper.task_start, cpu.task_start) == ("drawn", "previous")
    assert cpu.loss == CPU.hnppo_loss and cpu.loss.ent_coef == 0.0


def test_adam_flavor_only_for_hnppo_methods(capsys):
    with pytest.raises(SystemExit):
        _config("--method", "ppo", "--adam-flavor", "optax")
    assert "--adam-flavor apply to the hnppo methods, not ppo" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "ppo", "--adam-flavor", "optax", "--hnet-init", "bias")
    assert "--adam-flavor/--hnet-init apply to the hnppo methods" in capsys.readouterr().err  # the flags given
    with pytest.raises(SystemExit):
        _config("--method", "ppo", "--update-rule", "output")
    assert "apply to the hnppo methods" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--update-rule", "sgd")
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--hnet-init", "xavier")
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "ppo-finetune", "--task-start", "previous")
    assert "apply to the hnppo methods" in capsys.readouterr().err
    assert _config("--method", "hnppo", "--task-start", "previous").hnppo.task_start == "previous"
    assert _config("--method", "hnppo", "--task-start", "previous-shrink-perturb",
                   "--start-keep", "0.8").hnppo.start_keep == 0.8
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--task-start", "previous", "--start-keep", "0.8")
    assert "--start-keep applies to the previous-shrink-perturb start" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--task-start", "previous-shrink-perturb", "--start-keep", "1")
    assert "start_keep" in capsys.readouterr().err
    assert _config("--method", "hnppo", "--value-loss", "clipped_mse").hnppo.loss.value_loss == "clipped_mse"
    assert _config("--method", "hnppo", "--mean-bound-coef", "0.5").hnppo.loss.mean_bound_coef == 0.5
    assert _config("--method", "ppo", "--mean-bound-coef", "0.5").ppo.loss.mean_bound_coef == 0.5
    with pytest.raises(SystemExit):
        _config("--method", "ppo", "--mean-bound-coef", "-1")
    assert "mean_bound_coef must be >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--value-loss", "huber")
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a config error is a parser error too
        _config("--method", "hnppo", "--update-rule", "output", "--head-lr", "1e-5")
    assert "do not apply with update_rule='output'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _config("--method", "hnppo", "--adam-flavor", "sgd")
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize("program", ["run_cl", "compare", "evaluate", "report", "render"])
def test_every_option_of_the_user_programs_says_what_it_does(program, capsys):
    """--help gives every option of the five user programs a line of its own (hidden test hooks aside)."""
    import argparse
    import importlib

    parser = importlib.import_module(f"experiments.{program}").build_parser()
    options = [a for a in parser._actions if a.option_strings and a.help != argparse.SUPPRESS]
    assert options and all(a.help and a.help.strip() for a in options), [a.option_strings for a in options
                                                                          if not a.help]
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["--help"])
    text = capsys.readouterr().out
    assert exc.value.code == 0 and all(a.option_strings[0] in text for a in options)


def test_the_compact_preset_is_the_compact_runs_flags():
    """--preset compact builds the config that docs/runs/compact-torch-0-1-3s ran with flags on the cpu preset
    (its study.json records it), and its hypernetwork is smaller than the six networks it generates."""
    import dataclasses
    from pathlib import Path

    from hnppo_jax.footprint import kept_after_training
    from hnppo_jax.study import study_identity, study_record

    compact = _config("--method", "hnppo", "--preset", "compact")
    flags = _config("--method", "hnppo", "--protocol", "paper", "--update-rule", "paper", "--hnet-init", "torch",
                    "--task-start", "drawn", "--chunk-size", "256", "--hypernet-hidden", "64,64")
    assert compact == flags
    run = Path(__file__).resolve().parents[1] / "docs/runs/compact-torch-0-1-3s"
    recorded = study_identity(json.loads((run / "study.json").read_text()))["config"]
    mine = study_identity(study_record(compact, [0, 1], [1, 27182, 31415], preset="compact"))["config"]
    assert mine == recorded
    kept = kept_after_training(mine, 6)
    assert kept["numbers"] == 22_232 + 6 * 8 and kept["compression_ratio"] < 1
    ppo, ppo_cpu = _config("--method", "ppo", "--preset", "compact"), _config("--method", "ppo", "--protocol", "paper")
    assert dataclasses.replace(ppo, hnppo=ppo_cpu.hnppo) == ppo_cpu  # the baselines: the cpu preset's, paper protocol


def _as_recorded(config, folder, preset):
    """(this config's study identity, the one the committed run folder's study.json records)."""
    from pathlib import Path

    from hnppo_jax.study import study_identity, study_record

    run = Path(__file__).resolve().parents[1] / "docs" / "runs" / folder
    recorded = study_identity(json.loads((run / "study.json").read_text()))["config"]
    return study_identity(study_record(config, list(range(6)), [1, 27182, 31415], preset=preset))["config"], recorded


def test_the_compact_adaptive_preset_is_the_h5_runs_flags():
    """--preset compact-adaptive with hnppo-fc is the configuration docs/runs/compact-fc-adaptive-0-5-3s ran
    with flags on the compact preset (its study.json records it)."""
    preset = _config("--method", "hnppo-fc", "--preset", "compact-adaptive")
    flags = _config("--method", "hnppo-fc", "--preset", "compact", "--task-start", "previous-embedding",
                    "--protocol", "adaptive-embedding")
    assert preset == flags and preset.protocol.name == "adaptive-embedding"
    mine, recorded = _as_recorded(preset, "compact-fc-adaptive-0-5-3s", "compact")
    assert mine == recorded


def test_the_compact_base_preset_is_the_h9_runs_flags():
    """--preset compact-base with hnppo-fc is the configuration docs/runs/compact-fc-base-0-5-3s ran with
    flags on compact-adaptive (its study.json records it); its footprint stays below six actors."""
    from hnppo_jax.footprint import kept_after_training

    preset = _config("--method", "hnppo-fc", "--preset", "compact-base")
    flags = _config("--method", "hnppo-fc", "--preset", "compact-adaptive", "--base-vector", "--hnet-init", "bias")
    assert preset == flags and preset.hnppo.base_vector and preset.hnppo.hnet_init == "bias"
    mine, recorded = _as_recorded(preset, "compact-fc-base-0-5-3s", "compact-adaptive")
    assert mine == recorded
    kept = kept_after_training(mine, 6)
    assert kept["numbers"] == 27_692 and kept["compression_ratio"] < 1


def test_the_compact_heads_preset_is_the_h17_runs_flags():
    """--preset compact-heads with hnppo-fc is the configuration docs/runs/compact-fc-base-heads-0-5-3s (H17)
    ran with flags on compact-base (its study.json records it): 30,032 numbers, ratio 0.90. Its flags are HN
    fields: a baseline under the preset takes none of them."""
    from hnppo_jax.footprint import kept_after_training

    preset = _config("--method", "hnppo-fc", "--preset", "compact-heads")
    flags = _config("--method", "hnppo-fc", "--preset", "compact-base", "--own-log-std", "--task-heads")
    assert preset == flags and preset.hnppo.own_log_std and preset.hnppo.task_heads
    assert preset.hnppo.task_start == "previous-embedding" and preset.hnppo.update_rule == "paper"
    mine, recorded = _as_recorded(preset, "compact-fc-base-heads-0-5-3s", "compact-base")
    assert mine == recorded
    kept = kept_after_training(mine, 6)
    assert kept["numbers"] == 30_032 and kept["compression_ratio"] < 1
    ppo = _config("--method", "ppo", "--preset", "compact-heads")  # the baselines take no HN field from it
    assert ppo.method == "ppo" and ppo.ppo == _config("--method", "ppo", "--preset", "compact-base").ppo


H20_FLAGS = ("--protocol", "adaptive-embedding", "--update-rule", "paper", "--hnet-init", "bias", "--task-start",
             "previous-embedding", "--head-lr", "1.5e-5", "--head-bias-lr", "1e-3", "--hidden-lr", "1e-7",
             "--embedding-lr", "1e-4", "--restart-source", "previous", "--restart-start", "previous-output-reset",
             "--pull-restart-start", "drawn")


def test_the_paper_full_preset_is_the_h20_runs_flags():
    """--preset paper-full with hnppo-fc is the configuration docs/runs/paper-full-h20-0-5-3s ran with flags
    on the cpu preset (its study.json records the protocol as custom, which today's registry names). The
    baselines take none of its HN fields; --update-rule output drops its paper-rule rates (and needs a task
    start other than the embedding's, which the output rule never trains)."""
    preset = _config("--method", "hnppo-fc", "--preset", "paper-full")
    flags = _config("--method", "hnppo-fc", *H20_FLAGS)
    assert preset == flags and preset.protocol.name == "adaptive-embedding-output-reset"
    hn = preset.hnppo
    assert (hn.update_rule, hn.hnet_init, hn.task_start) == ("paper", "bias", "previous-embedding")
    assert (hn.head_lr, hn.head_bias_lr, hn.hidden_lr, hn.embedding_lr) == (1.5e-5, 1e-3, 1e-7, 1e-4)
    mine, recorded = _as_recorded(preset, "paper-full-h20-0-5-3s", "cpu")
    assert mine == recorded and recorded["protocol"]["name"] == "adaptive-embedding-output-reset"
    ppo = _config("--method", "ppo", "--preset", "paper-full")
    assert ppo.ppo == _config("--method", "ppo").ppo
    output = _config("--method", "hnppo-fc", "--preset", "paper-full", "--update-rule", "output", "--task-start",
                     "previous").hnppo
    assert output.update_rule == "output" and (output.head_bias_lr, output.hidden_lr, output.embedding_lr) == (None,) * 3
    # a rate given on the command line still wins over the preset's
    assert _config("--method", "hnppo-fc", "--preset", "paper-full", "--hidden-lr", "1e-6").hnppo.hidden_lr == 1e-6


def test_named_presets_are_frozen():
    """A preset's meaning never changes under its name (a changed one gets a new name, as protocols do): the
    entries as defined, its HN-PPO fields left at None where the paper's defaults apply."""
    import dataclasses

    from experiments.presets import PRESETS

    def fields(name):
        d = dataclasses.asdict(PRESETS[name])
        d.pop("doc")
        return {k: v for k, v in d.items() if v is not None}

    assert set(PRESETS) == {"paper", "cpu", "compact", "compact-adaptive", "compact-base", "compact-heads",
                            "paper-full", "smoke"}
    assert fields("paper") == {"name": "paper", "num_envs": 8, "rollout_steps": 4096,
                               "updates_per_task": (366, 366, 366, 366, 732, 732), "epochs": 10,
                               "minibatches": 256, "eval_every": 6, "eval_worlds": 100, "episode_length": 128,
                               "protocol": "paper"}
    assert fields("cpu") == {"name": "cpu", "num_envs": 128, "rollout_steps": 128, "updates_per_task": (144,) * 6,
                             "epochs": 4, "minibatches": 16, "eval_every": 12, "eval_worlds": 100,
                             "episode_length": 128, "hnppo_adam_flavor": "torch", "hnppo_lr": 0.001,
                             "hnppo_max_grad_norm": 0.5, "hnppo_beta": 5.0, "hnppo_critic_lr": 0.001,
                             "hnppo_hnet_init": "bias", "hnppo_update_rule": "output", "hnppo_task_start": "previous",
                             "hnppo_loss": {"clip_eps": 0.2, "vf_coef": 0.5, "ent_coef": 0.0, "value_loss": "max",
                                            "value_clip": None, "normalize_advantages": False,
                                            "mean_bound_coef": 0.0},
                             "protocol": "adaptive"}
    compact = {**fields("cpu"), "name": "compact", "hnppo_hnet_init": "torch", "hnppo_update_rule": "paper",
               "hnppo_task_start": "drawn", "hnppo_chunk_size": 256, "hnppo_hypernet_hidden": (64, 64),
               "protocol": "paper"}
    assert fields("compact") == compact
    assert fields("compact-adaptive") == {**compact, "name": "compact-adaptive",
                                          "hnppo_task_start": "previous-embedding", "protocol": "adaptive-embedding"}
    assert fields("compact-base") == {**fields("compact-adaptive"), "name": "compact-base", "hnppo_hnet_init": "bias",
                                      "hnppo_base_vector": True}
    assert fields("compact-heads") == {**fields("compact-base"), "name": "compact-heads", "hnppo_own_log_std": True,
                                       "hnppo_task_heads": True}
    assert fields("paper-full") == {**fields("cpu"), "name": "paper-full", "hnppo_update_rule": "paper",
                                    "hnppo_task_start": "previous-embedding", "hnppo_head_lr": 1.5e-5,
                                    "hnppo_head_bias_lr": 1e-3, "hnppo_hidden_lr": 1e-7, "hnppo_embedding_lr": 1e-4,
                                    "protocol": "adaptive-embedding-output-reset"}
    assert fields("smoke") == {"name": "smoke", "num_envs": 4, "rollout_steps": 16, "updates_per_task": (2,) * 6,
                               "epochs": 1, "minibatches": 2, "eval_every": 1, "eval_worlds": 2, "episode_length": 16,
                               "protocol": "paper"}
    with pytest.raises(dataclasses.FrozenInstanceError):
        PRESETS["cpu"].num_envs = 64
