"""What a reset's new worlds cost the CPU backend: one world at a time against one batch.

    python -m experiments.bench.world_writes [--batch 128] [--repeats 7]

At a synchronized episode end (the cpu preset: episode length = rollout length) every env starts on a new
world, and at the next step the CPU backend rewrites every slot's MjModel (`door_mjx.cpu_backend`). The
backend now rewrites them as one batch (`scene.apply_worlds_mujoco` over `_unpack_world` of all the changed
rows); before, it unpacked and wrote each world alone (`scene.apply_world_mujoco` per row, kept here as the
reference). Both write ``--batch`` packed worlds (env i at task i % 6, world i, a drawn knob, as training's
resets draw them) into fresh models, alternately, medians over ``--repeats`` rounds; the models must come out
identical. Prints ms per world for each and, last, a JSON line with ``per_world_over_batch`` and the time per
policy step of a ``--batch``-env rollout of ``--rollout-steps`` steps that each way costs (one rewrite of
every slot per rollout).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from experiments.cli_types import int_at_least
from hnppo_jax.timing import machine_info


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int_at_least("--batch", 1), default=128, help="worlds written per reset (the cpu preset's envs)")
    p.add_argument("--rollout-steps", type=int_at_least("--rollout-steps", 1), default=128, help="policy steps per rollout (the cpu preset's)")
    p.add_argument("--repeats", type=int_at_least("--repeats", 1), default=7, help="rounds; each times both ways once")
    args = p.parse_args(argv)
    out = measure(args.batch, args.rollout_steps, args.repeats)
    for way in ("per_world", "batch"):
        print(f"{way:>9}: {out['ms_per_world'][way]:.4f} ms per world, "
              f"{out['ms_per_policy_step'][way]:.4f} ms per policy step")
    out["machine"] = machine_info()  # a figure names the machine that printed it
    print(json.dumps(out), flush=True)
    return out


def measure(batch: int, rollout_steps: int, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from door_mjx import scene
    from door_mjx.env import DoorEnv, EnvConfig

    env = DoorEnv(EnvConfig(backend="mujoco", threads=1))
    phys = env._cpu
    worlds = jax.jit(jax.vmap(env.world))(jnp.arange(batch) % 6, jnp.arange(batch),
                                          jax.random.split(jax.random.PRNGKey(0), batch))
    rows = phys.pack_worlds(worlds)  # the backend's packed rows, as its step sends them

    def per_world(models):
        for i, m in enumerate(models):
            scene.apply_world_mujoco(m, phys._unpack_world(rows[i]), phys.ids, phys.physics)

    def one_batch(models):
        scene.apply_worlds_mujoco(models, phys._unpack_world(rows), phys.ids, phys.physics)

    ways = {"per_world": per_world, "batch": one_batch}
    times = {k: [] for k in ways}
    written = {}
    for _ in range(repeats):
        for name, write in ways.items():
            models = [env.mj_model.__copy__() for _ in range(batch)]
            t0 = time.perf_counter()
            write(models)
            times[name].append(time.perf_counter() - t0)
            written[name] = models
    fields = scene.world_fields(jax.tree.map(lambda x: np.asarray(x)[0], worlds), phys.ids, phys.physics, np)
    identical = all(np.array_equal(getattr(a, f), getattr(b, f))
                    for a, b in zip(written["per_world"], written["batch"]) for f in fields)
    if not identical:
        raise SystemExit("the two ways wrote different models")
    ms = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    return {"batch": batch, "rollout_steps": rollout_steps, "repeats": repeats, "identical": identical,
            "ms_per_world": {k: round(v / batch, 5) for k, v in ms.items()},
            "ms_per_policy_step": {k: round(v / rollout_steps, 5) for k, v in ms.items()},
            "per_world_over_batch": round(ms["per_world"] / ms["batch"], 2)}


if __name__ == "__main__":
    main()
