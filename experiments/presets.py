"""Study size presets for ``experiments.run_cl`` (every field can be overridden by a CLI flag)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Preset:
    """Budget and batch shape. ``updates_per_task`` is per task id (0..5); ``eval_every`` updates make
    one learning-curve period (and one compiled host-side chunk)."""

    name: str
    num_envs: int
    rollout_steps: int
    updates_per_task: tuple[int, ...]
    epochs: int
    minibatches: int
    eval_every: int
    eval_worlds: int
    episode_length: int = 128
    doc: str = ""


PAPER = Preset(
    "paper",
    num_envs=8, rollout_steps=4096,
    # 12M policy steps (tasks 0-3) / 24M (tasks 4-5) at 32,768 steps per update: 366 / 732 updates.
    updates_per_task=(366, 366, 366, 366, 732, 732),
    epochs=10, minibatches=256, eval_every=6, eval_worlds=100)

# cpu: the default, sized for this 2-core machine. 128 envs x 128 steps = 16,384 policy steps per update,
# 4 epochs x 16 minibatches of 1,024; 24 updates = 393,216 policy steps per task (tasks 4-5: 48 updates,
# 786,432), a 100-world evaluation every 6 updates. Cost estimate, see CPU_COST below.
CPU = Preset("cpu", num_envs=128, rollout_steps=128, updates_per_task=(24, 24, 24, 24, 48, 48),
             epochs=4, minibatches=16, eval_every=6, eval_worlds=100,
             doc="Measured on 2 cores with the MuJoCo C backend (the CPU default), 1 seed, after compile: HN-PPO "
                 "1,607 and PPO 15,199 policy steps/s including updates and evaluation (progress lines of "
                 "`run_cl --method hnppo|ppo --tasks 0 --seeds 1 --preset cpu --updates-per-task 12 --eval-every 6`). "
                 "HN-PPO is bound by its 7.4M-parameter update; tasks 0-5 = 216 updates x 16,384 = 3.5M policy "
                 "steps, about 37 min plus compile.")

# smoke: tiny, for tests and a first check that everything runs (the compile dominates).
SMOKE = Preset("smoke", num_envs=4, rollout_steps=16, updates_per_task=(2,) * 6, epochs=1, minibatches=2,
               eval_every=1, eval_worlds=2, episode_length=16)

PRESETS = {p.name: p for p in (PAPER, CPU, SMOKE)}

CPU_COST = CPU.doc
