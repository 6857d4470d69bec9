"""Continual-learning study: train a method through a task sequence, evaluate, write results.

    python -m experiments.run_cl --method hnppo --tasks 0-5 --seeds 1,27182,31415 --preset cpu --out runs/NAME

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
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from experiments.presets import PRESETS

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.run_cl", description=__doc__.split("\n")[0])
    p.add_argument("--method", required=True, help=f"one of {', '.join(METHOD_CHOICES)}")
    p.add_argument("--tasks", type=parse_tasks, default=parse_tasks("0-5"), help="'0-5' or '0,2,3'")
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("1"), help="e.g. 1,27182,31415")
    p.add_argument("--preset", default="cpu", help=f"one of {', '.join(PRESETS)} (default cpu)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--resume", action="store_true", help="continue an interrupted study in --out")
    g = p.add_argument_group("overrides (default: the preset's / the method's)")
    for flag, typ in [("--num-envs", int), ("--rollout-steps", int), ("--updates-per-task", int),
                      ("--steps-per-task", int), ("--epochs", int), ("--minibatches", int),
                      ("--eval-every", int), ("--eval-worlds", int), ("--episode-length", int),
                      ("--beta", float), ("--lr", float), ("--max-grad-norm", float), ("--clip", float),
                      ("--ent-coef", float), ("--vf-coef", float), ("--adam-eps", float), ("--gamma", float),
                      ("--gae-lambda", float), ("--reward-clip", float), ("--embedding-dim", int),
                      ("--critic-lr", float), ("--head-lr", float), ("--head-bias-lr", float),
                      ("--hidden-lr", float), ("--embedding-lr", float), ("--mean-bound-coef", float),
                      ("--eval-seed", int), ("--world-seed", int)]:
        g.add_argument(flag, type=typ, default=None)
    g.add_argument("--hnet-init", choices=("torch", "bias", "hyperfan"), default=None,
                   help="HN-PPO's hypernetwork init: torch (the reference), bias (head emits PPO's init), hyperfan")
    g.add_argument("--update-rule", choices=("paper", "output"), default=None,
                   help="HN-PPO's step: paper (Adam on every hypernetwork weight + lookahead regularizer) or "
                        "output (PPO's Adam on the generated network, solved into the head with earlier "
                        "tasks held; hnppo_jax/head_step.py)")
    g.add_argument("--value-loss", choices=("max", "clipped_mse"), default=None,
                   help="value loss: max (PPO's) or clipped_mse (the HN-PPO reference's)")
    g.add_argument("--task-start", choices=("drawn", "previous"), default=None,
                   help="HN-PPO: a new task's generated network starts where its drawn embedding maps (drawn, "
                        "the reference) or at the previous task's network (previous; head solve, earlier tasks held)")
    g.add_argument("--adam-flavor", choices=("torch", "optax"), default=None,
                   help="HN-PPO's Adam: torch (the reference, eps before bias correction) or optax")
    p.add_argument("--backend", choices=("auto", "mjx", "mujoco"), default="auto",
                   help="physics: MJX-JAX, or MuJoCo C inside the compiled program; auto = mujoco on CPU, mjx on GPU")
    p.add_argument("--threads", type=int, default=0, help="MuJoCo C threads (0: all cores)")
    p.add_argument("--per-task-eval", choices=("own", "current"), default="current",
                   help="ppo/hnppo-fresh: evaluate earlier tasks with the current agent (default) or their own")
    p.add_argument("--compile-cache", default=os.environ.get("HNPPO_JAX_CACHE"),
                   help="JAX persistent compilation cache dir (default $HNPPO_JAX_CACHE; none if unset)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--stop-after-task", type=int, default=None, help=argparse.SUPPRESS)  # tests: interrupt
    return p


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
    for name in ("num_envs", "rollout_steps", "updates_per_task", "steps_per_task", "epochs", "minibatches",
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
    ups = pre.updates_per_task
    if args.updates_per_task is not None:
        ups = (args.updates_per_task,) * len(ups)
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
            embedding_dim=pick(args.embedding_dim, hn_default.embedding_dim), loss=hn_loss)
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
        hn_only = (beta, args.embedding_dim, args.adam_flavor, args.critic_lr, args.head_lr, args.hnet_init,
                   args.update_rule, args.head_bias_lr, args.hidden_lr, args.embedding_lr, args.task_start)
        if method not in HN_METHODS and any(v is not None for v in hn_only):
            parser.error(f"--beta/--embedding-dim/--adam-flavor/--critic-lr/--head-lr/--hnet-init/--update-rule "
                         f"apply to the hnppo methods, not {method}")
        config = TrainConfig(
            method=method, env=env, hnppo=hn, ppo=ppo, num_envs=num_envs, rollout_steps=rollout,
            updates_per_task=ups, epochs=pick(args.epochs, pre.epochs),
            minibatches=pick(args.minibatches, pre.minibatches), eval_every=eval_every,
            eval_worlds=pick(args.eval_worlds, pre.eval_worlds), gamma=pick(args.gamma, 0.99),
            gae_lambda=pick(args.gae_lambda, 0.95), reward_clip=pick(args.reward_clip, 10.0),
            eval_seed=pick(args.eval_seed, 0))
    except ValueError as exc:
        parser.error(str(exc))
    return config


def config_record(config, args) -> dict:
    """The study's identity (what --resume compares); JSON-normalized."""
    rec = {"config": dataclasses.asdict(config), "method": args.method, "tasks": list(args.tasks),
           "seeds": list(args.seeds), "preset": args.preset, "per_task_eval": args.per_task_eval}
    return json.loads(json.dumps(rec))


def study_identity(record: dict) -> dict:
    """The part of a study record that decides its numbers.

    The config is rebuilt through the current dataclasses, so a field added after the study was recorded
    takes its default (the rule for new fields: their default is the old behaviour, e.g.
    ``PPOLossConfig.mean_bound_coef = 0``). A plain-PPO method never reads the ``hnppo`` section, so a
    change of HN-PPO's defaults must not orphan a PPO study's checkpoints."""
    from hnppo_jax.train import HN_METHODS

    if not isinstance(record.get("config"), dict):
        return record
    try:
        config = json.loads(json.dumps(dataclasses.asdict(config_from_study(record))))
    except (TypeError, ValueError, KeyError):  # not a config this version can build: compare as written
        config = record["config"]
    if record.get("method") not in HN_METHODS:
        config = {k: v for k, v in config.items() if k != "hnppo"}
    return {**record, "config": config}


def config_from_study(study: dict):
    """The TrainConfig recorded in a study.json (dataclasses rebuilt from their asdict form)."""
    from door_mjx.env import EnvConfig
    from hnppo_jax.hnppo import HNPPOConfig
    from hnppo_jax.ppo_agent import PPOAgentConfig
    from hnppo_jax.train import TrainConfig

    cfg = dict(study["config"])

    def rebuild(cls, d):
        d = dict(d)
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            v = d[f.name]
            if dataclasses.is_dataclass(f.default) and isinstance(v, dict):
                d[f.name] = rebuild(type(f.default), v)
            elif isinstance(v, list):
                d[f.name] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        return cls(**d)

    return TrainConfig(method=cfg["method"], env=rebuild(EnvConfig, cfg["env"]),
                       hnppo=rebuild(HNPPOConfig, cfg["hnppo"]), ppo=rebuild(PPOAgentConfig, cfg["ppo"]),
                       **{k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.items()
                          if k not in ("method", "env", "hnppo", "ppo")})

# --------------------------------------------------------------------------------------------- programs


@functools.lru_cache(maxsize=None)
def get_env(env_config):
    from door_mjx.env import DoorEnv

    return DoorEnv(env_config)


@functools.lru_cache(maxsize=None)
def chunk_program(program_key):
    import jax

    from hnppo_jax.train import make_train_chunk

    return jax.jit(jax.vmap(make_train_chunk(program_key, get_env(program_key.env)), in_axes=(0, None, None)))


@functools.lru_cache(maxsize=None)
def reset_program(env_config, num_envs):
    import jax

    from hnppo_jax.train import TrainConfig, make_reset_envs

    cfg = TrainConfig(method="ppo", env=env_config, num_envs=num_envs, rollout_steps=1, minibatches=1,
                      updates_per_task=1, eval_every=1)
    return jax.jit(jax.vmap(make_reset_envs(cfg, get_env(env_config)), in_axes=(0, None)))


@functools.lru_cache(maxsize=None)
def eval_program(env_config, n_worlds, eval_seed, stochastic=False):
    import jax

    from hnppo_jax.evaluate import make_evaluate

    return jax.jit(jax.vmap(make_evaluate(env_config, n_worlds, eval_seed, get_env(env_config), stochastic=stochastic),
                            in_axes=(0, None)))


@functools.lru_cache(maxsize=None)
def agent_programs(config):
    """Small agent-only programs (no env): init, task start, per-slot actor."""
    import jax

    from hnppo_jax import train

    agent = train.make_agent(config)
    init = jax.jit(jax.vmap(lambda seed: agent.init(train.init_key(train.seed_key(seed)))))
    keys = jax.jit(jax.vmap(lambda seed, task: train.split_task_key(train.task_key(train.seed_key(seed), task)),
                            in_axes=(0, None)))
    begin = jax.jit(jax.vmap(agent.begin, in_axes=(0, None, 0)))
    actor = jax.jit(jax.vmap(lambda s, slot: agent.params(s, slot)[0], in_axes=(0, None)))
    return {"init": init, "keys": keys, "begin": begin, "actor": actor}


# --------------------------------------------------------------------------------------------- checkpoints


def _save_checkpoint(path: Path, agents, actors: dict, progress: dict) -> None:
    """An orbax checkpoint of the agent states and per-task actors (`path/`), then the host-side progress
    (`path.progress.json`, written atomically last: a checkpoint counts only once both exist)."""
    import jax
    import orbax.checkpoint as ocp
    from flax import serialization

    tree = {"agents": serialization.to_state_dict(jax.device_get(agents)),
            "actors": {str(k): serialization.to_state_dict(jax.device_get(v)) for k, v in actors.items()}}
    ocp.PyTreeCheckpointer().save(path.absolute(), tree, force=True)
    tmp = path.with_suffix(".progress.tmp")
    tmp.write_text(json.dumps(progress))
    os.replace(tmp, _progress_path(path))


def _progress_path(path: Path) -> Path:
    return path.with_suffix(".progress.json")


def _load_checkpoint(path: Path, agents_template, actor_template):
    import jax
    import jax.numpy as jnp
    import orbax.checkpoint as ocp
    from flax import serialization

    tree = ocp.PyTreeCheckpointer().restore(path.absolute())
    to_jnp = lambda t: jax.tree_util.tree_map(jnp.asarray, t)  # noqa: E731
    agents = serialization.from_state_dict(agents_template, tree["agents"])
    actors = {int(k): to_jnp(serialization.from_state_dict(actor_template, v)) for k, v in tree["actors"].items()}
    return to_jnp(agents), actors, json.loads(_progress_path(path).read_text())


def _last_checkpoint(out: Path):
    folder = out / "checkpoints"
    done = [p for p in folder.glob("after_task_*") if p.is_dir() and _progress_path(p).is_file()] \
        if folder.is_dir() else []
    done.sort(key=lambda p: int(p.name.rsplit("_", 1)[1]))
    return done[-1] if done else None


# --------------------------------------------------------------------------------------------- outputs


def _fmt_time(s: float) -> str:
    s = int(max(s, 0))
    return f"{s // 3600}h{(s % 3600) // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _write_outputs(out: Path, record: dict, config, args, progress: dict) -> dict:
    from hnppo_jax.metrics import aggregate_metrics, cl_metrics

    tasks, seeds = list(args.tasks), list(args.seeds)
    R = np.asarray(progress["rows"], np.float64).transpose(1, 0, 2)  # [seeds, N, N]
    D = np.asarray(progress["door_rows"], np.float64).transpose(1, 0, 2)
    per_seed = [cl_metrics(R[s]) for s in range(len(seeds))]
    agg = aggregate_metrics(per_seed)
    results = {
        **record,
        "accuracy_matrix": R.tolist(),
        "door_angle_matrix": D.tolist(),
        "distance_matrix": np.asarray(progress["dist_rows"], np.float64).transpose(1, 0, 2).tolist(),
        "metrics": agg,
        "after_training_success": [[float(R[s, i, i]) for i in range(len(tasks))] for s in range(len(seeds))],
        "curves": progress["curves"],
        "env_steps": progress["env_steps"],
        "env_steps_per_task": [config.updates_per_task[t] * config.batch_size for t in tasks],
        "nonfinite_updates": progress["nonfinite_updates"],
        "nonfinite_resets": progress["nonfinite_resets"],
        "wall_time_s": progress["wall_time_s"],
    }
    (out / "results.json").write_text(json.dumps(results, indent=1))
    with open(out / "curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "seed", "task_position", "task", "env_steps_task", "env_steps_total",
                    "success", "door_angle", "distance", "train_success", "reward"])
        offset = 0
        for c in progress["curves"]:
            for s, seed in enumerate(seeds):
                for k, steps in enumerate(c["env_steps"]):
                    w.writerow([args.method, seed, c["position"], c["task"], steps, offset + steps,
                                c["success"][s][k], c["door_angle"][s][k], c["distance"][s][k], c["train_success"][s][k],
                                c["reward"][s][k]])
            offset += c["env_steps"][-1]
    _plots(out, args, progress, R)
    return results


def _plots(out: Path, args, progress, R) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    offset = 0
    for c in progress["curves"]:
        x = offset + np.asarray(c["env_steps"])
        y = np.asarray(c["success"])  # [seeds, points]
        for s in range(y.shape[0]):
            ax.plot(x, y[s], color=f"C{c['position'] % 10}", alpha=0.35, lw=1)
        ax.plot(x, y.mean(0), color=f"C{c['position'] % 10}", lw=2, label=f"task {c['task']}")
        offset = x[-1]
        ax.axvline(offset, color="k", lw=0.5, alpha=0.3)
    ax.set_xlabel("policy steps"); ax.set_ylabel("eval success rate"); ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{args.method}: learning curves (seeds {','.join(map(str, args.seeds))})")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout(); fig.savefig(out / "curves.png", dpi=110); plt.close(fig)

    M = R.mean(0)
    fig, ax = plt.subplots(figsize=(4, 3.5))
    im = ax.imshow(M, vmin=0, vmax=1, cmap="viridis")
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            ax.text(j, i, f"{M[i, j]:.2f}", ha="center", va="center", fontsize=7,
                    color="w" if M[i, j] < 0.5 else "k")
    ticks = [str(t) for t in args.tasks]
    ax.set_xticks(range(len(ticks)), ticks); ax.set_yticks(range(len(ticks)), ticks)
    ax.set_xlabel("evaluated task j"); ax.set_ylabel("after training task i")
    ax.set_title(f"{args.method}: mean R")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout(); fig.savefig(out / "accuracy_matrix.png", dpi=110); plt.close(fig)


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
        old, new = study_identity(old), study_identity(record)
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            parser.error(f"--out {out} holds a different study (differs in {', '.join(diff)}); "
                         "choose another --out")
        if not resume:
            parser.error(f"--out {out} already holds this study; pass --resume to continue it or choose another --out")
    elif out.is_dir() and any(out.iterdir()) and not resume:
        parser.error(f"--out {out} is not empty and holds no study; choose another --out")


def begin_task(config, progs, reset_envs, seeds_arr, agents, pos, task):
    """The seeds' ``(TaskCarry, slot)`` at the start of the task at position ``pos``: the agents' task start,
    fresh envs of ``task`` and fresh reward normalizers (``progs``: :func:`agent_programs`; ``reset_envs``:
    :func:`reset_program`)."""
    import jax

    from hnppo_jax import train

    slot = train.agent_slot(config, pos)
    k_agent, k_env, k_carry = progs["keys"](seeds_arr, task)
    carry = train.TaskCarry(agent=progs["begin"](agents, slot, k_agent), env_state=reset_envs(k_env, task),
                            reward_norm=jax.vmap(lambda _: train.reward_normalizer_init(config.num_envs))(seeds_arr),
                            key=k_carry)
    return carry, slot


def run(config, args, log=print) -> dict:
    import jax
    import jax.numpy as jnp

    from door_mjx.tasks import TASKS
    from hnppo_jax import train

    out: Path = args.out
    record = config_record(config, args)
    tasks, seeds = tuple(args.tasks), tuple(args.seeds)
    n_seeds = len(seeds)
    seeds_arr = jnp.asarray(seeds, jnp.uint32)
    progs = agent_programs(config)
    chunk = chunk_program(config.program_key())
    reset_envs = reset_program(config.env, config.num_envs)
    evaluate = eval_program(config.env, config.eval_worlds, config.eval_seed)

    agents = progs["init"](seeds_arr)
    actors: dict[int, object] = {}
    progress = {"rows": [], "door_rows": [], "dist_rows": [], "curves": [], "env_steps": 0, "nonfinite_updates": [],
                "nonfinite_resets": [], "wall_time_s": 0.0, "done_tasks": 0}
    ck = _last_checkpoint(out) if args.resume else None
    if ck is not None:
        actor_template = progs["actor"](agents, 0)
        agents, actors, progress = _load_checkpoint(ck, agents, actor_template)
        log(f"[{args.method}] resuming {out} after task position {progress['done_tasks'] - 1}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    (out / "study.json").write_text(json.dumps(record, indent=1))

    t_start = time.time() - progress["wall_time_s"]
    total_steps = sum(config.updates_per_task[t] * config.batch_size for t in tasks)
    fresh = config.method in train.FRESH_PER_TASK
    rate = None
    for pos in range(progress["done_tasks"], len(tasks)):
        task = tasks[pos]
        carry, slot = begin_task(config, progs, reset_envs, seeds_arr, agents, pos, task)
        curve = {"position": pos, "task": task, "env_steps": [], "success": [[] for _ in seeds],
                 "door_angle": [[] for _ in seeds], "distance": [[] for _ in seeds], "train_success": [[] for _ in seeds],
                 "reward": [[] for _ in seeds]}
        nf_updates = np.zeros(n_seeds, np.int64)
        nf_resets = np.zeros(n_seeds, np.float64)
        steps_task = 0
        n_chunks = config.chunks(task)
        for c in range(n_chunks):
            t0 = time.time()
            carry, m = chunk(carry, slot, task)
            actor = progs["actor"](carry.agent, slot)
            ev = jax.device_get(evaluate(actor, task))
            m = jax.device_get(m)
            dt = time.time() - t0
            steps_task += config.eval_every * config.batch_size
            progress["env_steps"] += config.eval_every * config.batch_size
            nf_updates += np.asarray(m["nonfinite_updates"]).sum(1)
            nf_resets += np.asarray(m["nonfinite_resets"]).sum(1) + np.asarray(ev["nonfinite_resets"])
            curve["env_steps"].append(steps_task)
            for s in range(n_seeds):
                curve["success"][s].append(float(ev["success"][s]))
                curve["door_angle"][s].append(float(ev["door_angle"][s]))
                curve["distance"][s].append(float(ev["distance"][s]))
                curve["train_success"][s].append(float(np.mean(m["train_success"][s])))
                curve["reward"][s].append(float(np.mean(m["reward"][s])))
            if c > 0 or pos > progress["done_tasks"] or rate is not None:
                step_rate = n_seeds * config.eval_every * config.batch_size / dt
                rate = step_rate if rate is None else 0.7 * rate + 0.3 * step_rate
            eta = "?" if rate is None else _fmt_time((total_steps - progress["env_steps"]) * n_seeds / rate)
            log(f"[{args.method}] task {task} ({TASKS[task].name}) {pos + 1}/{len(tasks)} chunk {c + 1}/{n_chunks} "
                f"steps {progress['env_steps']}/{total_steps} per seed | {n_seeds * config.eval_every * config.batch_size / dt:.0f} "
                f"steps/s | eval success {np.round(ev['success'], 3).tolist()} train {np.round(np.mean(m['train_success'], 1), 3).tolist()} "
                f"| nonfinite {nf_updates.tolist()} | elapsed {_fmt_time(time.time() - t_start)} eta {eta}")
        agents = carry.agent
        if fresh:
            actors[pos] = progs["actor"](agents, slot)
        # Row pos of R.
        row = np.zeros((n_seeds, len(tasks)))
        door_row = np.zeros((n_seeds, len(tasks)))
        dist_row = np.zeros((n_seeds, len(tasks)))
        for q, tq in enumerate(tasks):
            if q == pos:  # the same program on the same params as the last curve point
                row[:, q] = [curve["success"][s][-1] for s in range(n_seeds)]
                door_row[:, q] = [curve["door_angle"][s][-1] for s in range(n_seeds)]
                dist_row[:, q] = [curve["distance"][s][-1] for s in range(n_seeds)]
                continue
            if config.is_hn and not fresh:
                actor = progs["actor"](agents, train.agent_slot(config, min(pos, q)))
            elif fresh and args.per_task_eval == "own" and q < pos:
                actor = actors[q]
            else:
                actor = actors[pos] if fresh else progs["actor"](agents, slot)
            ev = jax.device_get(evaluate(actor, tq))
            row[:, q] = ev["success"]
            door_row[:, q] = ev["door_angle"]
            dist_row[:, q] = ev["distance"]
            nf_resets += np.asarray(ev["nonfinite_resets"])
        progress["rows"].append(row.tolist())
        progress["door_rows"].append(door_row.tolist())
        progress["dist_rows"].append(dist_row.tolist())
        progress["curves"].append(curve)
        progress["nonfinite_updates"].append(nf_updates.tolist())
        progress["nonfinite_resets"].append(nf_resets.tolist())
        progress["done_tasks"] = pos + 1
        progress["wall_time_s"] = time.time() - t_start
        _save_checkpoint(out / "checkpoints" / f"after_task_{pos}", agents, actors, progress)
        log(f"[{args.method}] task {task} done: R row {np.round(row, 3).tolist()} ({_fmt_time(progress['wall_time_s'])})")
        if args.stop_after_task is not None and pos >= args.stop_after_task:
            log(f"[{args.method}] stopping after task position {pos} (--stop-after-task)")
            return {"stopped": True, "progress": progress}
    # transpose for _write_outputs: progress rows are [N][seeds][N]
    results = _write_outputs(out, record, config, args, progress)
    log(f"[{args.method}] done: A {results['metrics']['mean']['accuracy']:.3f} "
        f"REM {results['metrics']['mean']['remembering']:.3f} in {_fmt_time(results['wall_time_s'])}; {out}/results.json")
    return results


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    config = build_config(args, parser)
    record = config_record(config, args)
    _check_out(args.out, record, args.resume, parser)
    import jax

    # The host waits for every chunk anyway: run programs synchronously, one at a time. (The hang once
    # blamed on async dispatch was a batched LAPACK QR deadlocking the 2-thread pool; see
    # hnppo_jax.networks.orthogonal.)
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", str(args.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    log = (lambda *a, **k: None) if args.quiet else functools.partial(print, flush=True)
    return run(config, args, log)


if __name__ == "__main__":
    main(sys.argv[1:])
