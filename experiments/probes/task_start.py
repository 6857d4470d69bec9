"""Train a study's next task from one of its checkpoints with a chosen HN-PPO task start, and print the curve.

    python -m experiments.probes.task_start RUN_DIR --after-task 1 --task-start previous [--chunks 4]
                                           [--mean-bound-coef C] [--noise-correlation RHO] [--ent-coef C]
                                           [--attempts 0,1,2] [--task T] [--out F]

Loads ``RUN_DIR/checkpoints/after_task_<K>`` (every seed of the study), starts the task at position K + 1
with ``--task-start`` (``drawn``: the study's own start; ``previous``: the previous task's generated network;
``previous-output-reset``: that network with the actor's output layer at PPO's init;
``hnppo.HNPPOConfig.task_start``) and trains ``--chunks`` evaluation periods with the study's settings,
printing each period's held-out success per seed and, at the end, the earlier tasks' success (held or not).
``--attempts``: the task's keys (0: the study's own; K > 0: those of stall restart K,
the protocol's ``restart_every``), each attempt trained from the same checkpoint and start, so one probe tells
whether another draw of the rollouts' noise, not another start, finds what the first draw missed.
``--task T``: train task T at position K + 1 instead of the study's next task (with the ``previous`` start,
T from task K's network: e.g. a lever door from an earlier pull door than the study's previous one).
A probe for one hypothesis at a time, not a study: nothing is written into RUN_DIR; ``--out`` writes the JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path


def main(argv=None):
    from hnppo_jax.hnppo import TASK_STARTS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--after-task", type=int, required=True, help="the checkpoint's task position K")
    p.add_argument("--task-start", choices=TASK_STARTS,
                   required=True)
    p.add_argument("--chunks", type=int, default=4)
    p.add_argument("--mean-bound-coef", type=float, default=None,
                   help="replace the study's PPOLossConfig.mean_bound_coef for the probed task")
    p.add_argument("--noise-correlation", type=float, default=None,
                   help="replace the study's TrainConfig.noise_correlation (AR(1) exploration noise) for the probed task")
    p.add_argument("--ent-coef", type=float, default=None,
                   help="replace the study's PPOLossConfig.ent_coef (entropy bonus) for the probed task")
    p.add_argument("--attempts", default="0",
                   help="comma-separated key attempts: 0 the study's task keys, K > 0 stall restart K's (default 0)")
    p.add_argument("--start-keep", type=float, default=None,
                   help="replace the study's HNPPOConfig.start_keep (the previous-shrink-perturb start)")
    p.add_argument("--task", type=int, default=None,
                   help="the task id to train at position K + 1 (default: the study's next task)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    from door_mjx.tasks import NUM_TASKS

    if args.task is not None and not 0 <= args.task < NUM_TASKS:
        p.error(f"--task must be a task id in [0, {NUM_TASKS}), got {args.task}")
    try:
        attempts = [int(a) for a in args.attempts.split(",")]
    except ValueError:
        attempts = None
    if not attempts or any(a < 0 for a in attempts) or len(set(attempts)) != len(attempts):
        p.error(f"--attempts must be distinct integers >= 0 separated by commas, got {args.attempts!r}")
    if args.mean_bound_coef is not None and not args.mean_bound_coef >= 0:
        p.error(f"--mean-bound-coef must be >= 0, got {args.mean_bound_coef}")
    study_path = args.run_dir / "study.json"
    if not study_path.is_file():
        p.error(f"{study_path} not found")
    study = json.loads(study_path.read_text())
    ck = args.run_dir / "checkpoints" / f"after_task_{args.after_task}"
    if not (ck.is_dir() and ck.with_suffix(".progress.json").is_file()):
        p.error(f"{ck} is not a finished checkpoint")
    if study["method"] not in ("hnppo", "hnppo-fc"):
        p.error(f"the study's method is {study['method']}; this probe is for hnppo / hnppo-fc")
    tasks = study["tasks"]
    pos = args.after_task + 1
    if pos >= len(tasks):
        p.error(f"the study has no task after position {args.after_task}")
    if args.chunks < 1:
        p.error(f"--chunks must be >= 1, got {args.chunks}")
    task = tasks[pos] if args.task is None else args.task
    if task in tasks[:pos]:
        p.error(f"task {task} was trained before position {pos}; a probe trains a new task")

    import jax
    import jax.numpy as jnp
    import numpy as np

    from hnppo_jax import study as study_lib
    from hnppo_jax.hnppo import GATED_STARTS

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    # The study's own config, rebuilt from its recorded fields, with the task start replaced; without its
    # schedule (a probe restarts nothing, and a restart's checks are of the study's own task start).
    config = study_lib.config_from_study(study).without_schedule()
    study_config = config
    try:
        hn = dataclasses.replace(config.hnppo, task_start=args.task_start, start_keep=(
            config.hnppo.start_keep if args.start_keep is None else args.start_keep))
    except ValueError as exc:
        p.error(str(exc))
    loss_overrides = {k: v for k, v in (("mean_bound_coef", args.mean_bound_coef), ("ent_coef", args.ent_coef))
                      if v is not None}
    if loss_overrides:
        try:
            hn = dataclasses.replace(hn, loss=dataclasses.replace(hn.loss, **loss_overrides))
        except ValueError as exc:
            p.error(str(exc))
    try:
        config = dataclasses.replace(config, hnppo=hn, noise_correlation=(
            config.noise_correlation if args.noise_correlation is None else args.noise_correlation))
    except ValueError as exc:
        p.error(str(exc))
    seeds_arr = jnp.asarray(study["seeds"], jnp.uint32)
    progs = study_lib.agent_programs(config)
    chunk = study_lib.chunk_program(config.program_key())
    reset_envs = study_lib.reset_program(config.env, config.num_envs)
    evaluate = study_lib.eval_program(config.env, config.eval_worlds, config.eval_seed)
    # Restore into the study's own state structure; only the gated starts carry start_transfer.
    gated, was_gated = (c.hnppo.task_start in GATED_STARTS for c in (config, study_config))
    own = progs if gated == was_gated else study_lib.agent_programs(study_config)
    agents = own["init"](seeds_arr)
    agents, _, _ = study_lib.load_checkpoint(ck, agents, own["actor"](agents, 0))
    if gated != was_gated:
        agents = agents.replace(start_transfer=jnp.full((len(seeds_arr),), -1.0, jnp.float32) if gated else None)
    runs = []
    for attempt in attempts:
        carry, slot = study_lib.begin_task(config, progs, reset_envs, seeds_arr, agents, pos, task, attempt=attempt)
        curve = []
        start_eval = jax.device_get(evaluate(progs["actor"](carry.agent, slot), task))["success"]
        print(f"task {task} attempt {attempt} start ({args.task_start}): success {np.round(start_eval, 3).tolist()}",
              flush=True)
        for c in range(args.chunks):
            carry, m = chunk(carry, slot, task)
            ev = jax.device_get(evaluate(progs["actor"](carry.agent, slot), task))
            steps = (c + 1) * config.eval_every * config.batch_size
            curve.append({"env_steps": steps, "success": np.asarray(ev["success"]).tolist(),
                          "train_success": np.asarray(jax.device_get(m["train_success"])).mean(1).tolist(),
                          "reward": np.asarray(jax.device_get(m["reward"])).mean(1).tolist()})
            print(f"task {task} attempt {attempt} {steps} steps: success {np.round(ev['success'], 3).tolist()} "
                  f"train {np.round(curve[-1]['train_success'], 3).tolist()}", flush=True)
        held = {}
        for q in range(pos):
            ev = jax.device_get(evaluate(progs["actor"](carry.agent, q), tasks[q]))
            held[str(tasks[q])] = np.asarray(ev["success"]).tolist()
        print(f"attempt {attempt}: earlier tasks after the probe: {json.dumps(held)}")
        runs.append({"attempt": attempt, "start_success": np.asarray(start_eval).tolist(), "curve": curve,
                     "earlier_tasks_success": held})
    out = {"run_dir": str(args.run_dir), "after_task": args.after_task, "task": task, "task_start": args.task_start,
           "mean_bound_coef": config.hnppo.loss.mean_bound_coef, "noise_correlation": config.noise_correlation,
           "ent_coef": config.hnppo.loss.ent_coef, "start_keep": config.hnppo.start_keep,
           "seeds": study["seeds"], **runs[0]}
    if len(runs) > 1:  # the first attempt's fields stay at the top, as one-attempt probes wrote them
        out["attempts"] = runs
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
