"""Continual-learning study: train a method through a task sequence, evaluate, write results.

    python -m experiments.run_cl --method hnppo --tasks 0-5 --seeds 1,27182,31415 --preset cpu --out runs/NAME

The argument parser and presets around :func:`hnppo_jax.study.run_study` (the study loop, its programs,
checkpoints and outputs live there, for notebooks and other tools to call).

Seeds are vmapped in one program. Per task: an agent/env start, then ``updates // eval_every`` calls of one
compiled chunk program (``eval_every`` PPO updates), each followed by a held-out evaluation (the learning
curve) and a progress line; after the task, row i of the accuracy matrix R and a checkpoint
(``checkpoints/after_task_<i>/``, an orbax checkpoint of the agent states, and ``after_task_<i>.progress.json``).
``--resume`` continues after the last finished task and ends with the same numbers as an uninterrupted run.

R[i][j] (success on task j after training task i): hnppo / hnppo-fc use the embedding of task min(i, j);
ppo-finetune the current agent; ppo and hnppo-fresh (a new agent per task) the agent trained on task j
when j <= i and the current agent when j > i (``--per-task-eval own``), or the current agent (trained on
task i) everywhere (``--per-task-eval current``, the default: the reading that gives the paper's PPO its
REM of 0.29; with ``own`` these methods cannot forget by construction).

Outputs in ``--out``: study.json (the study's identity), results.json, curves.csv, curves.png,
accuracy_matrix.png, checkpoints/.

Scale out (docs/SCALING.md): ``--devices N`` shards the seed axis of every program over N devices; with
``HNPPO_COORDINATOR`` / ``HNPPO_NUM_PROCESSES`` / ``HNPPO_PROCESS_ID`` set (or ``HNPPO_DISTRIBUTED=1`` under
SLURM and the like), each process joins one ``jax.distributed`` run, and process 0 writes the files.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import sys
from pathlib import Path


from experiments.presets import HN_SCHEDULED, PRESETS
from hnppo_jax.hnppo import CRITIC_STARTS, TASK_STARTS

METHOD_CHOICES = ("ppo", "ppo-finetune", "hnppo-fresh", "hnppo", "hnppo-fc", "hnppo-fc-beta0")


# --------------------------------------------------------------------------------------------- parsing


def parse_tasks(text: str) -> tuple[int, ...]:
    from door_mjx.tasks import NUM_TASKS

    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-")
                a, b = int(a), int(b)
                if b < a:
                    raise argparse.ArgumentTypeError(f"bad task range {part!r}")
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--tasks must look like '0-5' or '0,2,3', got {text!r}") from None
    if not out:
        raise argparse.ArgumentTypeError("--tasks is empty")
    bad = [t for t in out if not 0 <= t < NUM_TASKS]
    if bad:
        raise argparse.ArgumentTypeError(f"task ids must be in [0, {NUM_TASKS}), got {bad}")
    if len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"task ids must not repeat, got {out}")
    return tuple(out)


def parse_seeds(text: str) -> tuple[int, ...]:
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError("--seeds is empty")
    try:
        seeds = tuple(int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds must be comma-separated ints, got {text!r}") from None
    if any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"seeds must be >= 0, got {seeds}")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"seeds must not repeat, got {seeds}")
    return seeds


def parse_updates(text: str) -> tuple[int, ...]:
    """``"144"`` -> (144,); ``"144,144,216,216,216,216"`` -> one per task id."""
    from door_mjx.tasks import NUM_TASKS

    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an int or {NUM_TASKS} comma-separated ints, got {text!r}") from None
    if len(values) not in (1, NUM_TASKS):
        raise argparse.ArgumentTypeError(f"expected one value or {NUM_TASKS} (one per task id 0-{NUM_TASKS - 1}), "
                                         f"got {len(values)}")
    return values


def build_parser() -> argparse.ArgumentParser:
    from hnppo_jax.train import RESTART_CHECKS, RESTART_SOURCES  # build_config imports hnppo_jax.train anyway

    p = argparse.ArgumentParser(prog="python -m experiments.run_cl", description=__doc__.split("\n")[0])
    p.add_argument("--method", required=True, help=f"one of {', '.join(METHOD_CHOICES)}")
    p.add_argument("--tasks", type=parse_tasks, default=parse_tasks("0-5"), help="'0-5' or '0,2,3'")
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("1"), help="e.g. 1,27182,31415")
    p.add_argument("--preset", default="cpu", help=f"one of {', '.join(PRESETS)} (default cpu)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--resume", action="store_true", help="continue an interrupted study in --out")
    p.add_argument("--branch-from", type=Path, default=None,
                   help="start --out from this study's checkpoint after --branch-after: allowed when the configs "
                        "differ only in the schedule (restart, early end) and it would have decided the same on "
                        "those tasks (hnppo_jax.branch); the rest trains under this study's schedule")
    p.add_argument("--branch-after", type=int, default=None, help="with --branch-from: the task position K")
    g = p.add_argument_group("overrides (default: the preset's / the method's)")
    g.add_argument("--updates-per-task", type=parse_updates, default=None,
                   help="PPO updates per task: one int for every task, or one per task id 0-5 (e.g. "
                        "144,144,216,216,216,216)")
    g.add_argument("--restart-every", type=int, default=None,
                   help="stall restart: after every N-th chunk of a task but the last, a seed whose training "
                        "success over that chunk is below --restart-below begins the task again (0: off, the "
                        "default; TrainConfig.restart_every)")
    g.add_argument("--restart-below", type=float, default=None,
                   help="stall restart: the training success below which a seed restarts (default 0.01)")
    g.add_argument("--restart-check", choices=RESTART_CHECKS, default=None,
                   help="stall restart: the training success it reads, the window's last chunk (last, the "
                        "default) or its best (window-best: restart only where every chunk of the window is "
                        "below --restart-below; TrainConfig.restart_check)")
    g.add_argument("--restart-start", choices=TASK_STARTS,
                   default=None, help="HN-PPO: the task start a stall restart begins with (default: --task-start's; "
                                      "TrainConfig.restart_start)")
    g.add_argument("--restart-source", choices=RESTART_SOURCES, default=None,
                   help="HN-PPO: the network a stall restart starts from: the previous task's (previous, the "
                        "default) or, restart K at task position p, position (p - 1 - K) mod p's, every earlier "
                        "task's in turn (earlier), or restart 1 with --restart-start at the previous network and "
                        "restart K >= 2 with --task-start at position (p - K) mod p's (reset-then-earlier; "
                        "TrainConfig.restart_source)")
    g.add_argument("--end-task-at", type=_rate_or_off, default=None,
                   help="end a task after the first chunk in which every seed's training success is at least P "
                        "(default: off, every task runs its whole budget, or the preset's HN schedule's; 'off' "
                        "drops that; TrainConfig.end_task_at)")
    g.add_argument("--no-schedule", action="store_true",
                   help="hnppo/hnppo-fc: leave out the preset's task schedule (its per-task budgets, stall "
                        "restart and early end; presets.HNSchedule): the baselines' budgets, every task run "
                        "whole; the schedule's flags still apply")
    g.add_argument("--carry-budget", action=argparse.BooleanOptionalAction, default=None,
                   help="with --end-task-at: the chunks a task leaves unspent are added to the next task's "
                        "budget (TrainConfig.carry_budget)")
    for flag, typ in [("--num-envs", int), ("--rollout-steps", int),
                      ("--steps-per-task", int), ("--epochs", int), ("--minibatches", int),
                      ("--eval-every", int), ("--eval-worlds", int), ("--episode-length", int),
                      ("--beta", float), ("--lr", float), ("--max-grad-norm", float), ("--clip", float),
                      ("--ent-coef", float), ("--vf-coef", float), ("--adam-eps", float), ("--gamma", float),
                      ("--gae-lambda", float), ("--reward-clip", float), ("--embedding-dim", int),
                      ("--critic-lr", float), ("--head-lr", float), ("--head-bias-lr", float),
                      ("--hidden-lr", float), ("--embedding-lr", float), ("--mean-bound-coef", float),
                      ("--eval-seed", int), ("--world-seed", int)]:
        g.add_argument(flag, type=typ, default=None)
    g.add_argument("--noise-correlation", type=float, default=None,
                   help="exploration noise: lag-1 correlation rho in [0, 1) of each env's AR(1) noise within an "
                        "episode (0: independent per step, the reference; TrainConfig.noise_correlation)")
    g.add_argument("--hnet-init", choices=("torch", "bias", "hyperfan"), default=None,
                   help="HN-PPO's hypernetwork init: torch (the reference), bias (head emits PPO's init), hyperfan")
    g.add_argument("--update-rule", choices=("paper", "output"), default=None,
                   help="HN-PPO's step: paper (Adam on every hypernetwork weight + lookahead regularizer) or "
                        "output (PPO's Adam on the generated network, solved into the head with earlier "
                        "tasks held; hnppo_jax/head_step.py)")
    g.add_argument("--value-loss", choices=("max", "clipped_mse"), default=None,
                   help="value loss: max (PPO's) or clipped_mse (the HN-PPO reference's)")
    g.add_argument("--task-start", choices=TASK_STARTS, default=None,
                   help="HN-PPO: a new task's generated network starts where its drawn embedding maps (drawn, "
                        "the reference), at the previous task's network (previous; head solve, earlier tasks held at beta > 0), there "
                        "with the actor's output layer at PPO's init (previous-output-reset), the previous actor shrunk "
                        "toward a fresh init by --start-keep (previous-shrink-perturb), or, per seed, previous "
                        "when that network already opens the new door on training worlds, else the output reset "
                        "(transfer-gated)")
    g.add_argument("--critic-start", choices=CRITIC_STARTS, default=None,
                   help="HN-PPO with a generated critic and a task start other than drawn: a new task's critic "
                        "starts at the previous task's (previous, the default) or at PPO's initial critic "
                        "(reset; HNPPOConfig.critic_start)")
    g.add_argument("--start-keep", type=float, default=None,
                   help="previous-shrink-perturb start (--task-start or --restart-start): the previous actor's "
                        "share, the rest a fresh PPO init draw (default 0.5; HNPPOConfig.start_keep)")
    g.add_argument("--transfer-threshold", type=float, default=None,
                   help="transfer-gated start: the previous network's success on the new task (fresh training "
                        "worlds) at or above which it is kept (default 0.5)")
    g.add_argument("--adam-flavor", choices=("torch", "optax"), default=None,
                   help="HN-PPO's Adam: torch (the reference, eps before bias correction) or optax")
    p.add_argument("--backend", choices=("auto", "mjx", "mujoco"), default="auto",
                   help="physics: MJX-JAX, or MuJoCo C inside the compiled program; auto = mujoco on CPU, mjx on GPU")
    p.add_argument("--threads", type=int, default=0, help="MuJoCo C threads (0: all cores)")
    p.add_argument("--devices", type=int, default=1,
                   help="split the seeds over this many devices (a multiple of it seeds; in a multi-process run, "
                        "the devices of all processes; docs/SCALING.md). Each seed keeps its keys; the rounding, like a "
                        "change of the seed list, is the layout's")
    p.add_argument("--per-task-eval", choices=("own", "current"), default="current",
                   help="ppo/hnppo-fresh: evaluate earlier tasks with the current agent (default) or their own")
    p.add_argument("--compile-cache", default=os.environ.get("HNPPO_JAX_CACHE"),
                   help="JAX persistent compilation cache dir (default $HNPPO_JAX_CACHE; none if unset)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--stop-after-task", type=int, default=None, help=argparse.SUPPRESS)  # tests: interrupt
    return p


def _rate_or_off(text: str):
    """--end-task-at's type: a success rate, or 'off' (no early end, whatever the preset's schedule says)."""
    if text == "off":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--end-task-at takes a success rate or 'off', got {text!r}") from None


def _positive(parser, name, value):
    if value is not None and (value <= 0):
        parser.error(f"--{name} must be positive, got {value}")


def preset_hnppo_config(preset) -> "HNPPOConfig":
    """HNPPOConfig's defaults (the paper's) with the preset's HN-PPO optimizer values put in."""
    from hnppo_jax.hnppo import HNPPOConfig

    values = {"adam_flavor": preset.hnppo_adam_flavor, "lr": preset.hnppo_lr,
              "max_grad_norm": preset.hnppo_max_grad_norm, "beta": preset.hnppo_beta,
              "critic_lr": preset.hnppo_critic_lr, "head_lr": preset.hnppo_head_lr,
              "hnet_init": preset.hnppo_hnet_init, "update_rule": preset.hnppo_update_rule,
              "task_start": preset.hnppo_task_start, "loss": preset.hnppo_loss}
    return HNPPOConfig(**{k: v for k, v in values.items() if v is not None})


def build_config(args, parser):
    """TrainConfig from preset + flags; every problem is a parser.error (nothing compiled or written)."""
    from door_mjx.env import EnvConfig
    from hnppo_jax.hnppo import HNPPOConfig
    from hnppo_jax.ppo_agent import PPOAgentConfig
    from hnppo_jax.train import HN_METHODS, TrainConfig

    if args.method not in METHOD_CHOICES:
        parser.error(f"unknown method {args.method!r}; choose one of {', '.join(METHOD_CHOICES)}")
    if args.preset not in PRESETS:
        parser.error(f"unknown preset {args.preset!r}; choose one of {', '.join(PRESETS)}")
    if args.updates_per_task is not None and min(args.updates_per_task) <= 0:
        parser.error(f"--updates-per-task must be positive, got {','.join(map(str, args.updates_per_task))}")
    for name in ("num_envs", "rollout_steps", "steps_per_task", "epochs", "minibatches",
                 "eval_every", "eval_worlds", "episode_length", "lr", "max_grad_norm", "clip", "gamma",
                 "reward_clip", "embedding_dim"):
        _positive(parser, name.replace("_", "-"), getattr(args, name))
    if args.updates_per_task is not None and args.steps_per_task is not None:
        parser.error("give --updates-per-task or --steps-per-task, not both")
    method = args.method
    beta = args.beta
    if method == "hnppo-fc-beta0":
        if beta not in (None, 0.0):
            parser.error("hnppo-fc-beta0 is hnppo-fc with --beta 0; do not pass another --beta")
        method, beta = "hnppo-fc", 0.0
    pre = PRESETS[args.preset]
    pick = lambda v, d: d if v is None else v
    num_envs = pick(args.num_envs, pre.num_envs)
    rollout = pick(args.rollout_steps, pre.rollout_steps)
    eval_every = pick(args.eval_every, pre.eval_every)
    # The preset's schedule for the HN methods that start from an earlier network (presets.HNSchedule).
    sched = None if args.no_schedule or method not in HN_SCHEDULED else pre.hn_schedule
    ups = pre.updates_per_task if sched is None else sched.updates_per_task
    restart_every = pick(args.restart_every, 0 if sched is None else sched.restart_every)
    # A restart turned off by the flag takes none of the preset's restart settings with it.
    restart_start = args.restart_start if sched is None or not restart_every else pick(args.restart_start,
                                                                                        sched.restart_start)
    restart_source = pick(args.restart_source, "previous" if sched is None or not restart_every
                          else sched.restart_source)
    restart_check = pick(args.restart_check, "last" if sched is None or not restart_every
                         else sched.restart_check)
    end_task_at = args.end_task_at if sched is None else pick(args.end_task_at, sched.end_task_at)
    if end_task_at == "off":  # the preset schedule's early end (and its carry) dropped
        end_task_at = None
    carry_budget = pick(args.carry_budget, sched is not None and sched.carry_budget and end_task_at is not None)
    if args.updates_per_task is not None:
        ups = args.updates_per_task * (len(ups) if len(args.updates_per_task) == 1 else 1)
    elif args.steps_per_task is not None:  # rounded up to whole updates, then to whole eval periods
        n = math.ceil(args.steps_per_task / (num_envs * rollout))
        ups = (math.ceil(n / eval_every) * eval_every,) * len(ups)
    ups = tuple(ups)
    try:
        env_kw = {}
        if args.world_seed is not None:
            env_kw["world_seed"] = args.world_seed
        if args.threads < 0:
            parser.error(f"--threads must be >= 0, got {args.threads}")
        # Record the concrete backend in the study (a resumed study keeps its physics).
        env_kw["backend"] = EnvConfig(backend=args.backend).resolved_backend()
        env_kw["threads"] = args.threads
        env = EnvConfig(episode_length=pick(args.episode_length, pre.episode_length), **env_kw)
        hn_default, ppo_default = preset_hnppo_config(pre), PPOAgentConfig()
        hn_loss = dataclasses.replace(
            hn_default.loss, clip_eps=pick(args.clip, hn_default.loss.clip_eps),
            ent_coef=pick(args.ent_coef, hn_default.loss.ent_coef), vf_coef=pick(args.vf_coef, hn_default.loss.vf_coef),
            value_loss=pick(args.value_loss, hn_default.loss.value_loss),
            mean_bound_coef=pick(args.mean_bound_coef, hn_default.loss.mean_bound_coef))
        hn_only = {"--beta": beta, "--embedding-dim": args.embedding_dim, "--adam-flavor": args.adam_flavor,
                   "--critic-lr": args.critic_lr, "--head-lr": args.head_lr, "--hnet-init": args.hnet_init,
                   "--update-rule": args.update_rule, "--head-bias-lr": args.head_bias_lr,
                   "--hidden-lr": args.hidden_lr, "--embedding-lr": args.embedding_lr,
                   "--task-start": args.task_start, "--transfer-threshold": args.transfer_threshold,
                   "--critic-start": args.critic_start, "--start-keep": args.start_keep}
        given = [flag for flag, v in hn_only.items() if v is not None]
        if method not in HN_METHODS and given:
            parser.error(f"{'/'.join(given)} apply to the hnppo methods, not {method}")
        hn = dataclasses.replace(
            hn_default, lr=pick(args.lr, hn_default.lr), beta=pick(beta, hn_default.beta),
            max_grad_norm=pick(args.max_grad_norm, hn_default.max_grad_norm),
            adam_eps=pick(args.adam_eps, hn_default.adam_eps),
            adam_flavor=pick(args.adam_flavor, hn_default.adam_flavor),
            critic_lr=pick(args.critic_lr, hn_default.critic_lr),
            head_lr=pick(args.head_lr, None if args.update_rule == "output" else hn_default.head_lr),
            head_bias_lr=args.head_bias_lr, hidden_lr=args.hidden_lr, embedding_lr=args.embedding_lr,
            hnet_init=pick(args.hnet_init, hn_default.hnet_init),
            update_rule=pick(args.update_rule, hn_default.update_rule),
            task_start=pick(args.task_start, hn_default.task_start),
            critic_start=pick(args.critic_start, pick(pre.hnppo_critic_start, hn_default.critic_start)
                              if method == "hnppo" else hn_default.critic_start),
            transfer_threshold=pick(args.transfer_threshold, hn_default.transfer_threshold),
            start_keep=pick(args.start_keep, hn_default.start_keep),
            embedding_dim=pick(args.embedding_dim, hn_default.embedding_dim), loss=hn_loss)
        if args.transfer_threshold is not None and hn.task_start != "transfer-gated":
            parser.error(f"--transfer-threshold applies to --task-start transfer-gated, not {hn.task_start!r}")
        if args.start_keep is not None and "previous-shrink-perturb" not in (hn.task_start, restart_start):
            parser.error("--start-keep applies to the previous-shrink-perturb start (--task-start or "
                         f"--restart-start), not {hn.task_start!r}")
        ppo_loss = dataclasses.replace(
            ppo_default.loss, clip_eps=pick(args.clip, ppo_default.loss.clip_eps),
            ent_coef=pick(args.ent_coef, ppo_default.loss.ent_coef),
            vf_coef=pick(args.vf_coef, ppo_default.loss.vf_coef),
            value_loss=pick(args.value_loss, ppo_default.loss.value_loss),
            mean_bound_coef=pick(args.mean_bound_coef, ppo_default.loss.mean_bound_coef))
        ppo = dataclasses.replace(
            ppo_default, lr=pick(args.lr, ppo_default.lr),
            max_grad_norm=pick(args.max_grad_norm, ppo_default.max_grad_norm),
            adam_eps=pick(args.adam_eps, ppo_default.adam_eps), loss=ppo_loss)
        config = TrainConfig(
            method=method, env=env, hnppo=hn, ppo=ppo, num_envs=num_envs, rollout_steps=rollout,
            updates_per_task=ups, epochs=pick(args.epochs, pre.epochs),
            minibatches=pick(args.minibatches, pre.minibatches), eval_every=eval_every,
            eval_worlds=pick(args.eval_worlds, pre.eval_worlds), gamma=pick(args.gamma, 0.99),
            gae_lambda=pick(args.gae_lambda, 0.95), reward_clip=pick(args.reward_clip, 10.0),
            eval_seed=pick(args.eval_seed, 0), noise_correlation=pick(args.noise_correlation, 0.0),
            restart_every=restart_every, restart_below=pick(args.restart_below, 0.01),
            restart_check=restart_check, restart_start=restart_start, restart_source=restart_source,
            end_task_at=end_task_at, carry_budget=carry_budget)
    except ValueError as exc:
        parser.error(str(exc))
    return config


def config_record(config, args) -> dict:
    """The study's identity (what --resume compares); JSON-normalized."""
    from hnppo_jax.study import study_record

    return study_record(config, args.tasks, args.seeds, args.per_task_eval, method=args.method, preset=args.preset)


# --------------------------------------------------------------------------------------------- main


def _check_out(out: Path, record: dict, resume: bool, parser) -> None:
    study = out / "study.json"
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out} exists and is not a directory")
    if study.exists():
        try:
            old = json.loads(study.read_text())
        except (OSError, ValueError):
            parser.error(f"--out {out} holds an unreadable study.json; choose another --out")
        from hnppo_jax.study import study_identity

        old, new = study_identity(old), study_identity(record)
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            if "config" in diff and isinstance(old.get("config"), dict) and isinstance(new.get("config"), dict):
                oc, nc = old["config"], new["config"]  # name the config's own fields that differ
                diff = [d for d in diff if d != "config"] + sorted(
                    f"config.{k}" for k in set(oc) | set(nc) if oc.get(k) != nc.get(k))
            hint = ("; a study run before the cpu preset's window-best stall check repeats with --restart-check last"
                    if diff == ["config.restart_check"] else
                    "; a study run before the cpu preset's HN schedule repeats with --no-schedule --critic-start "
                    "previous" if any(d.startswith(("config.restart", "config.end_task", "config.carry",
                                                    "config.updates", "config.hnppo")) for d in diff) else "")
            parser.error(f"--out {out} holds a different study (differs in {', '.join(diff)}); "
                         f"choose another --out{hint}")
        if not resume:
            parser.error(f"--out {out} already holds this study; pass --resume to continue it or choose another --out")
    elif out.is_dir() and any(not p.name.endswith(".tmp") for p in out.iterdir()) and not resume:
        parser.error(f"--out {out} is not empty and holds no study; choose another --out")



def run(config, args, log=print, record: dict | None = None) -> dict:
    """The study that ``args`` names (its --out, --resume, --stop-after-task, --per-task-eval, --devices);
    ``record``: its record (default :func:`config_record`)."""
    from hnppo_jax.layout import SeedLayout
    from hnppo_jax.study import run_study

    return run_study(config, args.tasks, args.seeds, args.out, resume=args.resume,
                     per_task_eval=args.per_task_eval, stop_after_task=args.stop_after_task,
                     record=record or config_record(config, args), label=args.method, log=log,
                     layout=SeedLayout(args.devices))


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.devices < 1:
        parser.error(f"--devices must be >= 1, got {args.devices}")
    from hnppo_jax.layout import SeedLayout, initialize_distributed

    try:
        initialize_distributed()  # before anything starts a JAX backend
    except ValueError as exc:
        parser.error(str(exc))
    config = build_config(args, parser)
    record = config_record(config, args)
    if (args.branch_from is None) != (args.branch_after is None):
        parser.error("--branch-from and --branch-after go together")
    if args.branch_from is not None and args.resume:
        parser.error("--branch-from starts a new study; --resume continues one (a branch resumes with --resume alone)")
    _check_out(args.out, record, args.resume, parser)
    if args.resume and (args.out / "study.json").is_file():  # a resumed branch keeps where it came from
        old = json.loads((args.out / "study.json").read_text())
        if "branched_from" in old:
            record["branched_from"] = old["branched_from"]
    try:  # the library's own layout check, here so that a bad layout is a usage error
        SeedLayout(args.devices).check(len(args.seeds))
    except ValueError as exc:
        parser.error(str(exc))
    if args.branch_from is not None:
        from hnppo_jax.branch import BranchError, branch_study

        try:
            record = branch_study(args.branch_from, args.branch_after, args.out, config, record)
        except BranchError as exc:
            parser.error(str(exc))
        args.resume = True
    import jax

    # The host waits for every chunk anyway: run programs synchronously, one at a time. (The hang once
    # blamed on async dispatch was a batched LAPACK QR deadlocking the 2-thread pool; see
    # hnppo_jax.networks.orthogonal.)
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", str(args.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    log = (lambda *a, **k: None) if args.quiet else functools.partial(print, flush=True)
    from hnppo_jax.study import CheckpointError, StudyWriteError

    try:
        return run(config, args, log, record)
    except CheckpointError as exc:  # nothing was changed in --out: the damaged files are left for a look
        parser.error(f"--resume: {exc}")
    except StudyWriteError as exc:  # a full disk: what finished is on disk, the message says how to go on
        parser.exit(1, f"{parser.prog}: error: {exc}\n")


if __name__ == "__main__":
    main(sys.argv[1:])
