"""The mean action each network of an HN study begins the next task with, at that task's reset observations.

    python -m experiments.probes.start_action RUN_DIR --after 3 [--attempts 0,1,2]

Loads ``RUN_DIR/checkpoints/after_task_<K>`` (every seed), starts the task at position K + 1 as the study
would (attempt 0: its own keys; A > 0: stall restart A's), and prints, per seed, the mean action of the new
task's network and of every kept network over the fresh training envs' first observations, with PPO's
initial actor for comparison. The action box is [-1, 1] per actuator (door_mjx.scene): a mean far outside it
is a policy whose clipped action does not vary. A probe for one hypothesis (docs/DECISIONS.md, H15); it
writes nothing.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def read(run: Path, after: int, attempts: list[int]) -> dict:
    """``{"task": T, "attempts": [{"attempt": a, "new": [[mean per actuator] per seed], "kept": {q: ...},
    "new_size": [mean |mean| per seed], "new_log_std": [...]}], "ppo_init_size": float}``."""
    import jax
    import numpy as np

    from hnppo_jax import study as study_lib
    from hnppo_jax.networks import actor_apply, init_actor

    study = json.loads((run / "study.json").read_text())
    if study["method"] not in ("hnppo", "hnppo-fc"):
        raise SystemExit(f"{run}: a {study['method']} study; the probe reads an HN study's networks")
    ck = run / "checkpoints" / f"after_task_{after}"
    if not (ck.is_dir() and ck.with_suffix(".progress.json").is_file()):
        raise SystemExit(f"{ck} is not a finished checkpoint")
    pos = after + 1
    if pos >= len(study["tasks"]):
        raise SystemExit(f"{run}: no task after position {after}")
    config = study_lib.config_from_study(study).without_schedule()
    seeds = jax.numpy.asarray(study["seeds"], jax.numpy.uint32)
    progs = study_lib.agent_programs(config)
    reset_envs = study_lib.reset_program(config.env, config.num_envs)
    agents = progs["init"](seeds)
    agents, _, _ = study_lib.load_checkpoint(ck, agents, progs["actor"](agents, 0))
    task = study["tasks"][pos]
    mean_of = lambda actor, obs: np.asarray(jax.vmap(actor_apply)(actor, obs)[0])  # [seeds, envs, act]
    out = []
    for attempt in attempts:
        carry, slot = study_lib.begin_task(config, progs, reset_envs, seeds, agents, pos, task, attempt=attempt)
        obs = carry.env_state.obs
        new_actor = progs["actor"](carry.agent, slot)
        new = mean_of(new_actor, obs)
        kept = {q: mean_of(progs["actor"](carry.agent, q), obs).mean(1).round(3).tolist() for q in range(pos)}
        out.append({"attempt": attempt, "new": new.mean(1).round(3).tolist(), "kept": kept,
                    "new_size": np.abs(new).mean((1, 2)).round(3).tolist(),
                    "new_log_std": np.asarray(new_actor["log_std"]).reshape(len(seeds), -1).mean(-1).round(3).tolist()})
    ppo = actor_apply(init_actor(jax.random.PRNGKey(0), config.hnppo.network), obs[0])[0]
    return {"task": task, "after": after, "seeds": study["seeds"], "attempts": out,
            "ppo_init_size": round(float(np.abs(np.asarray(ppo)).mean()), 4)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="an HN study folder with checkpoints (run_cl --out)")
    p.add_argument("--after", type=int, required=True, help="the checkpoint after this task position")
    p.add_argument("--attempts", default="0", help="comma-separated attempts (0: the task's own keys)")
    args = p.parse_args(argv)
    try:
        attempts = [int(a) for a in args.attempts.split(",")]
    except ValueError:
        attempts = []
    if not attempts or any(a < 0 for a in attempts):
        p.error(f"--attempts must be integers >= 0 separated by commas, got {args.attempts!r}")
    if not (args.run / "study.json").is_file():
        p.error(f"{args.run / 'study.json'} not found")
    got = read(args.run, args.after, attempts)
    print(f"{args.run}: mean action at task {got['task']}'s reset observations, after position {got['after']} "
          f"(PPO's initial actor: |mean| {got['ppo_init_size']})")
    for a in got["attempts"]:
        for i, seed in enumerate(got["seeds"]):
            kept = " ".join(f"kept {q} x {rows[i][0]:+.2f}" for q, rows in a["kept"].items())
            print(f"  attempt {a['attempt']} seed {seed}: new network mean {[round(v, 2) for v in a['new'][i]]} "
                  f"|mean| {a['new_size'][i]:.2f} log std {a['new_log_std'][i]:+.2f}; {kept}")
    return got


if __name__ == "__main__":
    main()
