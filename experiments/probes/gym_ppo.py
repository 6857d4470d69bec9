"""A CleanRL-style PPO loop on the Gymnasium vector env: the shape of code most RL users already run,
driving ``door_mjx.gym.DoorVectorEnv`` through nothing but the Gymnasium API.

    python -m experiments.probes.gym_ppo --task 0 --num-envs 64 --num-steps 128 --updates 20

One file, one loop (as CleanRL's ``ppo_continuous_action.py``): collect ``num_steps`` vector steps with the
current policy, compute GAE on the host-side batch (an episode end is a time limit: bootstrapped with the
value of ``info["final_obs"]``), then ``epochs`` x ``minibatches`` PPO steps. The networks, loss and
optimizer are this project's plain-PPO agent (``hnppo_jax.ppo_agent``), jitted; the env is stepped from
Python like any Gymnasium env. It is an example of the API, not the trainer (``experiments.run_cl`` runs
the whole loop compiled).
"""

from __future__ import annotations

import argparse


def train(task: int = 0, num_envs: int = 8, num_steps: int = 32, updates: int = 2, epochs: int = 2,
          minibatches: int = 4, seed: int = 0, gamma: float = 0.99, gae_lambda: float = 0.95,
          episode_length: int | None = None, log=print) -> list[dict]:
    """Run the loop; returns one dict per update (mean reward, episodes ended, their success, loss)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from door_mjx.gym import DoorVectorEnv
    from hnppo_jax.networks import actor_apply, critic_apply, gaussian_log_prob, gaussian_sample
    from hnppo_jax.ppo import PPOBatch, compute_gae, normalize_advantages
    from hnppo_jax.ppo_agent import PPOAgentConfig, make_ppo_update_step, ppo_agent_init

    if (num_envs * num_steps) % minibatches:
        raise ValueError(f"num_envs * num_steps = {num_envs * num_steps} does not split into {minibatches} minibatches")
    envs = DoorVectorEnv(task=task, num_envs=num_envs, episode_length=episode_length)
    config = PPOAgentConfig()
    agent = ppo_agent_init(jax.random.PRNGKey(seed), config)
    update_step = jax.jit(make_ppo_update_step(config))

    @jax.jit
    def act(agent, obs, key):
        mean, log_std = actor_apply(agent.actor, obs)
        action = gaussian_sample(key, mean, log_std)
        return action, gaussian_log_prob(mean, log_std, action), critic_apply(agent.critic, obs)

    value = jax.jit(lambda agent, obs: critic_apply(agent.critic, obs))
    key = jax.random.PRNGKey(seed + 1)
    obs, _ = envs.reset(seed=seed)
    history = []
    for u in range(updates):
        buf = {k: [] for k in ("obs", "action", "log_prob", "value", "reward", "truncated", "final_value")}
        successes = []
        for _ in range(num_steps):
            key, k = jax.random.split(key)
            action, log_prob, v = act(agent, jnp.asarray(obs), k)
            next_obs, reward, terminated, truncated, info = envs.step(np.asarray(action))
            for name, x in (("obs", obs), ("action", action), ("log_prob", log_prob), ("value", v),
                            ("reward", reward), ("truncated", truncated)):
                buf[name].append(np.asarray(x))
            buf["final_value"].append(np.asarray(value(agent, jnp.asarray(info["final_obs"]))))
            successes += list(info["success"][truncated])
            obs = next_obs
        b = {k: jnp.asarray(np.stack(v)) for k, v in buf.items()}  # [T, N, ...]
        ended = b["truncated"].astype(jnp.float32)
        advantages, returns = compute_gae(b["reward"], b["value"], b["final_value"], ended, ended, gamma, gae_lambda)
        advantages = normalize_advantages(advantages)
        flat = lambda x: x.reshape((num_envs * num_steps,) + x.shape[2:])  # noqa: E731
        batch = PPOBatch(obs=flat(b["obs"]), actions=flat(b["action"]), old_log_probs=flat(b["log_prob"]),
                         old_values=flat(b["value"]), advantages=flat(advantages), returns=flat(returns))
        losses = []
        for _ in range(epochs):
            key, k = jax.random.split(key)
            perm = np.asarray(jax.random.permutation(k, num_envs * num_steps)).reshape(minibatches, -1)
            for idx in perm:
                agent, metrics = update_step(agent, jax.tree_util.tree_map(lambda x: x[idx], batch))
                losses.append(float(metrics["loss"]))
        row = {"update": u, "reward": float(np.mean(buf["reward"])), "episodes": len(successes),
               "success": float(np.mean(successes)) if successes else float("nan"), "loss": float(np.mean(losses))}
        history.append(row)
        log(f"update {u}: reward {row['reward']:.3f}, {row['episodes']} episodes ended, success {row['success']:.2f}, "
            f"loss {row['loss']:.3f}")
    return history


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", type=int, default=0, help="task id 0-5")
    p.add_argument("--num-envs", type=int, default=64, help="envs in the vector env")
    p.add_argument("--num-steps", type=int, default=128, help="vector steps per update")
    p.add_argument("--updates", type=int, default=20, help="PPO updates")
    p.add_argument("--epochs", type=int, default=4, help="passes over each batch")
    p.add_argument("--minibatches", type=int, default=16, help="minibatches per pass")
    p.add_argument("--seed", type=int, default=0, help="seed of the agent and the envs")
    args = p.parse_args(argv)
    for name in ("num_envs", "num_steps", "updates", "epochs", "minibatches"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    try:
        return train(args.task, args.num_envs, args.num_steps, args.updates, args.epochs, args.minibatches, args.seed)
    except ValueError as exc:
        p.error(str(exc))


if __name__ == "__main__":
    main()
