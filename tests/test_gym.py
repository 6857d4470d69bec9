"""The Gymnasium envs (door_mjx.gym): Gymnasium's own checker on every task, parity with DoorEnv, the
vector env, rendering and bad input."""

import numpy as np
import pytest

import gymnasium

from door_mjx import gym as door_gym


def test_every_task_passes_gymnasiums_check_env():
    from gymnasium.utils.env_checker import check_env

    ids = door_gym.register_envs()
    assert ids[4] == "DoorMJX-LeverRightPush-v0" and len(ids) == 6
    for task, name in enumerate(ids):
        env = gymnasium.make(name, episode_length=8)
        assert env.unwrapped.task == task
        check_env(env.unwrapped, skip_render_check=True)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs) and set(info) == {"success", "door_angle", "lever_angle", "distance"}
        truncated = False
        for t in range(8):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert not terminated and truncated == (t == 7) and np.isfinite(reward)


@pytest.mark.slow
def test_the_same_actions_give_doorenvs_trajectory():
    """A Gymnasium episode is DoorEnv's: the reset from the same key and world, then step for step the same
    observations, rewards and door angles (to float32 rounding)."""
    import jax

    from door_mjx.env import DoorEnv, EnvConfig

    env = door_gym.DoorGymEnv(task=2, worlds="eval")
    obs, _ = env.reset(seed=11)
    door = DoorEnv(EnvConfig(backend="mujoco"))
    from door_mjx.worlds import eval_world_index

    state = jax.jit(door.reset, static_argnums=(1,))(env.last_key, 2, int(eval_world_index(0)))
    np.testing.assert_allclose(obs, np.asarray(state.obs), rtol=1e-6, atol=1e-6)
    step = jax.jit(door.step)
    rng = np.random.default_rng(0)
    for _ in range(12):
        action = rng.uniform(-1, 1, 6).astype(np.float32)
        obs, reward, _, _, info = env.step(action)
        state = step(state, action)
        np.testing.assert_allclose(obs, np.asarray(state.obs), rtol=1e-5, atol=1e-5)
        assert reward == pytest.approx(float(state.reward), rel=1e-5, abs=1e-5)
        assert info["door_angle"] == pytest.approx(float(state.metrics["door_angle"]), abs=1e-6)
    # a seed repeats its episode; the eval pool takes the held-out worlds in turn
    fresh = door_gym.DoorGymEnv(task=2, worlds="eval")
    first, _ = fresh.reset(seed=11)
    assert np.array_equal(first, door_gym.DoorGymEnv(task=2, worlds="eval").reset(seed=11)[0])
    second, _ = fresh.reset(seed=11)  # the same key, the next held-out world: another handle position
    assert not np.allclose(first[12:], second[12:])


@pytest.mark.slow
def test_the_vector_env_steps_every_env_and_resets_in_the_same_step():
    envs = door_gym.DoorVectorEnv(task=0, num_envs=8, episode_length=5)
    obs, info = envs.reset(seed=1)
    assert obs.shape == (8, 15) and envs.observation_space.contains(obs) and info["success"].shape == (8,)
    assert len({tuple(np.round(o, 5)) for o in obs}) == 8  # each env its own world and start
    for t in range(12):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert obs.shape == (8, 15) and reward.shape == (8,) and not terminated.any()
        assert truncated.all() == (t % 5 == 4) and (truncated.any() == truncated.all())
        if truncated.all():
            assert not np.allclose(info["final_obs"], obs)  # the episode that ended, and the new one
        else:
            np.testing.assert_array_equal(info["final_obs"], obs)
        assert np.all(np.isfinite(reward)) and envs.observation_space.contains(obs)


def test_render_and_bad_input():
    env = door_gym.DoorGymEnv(task=1, render_mode="rgb_array", render_size=(48, 64))
    assert env.render() is None  # before reset
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    for kwargs, message in (({"task": 6}, "task must be a task id"), ({"worlds": "test"}, "worlds must be one of"),
                            ({"render_mode": "human"}, "render_mode must be None")):
        with pytest.raises(ValueError, match=message):
            door_gym.DoorGymEnv(**kwargs)
    with pytest.raises(ValueError, match="num_envs must be a positive int"):
        door_gym.DoorVectorEnv(num_envs=0)
    with pytest.raises(RuntimeError, match="call reset"):
        door_gym.DoorVectorEnv(num_envs=2).step(np.zeros((2, 6)))


def test_bench_gym_refuses_bad_sizes(capsys):
    from experiments.bench import gym as bench_gym

    for flag in ("--num-envs", "--steps", "--repeats"):
        with pytest.raises(SystemExit) as exc:
            bench_gym.main([flag, "0"])
        assert exc.value.code == 2 and f"{flag} must be positive" in capsys.readouterr().err


@pytest.mark.slow
def test_a_cleanrl_style_ppo_loop_drives_the_vector_env(capsys):
    """experiments.probes.gym_ppo: a few PPO updates through the Gymnasium API alone; the episodes that the time
    limit ends are counted and the agent's loss is finite. Bad sizes are refused before anything runs."""
    from experiments.probes import gym_ppo

    history = gym_ppo.train(task=0, num_envs=4, num_steps=8, updates=2, epochs=1, minibatches=2, episode_length=8)
    assert [h["update"] for h in history] == [0, 1]
    assert all(h["episodes"] == 4 and np.isfinite(h["loss"]) and np.isfinite(h["reward"]) for h in history)
    assert "update 1: reward" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        gym_ppo.main(["--num-envs", "3", "--num-steps", "3", "--minibatches", "2"])
    assert exc.value.code == 2 and "does not split into 2 minibatches" in capsys.readouterr().err
