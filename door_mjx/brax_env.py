"""The door env as a brax `Env`, so that brax's own trainers (brax.training.agents.ppo) can train it.

brax's training wrappers own the time limit and auto-reset (EpisodeWrapper, AutoResetWrapper), so this
adapter reports done = 0 and leaves the episode length to them (pass episode_length=128 to brax's train).
brax 0.14's PPO needs `door_mjx.brax_compat.ensure_brax_compat()` on jax >= 0.10 (checked: it then trains
this env; the training benchmark against brax belongs to experiments).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from door_mjx.mjx_import import import_mjx

import_mjx()  # before brax imports it loudly
from brax.envs import base as brax_base  # noqa: E402

from door_mjx import tasks as tasks_lib
from door_mjx.env import DoorEnv, EnvConfig


class BraxDoorEnv(brax_base.Env):
    def __init__(self, task: int = 0, config: EnvConfig = EnvConfig(), env: DoorEnv | None = None):
        self.task = tasks_lib.check_task_id(task)
        self.door = env if env is not None else DoorEnv(config)

    @property
    def observation_size(self) -> int:
        return self.door.observation_size

    @property
    def action_size(self) -> int:
        return self.door.action_size

    @property
    def backend(self) -> str:
        return self.door.backend

    def _wrap(self, s, info) -> brax_base.State:
        metrics = {"reward": s.reward, "success": s.success, "door_angle": jnp.abs(s.metrics["door_angle"]),
                   "nonfinite_resets": s.metrics["nonfinite_resets"]}
        return brax_base.State(pipeline_state=s, obs=s.obs, reward=s.reward, done=jnp.zeros(()),
                               metrics=metrics, info=info)

    def reset(self, rng: jax.Array) -> brax_base.State:
        return self._wrap(self.door.reset(rng, self.task), {})

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        s = self.door.step(state.pipeline_state, action)
        # The inner step counter would stop at the episode length; brax's wrappers keep their own.
        s = s.replace(steps=jnp.zeros_like(s.steps), done=jnp.zeros_like(s.done))
        return self._wrap(s, state.info)
