"""Score a trained study's policies again: on its evaluation worlds, more of them, or worlds it never saw.

    python -m experiments.evaluate RUN_DIR [--after-task K] [--tasks 0,1] [--worlds N] [--world-seed S]
                                           [--eval-seed E] [--stochastic] [--out FILE]

Loads ``RUN_DIR/checkpoints/after_task_<K>`` (default: the last finished task) and scores, for every seed of
the study, the policy that the study's accuracy matrix uses for each trained task (HN-PPO: the network the
hypernetwork generates for the task's embedding; plain PPO: the latest network, or with ``--per-task-eval
own`` (the study's or this command's flag) each task's own; ppo-finetune: the current network). ``--worlds`` sets how many held-out worlds (default: the study's own count),
``--world-seed`` draws the whole world pool from another seed (doors and handles the agent never trained
on; default: the study's pool), ``--eval-seed`` the reset noise, ``--stochastic`` acts with draws from the
Gaussian instead of its mean. Prints a table (mean over seeds, and per seed) and one JSON line; ``--out``
also writes the JSON. Besides success it reports the diagnostics of ``hnppo_jax.evaluate.make_evaluate``
(door angle, final distance, lever angle, latch cleared, the late-episode action mean), which say where
a lever door fails.

With the study's own settings the success column equals the study's accuracy matrix row K.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from experiments.cli_types import int_at_least

METRICS = ("success", "door_angle", "distance", "lever_angle", "lever_pressed", "latch_cleared")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--after-task", type=int_at_least("--after-task", 0), default=None,
                   help="task position K of the checkpoint (default: the last finished)")
    p.add_argument("--tasks", default=None, help="task ids to score, among those trained by K (default: all)")
    p.add_argument("--worlds", type=int_at_least("--worlds", 1), default=None, help="evaluation worlds per task")
    p.add_argument("--world-seed", type=int_at_least("--world-seed", 0), default=None,
                   help="seed of the world pool (default: the study's)")
    p.add_argument("--eval-seed", type=int_at_least("--eval-seed", 0), default=None,
                   help="seed of the reset noise (default: the study's)")
    p.add_argument("--per-task-eval", choices=("own", "current"), default=None,
                   help="plain PPO / hnppo-fresh: score each task with its own network, or the latest "
                        "(default: the study's choice)")
    p.add_argument("--stochastic", action="store_true", help="act with Gaussian draws, not the mean")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    return p


def load_study(run_dir: Path, after_task, parser):
    """``(study record, TrainConfig, checkpoint path, task position K)``, or a parser error."""
    from hnppo_jax import study as study_lib

    study_path = run_dir / "study.json"
    if not study_path.is_file():
        parser.error(f"{study_path} not found: RUN_DIR must be a folder that run_cl wrote")
    try:
        study = json.loads(study_path.read_text())
        config = study_lib.config_from_study(study)
    except (OSError, ValueError, TypeError, KeyError) as exc:
        parser.error(f"{study_path} is not a study this version can read ({type(exc).__name__}: {exc})")
    if after_task is None:
        ck = study_lib.last_checkpoint(run_dir)
        if ck is None:
            parser.error(f"{run_dir} has no finished task (no checkpoints/after_task_<i> with its progress file)")
        after_task = int(ck.name.rsplit("_", 1)[1])
    else:
        if after_task >= len(study["tasks"]):
            parser.error(f"--after-task {after_task}: the study has {len(study['tasks'])} task positions")
        ck = run_dir / "checkpoints" / f"after_task_{after_task}"
        if not (ck.is_dir() and study_lib.progress_path(ck).is_file()):
            parser.error(f"{ck} is not a finished checkpoint")
    return study, config, ck, after_task


def study_actor(config, study, progs, agents, actors, k, task, per_task_eval=None):
    """The seeds' actor params that score ``task`` after task position ``k`` (as the study's R row k)."""
    from hnppo_jax import train

    q = study["tasks"].index(task)
    fresh = config.method in train.FRESH_PER_TASK
    if config.scores_by_slot:  # task min(k, q)'s network: generated, or ppo-stored's copy
        return progs["actor"](agents, train.agent_slot(config, min(k, q)))
    if fresh:  # the study's choice: each task's own network, or the latest one on every task
        return actors[q] if (per_task_eval or study.get("per_task_eval")) == "own" else actors[k]
    return progs["actor"](agents, 0)


def load_agents(config, study, ck, parser):
    """``(progs, agents, actors, progress)`` of a finished checkpoint, or a parser error."""
    import jax.numpy as jnp

    from hnppo_jax import study as study_lib

    progs = study_lib.agent_programs(config)
    agents = progs["init"](jnp.asarray(study["seeds"], jnp.uint32))
    try:
        agents, actors, progress = study_lib.load_checkpoint(ck, agents, progs["actor"](agents, 0))
    except Exception as exc:  # orbax / msgpack / json raise many types for a damaged or foreign file
        parser.error(f"{ck} could not be loaded ({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); "
                     "it is damaged or was written by another version")
    return progs, agents, actors, progress


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    study, config, ck, k = load_study(args.run_dir, args.after_task, parser)
    trained = study["tasks"][: k + 1]
    if args.tasks is None:
        tasks = list(trained)
    else:
        try:
            tasks = [int(t) for t in args.tasks.split(",") if t.strip()]
        except ValueError:
            parser.error(f"--tasks must be comma-separated task ids, got {args.tasks!r}")
        if not tasks:
            parser.error("--tasks is empty")
        missing = [t for t in tasks if t not in trained]
        if missing:
            parser.error(f"--tasks {missing} not trained by task position {k} (trained: {trained})")
    env = config.env if args.world_seed is None else dataclasses.replace(config.env, world_seed=args.world_seed)
    n_worlds = args.worlds or config.eval_worlds
    eval_seed = config.eval_seed if args.eval_seed is None else args.eval_seed
    if args.out is not None and args.out.exists() and args.out.is_dir():
        parser.error(f"--out {args.out} is a directory; give a file name")

    import jax
    import numpy as np

    from hnppo_jax import study as study_lib

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    progs, agents, actors, progress = load_agents(config, study, ck, parser)
    # The study's own (cached) program when nothing but the worlds changed.
    evaluate = (study_lib.eval_program(env, n_worlds, eval_seed, True) if args.stochastic
                else study_lib.eval_program(env, n_worlds, eval_seed))
    rows = {}
    for t in tasks:
        actor = study_actor(config, study, progs, agents, actors, k, t, args.per_task_eval)
        ev = jax.device_get(evaluate(actor, t))
        rows[str(t)] = {m: np.asarray(ev[m], np.float64).tolist() for m in METRICS + ("action_mean",)}
    result = {"run_dir": str(args.run_dir), "method": study["method"], "after_task": k, "seeds": study["seeds"],
              "per_task_eval": args.per_task_eval or study.get("per_task_eval"),
              "worlds": n_worlds, "world_seed": env.world_seed, "eval_seed": eval_seed,
              "stochastic": args.stochastic, "tasks": rows,
              "study_row": [[float(x) for x in [row[trained.index(t)] for t in tasks]]
                            for row in progress["rows"][k]]}
    from door_mjx.tasks import TASKS

    print(f"{study['method']} after task position {k} ({args.run_dir}), {n_worlds} worlds, world seed "
          f"{env.world_seed}, {'stochastic' if args.stochastic else 'deterministic'}; mean over seeds "
          f"{study['seeds']} [per seed]")
    print(f"{'task':<22}" + "".join(f"{m:>15}" for m in METRICS))
    for t in tasks:
        r = rows[str(t)]
        print(f"{str(t) + ' ' + TASKS[t].name:<22}" + "".join(f"{np.mean(r[m]):>15.3f}" for m in METRICS))
        print(f"{'':<22}" + "".join(f"{'[' + ' '.join(f'{x:.2f}' for x in r[m]) + ']':>15}" for m in METRICS))
        print(f"{'':<22}action mean, 2nd half (x y z rz ry rx) per seed: "
              + "  ".join("[" + " ".join(f"{x:+.2f}" for x in a) + "]" for a in r["action_mean"]))
    line = json.dumps(result)
    print(line)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(line + "\n")
        tmp.replace(args.out)
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
