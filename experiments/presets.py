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
    # HN-PPO optimizer for this budget (None: HNPPOConfig's defaults, the paper's). See CPU below for why
    # the cpu preset departs from the paper's torch-Adam-on-1e-4-clipped-gradients.
    hnppo_adam_flavor: str | None = None
    hnppo_lr: float | None = None
    hnppo_max_grad_norm: float | None = None
    hnppo_beta: float | None = None
    hnppo_critic_lr: float | None = None  # hnppo-fc's fresh critic
    hnppo_head_lr: float | None = None  # the hypernetwork's output layer (None: hnppo_lr)
    hnppo_hnet_init: str | None = None
    hnppo_update_rule: str | None = None
    doc: str = ""


PAPER = Preset(
    "paper",
    num_envs=8, rollout_steps=4096,
    # 12M policy steps (tasks 0-3) / 24M (tasks 4-5) at 32,768 steps per update: 366 / 732 updates.
    updates_per_task=(366, 366, 366, 366, 732, 732),
    epochs=10, minibatches=256, eval_every=6, eval_worlds=100)

# cpu: the default, sized for this 2-core machine. 128 envs x 128 steps = 16,384 policy steps per update,
# 4 epochs x 4 minibatches of 4,096; 96 updates = 1.57M policy steps per task (tasks 4-5: 144 updates,
# 2.36M), a 100-world evaluation every 12 updates; 11.0M policy steps for tasks 0-5.
#
# HN-PPO's optimizer differs from the paper's here, on purpose. The paper clips the joint gradient to 1e-4
# over 7.4M weights and steps PyTorch's Adam (eps 1e-5): per-weight gradients (~4e-8) sit far below eps, so
# it is normalized gradient descent with a fixed step, which needed ~940k minibatch steps per task; this
# budget has 1,536. Plain Adam (optax) with PPO's usual 0.5 clip instead moves every generated weight by
# about lr * ||h||_1 through the head plus ~lr * 2,800 through the 640x640 layer (Adam normalizes the
# rank-one outer-product gradients per entry), so lr 5e-7 to 2e-6 moves the generated policy about as fast
# as PPO's lr 1e-3 moves its own weights; 1e-5 and 5e-5 made training worse (docs/runs/tune-task0, listed
# in docs/RESULTS.md). hnppo-fc's fresh critic is a plain critic and gets PPO's lr 1e-3. beta keeps the
# paper's balance of regularizer to clipped PPO gradient: 0.001 * 0.5 / 1e-4 = 5.
CPU = Preset("cpu", num_envs=128, rollout_steps=128, updates_per_task=(96, 96, 96, 96, 144, 144),
             epochs=4, minibatches=4, eval_every=12, eval_worlds=100,
             hnppo_adam_flavor="optax", hnppo_lr=2e-6, hnppo_max_grad_norm=0.5, hnppo_beta=5.0,
             hnppo_critic_lr=1e-3,
             doc="HN-PPO with the cpu preset's optimizer (optax Adam, lr 2e-6, clip 0.5, beta 5, fresh critic lr 1e-3); "
                 "throughput: python -m experiments.bench_train (docs/BENCHMARKS.md).")

# smoke: tiny, for tests and a first check that everything runs (the compile dominates).
SMOKE = Preset("smoke", num_envs=4, rollout_steps=16, updates_per_task=(2,) * 6, epochs=1, minibatches=2,
               eval_every=1, eval_worlds=2, episode_length=16)

PRESETS = {p.name: p for p in (PAPER, CPU, SMOKE)}

CPU_COST = CPU.doc
