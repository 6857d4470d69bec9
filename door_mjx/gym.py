"""The door tasks as Gymnasium environments: ``DoorMJX-<Task>-v0`` for each of the six tasks.

    import gymnasium, door_mjx.gym
    env = gymnasium.make("DoorMJX-LeverPushLeft-v0", worlds="train", world_seed=0)
    envs = door_mjx.gym.DoorVectorEnv(task=4, num_envs=64)

- :class:`DoorGymEnv` (``gymnasium.Env``): one env on the MuJoCo C backend, ``DoorEnv``'s jitted ``reset``
  and ``step`` underneath, so the same actions give the same trajectory as ``DoorEnv`` on the same world.
- :class:`DoorVectorEnv` (``gymnasium.vector.VectorEnv``): ``num_envs`` envs stepped in one call of the
  batched backend (``vmap`` of ``auto_reset_step``). An ended episode is reset in the same step
  (``AutoresetMode.SAME_STEP``): the returned observation starts the new episode and
  ``info["final_obs"]`` holds the one that ended it. It draws training worlds.

Observations are the env's 15 numbers (the hook's 6 joint positions and velocities, fingertip minus
handle target), actions the 6 motor commands in [-1, 1]; the spaces carry the joints' ranges and the
velocity cap past which the physics is treated as diverged. An episode is truncated (a time limit, never
terminated) after ``episode_length`` policy steps. ``info``: ``success`` (the door has reached the success
angle in this episode), ``door_angle``, ``lever_angle``, ``distance``. ``worlds``: ``train`` (a random
training world per episode, as the trainer draws them) or ``eval`` (the held-out worlds in turn).

Importing this module registers the six ids with Gymnasium (registration only: nothing is built until an
env is made).
"""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
from gymnasium import spaces

WORLD_POOLS = ("train", "eval")


def env_id(task: int) -> str:
    """``DoorMJX-<Task>-v0``: the task's name in CamelCase, e.g. task 4 ``lever-right-push`` ->
    ``DoorMJX-LeverRightPush-v0``."""
    from door_mjx.tasks import TASKS

    return "DoorMJX-" + "".join(part.capitalize() for part in TASKS[task].name.split("-")) + "-v0"


def register_envs() -> list[str]:
    """Register the six ids (idempotent); returns them."""
    from door_mjx.tasks import NUM_TASKS

    ids = []
    for task in range(NUM_TASKS):
        name = env_id(task)
        if name not in gymnasium.registry:
            gymnasium.register(name, entry_point="door_mjx.gym:DoorGymEnv", kwargs={"task": task})
        ids.append(name)
    return ids


@functools.lru_cache(maxsize=None)
def _programs(config):
    """``(DoorEnv, reset(key, task, world_index), step)`` for an EnvConfig, jitted once and shared by every
    env made with it (the task id and the world index are data)."""
    import jax

    from door_mjx.env import DoorEnv

    door = DoorEnv(config)
    return door, jax.jit(door.reset), jax.jit(door.step)


def _config(config, world_seed: int, episode_length: int | None):
    import dataclasses

    from door_mjx.env import EnvConfig

    config = EnvConfig() if config is None else config
    changes = {"backend": "mujoco", "world_seed": int(world_seed)}
    if episode_length is not None:
        changes["episode_length"] = int(episode_length)
    return dataclasses.replace(config, **changes)


def _spaces(env):
    """``(observation, action)`` Boxes: the hook's joint velocities are below the cap past which the env
    restarts as diverged (``EnvConfig.max_qvel``); its positions (soft-limited joints and a free roll) and
    the fingertip offset have no hard bound; the motors take [-1, 1] (``step`` clips to it)."""
    low, high = np.full(15, -np.inf, np.float32), np.full(15, np.inf, np.float32)
    low[6:12], high[6:12] = -env.config.max_qvel, env.config.max_qvel
    return (spaces.Box(low, high, dtype=np.float32), spaces.Box(-1.0, 1.0, (6,), dtype=np.float32))


def _check(task: int, worlds: str, render_mode) -> None:
    from door_mjx.tasks import NUM_TASKS

    if isinstance(task, bool) or not isinstance(task, (int, np.integer)) or not 0 <= int(task) < NUM_TASKS:
        raise ValueError(f"task must be a task id in [0, {NUM_TASKS}), got {task!r}")
    if worlds not in WORLD_POOLS:
        raise ValueError(f"worlds must be one of {WORLD_POOLS}, got {worlds!r}")
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")


def _info(metrics) -> dict:
    return {k: np.asarray(metrics[k]) for k in ("success", "door_angle", "lever_angle", "distance")}


class DoorGymEnv(gymnasium.Env):
    """One door env (MuJoCo C backend). ``task``: the task id; ``worlds``: ``train`` or ``eval``;
    ``world_seed``: the training worlds' seed; ``config``: a ``door_mjx.env.EnvConfig`` (its backend is
    set to ``mujoco``); ``render_mode``: None or ``rgb_array``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 12}

    def __init__(self, task: int = 0, worlds: str = "train", world_seed: int = 0, config=None,
                 episode_length: int | None = None, render_mode: str | None = None, render_size=(240, 320)):
        _check(task, worlds, render_mode)
        self.task, self.worlds, self.render_mode = int(task), worlds, render_mode
        self.render_size = tuple(render_size)
        self.door, self._reset, self._step = _programs(_config(config, world_seed, episode_length))
        self.observation_space, self.action_space = _spaces(self.door)
        self.state = None
        self._episode = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import jax

        from door_mjx.worlds import eval_world_index

        super().reset(seed=seed)
        self.last_key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        world = None
        if options and "world_index" in options:
            world = int(options["world_index"])
        elif self.worlds == "eval":
            world = int(eval_world_index(self._episode))
        self._episode += 1
        self.state = self._reset(self.last_key, self.task, world)
        return np.asarray(self.state.obs, np.float32), _info(self.state.metrics)

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float32).reshape(6)
        self.state = self._step(self.state, action)
        truncated = bool(self.state.done > 0)
        return (np.asarray(self.state.obs, np.float32), float(self.state.reward), False, truncated,
                _info(self.state.metrics))

    def render(self):
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        import jax

        from door_mjx.rendering import render_frames

        world = jax.tree_util.tree_map(np.asarray, self.state.world)
        height, width = self.render_size
        return render_frames(self.door.config.physics, world, np.asarray(self.state.data.qpos)[None], width,
                             height)[0]


class DoorVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` door envs of one task on training worlds, stepped together on the batched MuJoCo C
    backend; an ended episode restarts in the same step on a new training world (for the held-out worlds,
    :class:`DoorGymEnv` with ``worlds="eval"``)."""

    metadata = {"autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP}

    def __init__(self, task: int = 0, num_envs: int = 16, world_seed: int = 0, config=None,
                 episode_length: int | None = None):
        _check(task, "train", None)
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        import jax

        self.task, self.num_envs = int(task), num_envs
        self.door = _programs(_config(config, world_seed, episode_length))[0]  # the scene DoorGymEnv shares
        self.single_observation_space, self.single_action_space = _spaces(self.door)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        door, task = self.door, self.task
        self._reset = jax.jit(lambda keys: jax.vmap(door.reset, in_axes=(0, None))(keys, task))
        self._step = jax.jit(lambda state, action: jax.vmap(door.auto_reset_step, in_axes=(0, 0, None))(
            state, action, task))
        self.state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import jax

        super().reset(seed=seed)
        self.last_key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self.state = self._reset(jax.random.split(self.last_key, self.num_envs))
        return np.asarray(self.state.obs, np.float32), _info(self.state.metrics)

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, np.float32).reshape(self.num_envs, 6)
        self.state, final_obs = self._step(self.state, actions)
        info = _info(self.state.metrics)
        info["final_obs"] = np.asarray(final_obs, np.float32)
        return (np.asarray(self.state.obs, np.float32), np.asarray(self.state.reward, np.float32),
                np.zeros(self.num_envs, bool), np.asarray(self.state.done > 0), info)


register_envs()
