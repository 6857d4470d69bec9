"""How far one HN-PPO step on the current task moves the earlier tasks' generated networks, per update rule.

    python -m experiments.probes.interference [--steps 5] [--task 2]

The reference-sized hypernetwork (640-640, generated actor and critic), the ``bias`` init, task ``--task``
with every earlier slot's embedding drawn N(0, 1) and its targets recorded, and ``--steps`` update steps on
synthetic PPO minibatches (1,024 samples; the question is the optimizer's geometry, not the gradient's
content). For each rule it prints the mean L2 change of the current task's generated vector and of the
earlier tasks' (against their recorded targets), and their ratio ("interference": 0 means the earlier tasks
did not move, 1 means they moved as much as the task being trained). The rules:

- ``paper/one-rate``: Adam (optax) at lr 2e-6 on every hypernetwork weight, clip 0.5 (the previous cpu
  preset), beta 0 and beta 5;
- ``paper/paced``: the per-group rates of ``hnppo.paced_rates`` at pace 1e-3, beta 0 and beta 5;
- ``output``: PPO's Adam on the generated network, solved into the head (the cpu preset).

Also printed: the mean pairwise cosine similarity of the six tasks' last hidden features (the overlap
that makes a step on one task move the others). The last line is JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--task", type=int, default=2, help="current task slot (1-5); the earlier ones are held")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    if not 1 <= args.task <= 5:
        p.error(f"--task must be in 1..5 (it needs earlier tasks), got {args.task}")

    import jax
    import jax.numpy as jnp
    import numpy as np

    from hnppo_jax.hnppo import HNPPOConfig, hnppo_init, make_update_step, paced_rates, start_task
    from hnppo_jax.hypernet import hypernet_apply, last_hidden
    from hnppo_jax.ppo import PPOBatch

    base = HNPPOConfig(hnet_init="bias", max_grad_norm=0.5, adam_flavor="optax", lr=2e-6)
    theta = hnppo_init(jax.random.PRNGKey(args.seed), base).theta
    rates = paced_rates(theta, 1e-3, base.hypernet_spec)
    variants = {
        "paper/one-rate beta 0": dataclasses.replace(base, beta=0.0),
        "paper/one-rate beta 5": dataclasses.replace(base, beta=5.0),
        "paper/paced beta 0": dataclasses.replace(base, beta=0.0, **rates),
        "paper/paced beta 5": dataclasses.replace(base, beta=5.0, **rates),
        "output": dataclasses.replace(base, update_rule="output", lr=1e-3, adam_flavor="torch", beta=5.0),
    }

    def batch(key):
        ks = jax.random.split(key, 6)
        n = 1024
        return PPOBatch(obs=jax.random.normal(ks[0], (n, 15)), actions=jax.random.normal(ks[1], (n, 6)),
                        old_log_probs=jax.random.normal(ks[2], (n,)) - 8.0, old_values=jax.random.normal(ks[3], (n,)),
                        advantages=jax.random.normal(ks[4], (n,)), returns=jax.random.normal(ks[5], (n,)))

    out = {"task": args.task, "steps": args.steps}
    for name, cfg in variants.items():
        spec = cfg.hypernet_spec
        state = hnppo_init(jax.random.PRNGKey(args.seed), cfg)
        for t in range(args.task + 1):  # draw every slot's embedding; the last start records the targets
            state = start_task(state, t, jax.random.PRNGKey(100 + t), cfg)
        before = jax.vmap(lambda e: hypernet_apply(state.theta, e, spec))(state.embeddings)
        step = jax.jit(make_update_step(cfg))
        for i in range(args.steps):
            state, _ = step(state, batch(jax.random.PRNGKey(1000 + i)))
        after = jax.vmap(lambda e: hypernet_apply(state.theta, e, spec))(state.embeddings)
        moved = np.linalg.norm(np.asarray(after - before), axis=-1)
        current, earlier = float(moved[args.task]), float(np.mean(moved[:args.task]))
        out[name] = {"current": current, "earlier": earlier, "interference": earlier / max(current, 1e-30)}
        print(f"{name:24s} current task moved {current:.3e}   earlier tasks {earlier:.3e}   "
              f"interference {earlier / max(current, 1e-30):.3f}", flush=True)
        if name == "output":
            feats = np.asarray(last_hidden(state.theta, state.embeddings))
            unit = feats / np.linalg.norm(feats, axis=1, keepdims=True)
            cos = unit @ unit.T
            out["feature_cosine_mean"] = float(cos[np.triu_indices(len(cos), 1)].mean())
            print(f"mean pairwise cosine of the six tasks' last hidden features: {out['feature_cosine_mean']:.3f}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
