"""Study size presets for ``experiments.run_cl`` (every field can be overridden by a CLI flag)."""

from __future__ import annotations

import dataclasses

from hnppo_jax.ppo_agent import PPO_BASELINE_LOSS


@dataclasses.dataclass(frozen=True)
class HNSchedule:
    """The host-side task schedule (``TrainConfig``'s ``SCHEDULE_FIELDS`` and the budgets they move) that a
    preset gives the HN-PPO methods that start a task from an earlier network (``hnppo``, ``hnppo-fc``).
    The fresh-per-task and fine-tuning baselines keep the preset's own ``updates_per_task`` and no schedule.
    Every field can be overridden by its flag."""

    updates_per_task: tuple[int, ...]
    restart_every: int = 0
    restart_check: str = "last"
    restart_start: str | None = None
    restart_source: str = "previous"
    end_task_at: float | None = None
    carry_budget: bool = False


HN_SCHEDULED = ("hnppo", "hnppo-fc")  # the methods a preset's HNSchedule applies to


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
    hnppo_task_start: str | None = None
    hnppo_critic_start: str | None = None  # the generated critic's start (hnppo only: hnppo-fc has none)
    hn_schedule: HNSchedule | None = None
    # HN-PPO's loss (None: the paper's, hnppo.HNPPO_LOSS): a hnppo.ppo.PPOLossConfig
    hnppo_loss: object | None = None
    doc: str = ""


PAPER = Preset(
    "paper",
    num_envs=8, rollout_steps=4096,
    # 12M policy steps (tasks 0-3) / 24M (tasks 4-5) at 32,768 steps per update: 366 / 732 updates.
    updates_per_task=(366, 366, 366, 366, 732, 732),
    epochs=10, minibatches=256, eval_every=6, eval_worlds=100)

# cpu: the default, sized for this 2-core machine and chosen by time to 0.9, not by steps/s.
# 128 envs x 128 steps = 16,384 policy steps per update, 4 epochs x 16 minibatches of 1,024 (4 x 4 made plain
# PPO slower to learn: 0.00 success at 1.18M steps on task 0, against 0.99 with 4 x 16; docs/RESULTS.md);
# 144 updates = 2.36M policy steps per task, 14.2M for tasks 0-5 (the paper: 96M); a 100-world evaluation
# every 12 updates.
#
# HN-PPO here uses the "output" update rule with the "bias" init (hnppo_jax/head_step.py, hypernet.py):
# the first task's generated network starts at PPO's own init, the current task's generated network takes
# exactly PPO's step (clip 0.5, PyTorch-form Adam at lr 1e-3, the baselines' settings), and the step is solved
# into the hypernetwork's head with every earlier task's generated network restored to its recorded target
# (the lookahead output regularizer at zero). A later task starts at the previous task's generated network
# ("previous" task start): with the drawn start (where the new N(0, 1) embedding maps, a blend of the earlier
# tasks' weights) the first lever door stayed at 0.00 for 2.36M steps in all 3 seeds, while the previous
# start reached 1.00 in 393k steps in one seed of three (docs/runs/probe-task-start). HN-PPO's loss is PPO's
# (ratio clip 0.2, entropy 0, the max value loss): with the paper's entropy bonus 0.01 the generated log-std
# grew to +1.3..+1.8 on the rotation axes by the end of the lever task (std 4-6 on actions in [-1, 1]), while
# PPO's narrowed to -0.6..-1.1. Why not the paper's rule on this budget: it is normalized
# gradient descent with a fixed small step that needed ~940k minibatch steps per task (this budget has
# 9,216), and with plain Adam on every hypernetwork weight the head's per-entry normalization moves every
# task together (the tuning runs in docs/runs/tune-task0; SPEC section 7). Under the output rule beta > 0
# holds the earlier tasks exactly (its size only scales the reported reg_loss) and beta = 0 (hnppo-fc-beta0,
# the paper's ablation) holds none. A stall restart into the same start alone did not help: with it and
# 3.54M steps per lever door, the push doors were learned in 3/3 seeds each but the lever-pull doors in none
# of 18 attempts (A 0.665 against 0.695 without it; docs/runs/hnppo-restart-0-5-3s, README "When the lever
# doors are found"); the schedule below restarts into other starts.
#
# The HN schedule (HNSchedule, for hnppo and hnppo-fc; the baselines keep 144 updates per task and no
# schedule, `--no-schedule` drops it): each task ends after the first chunk in which every seed's training
# success is >= 0.9 and passes its unspent chunks on (TrainConfig.end_task_at, carry_budget), budgets of
# 144 / 144 / 240 / 192 / 168 / 168 updates (17.3M policy steps per seed at most, 1,056 updates against the
# baselines' 864-1,008), the generated critic reset to PPO's init at every task (hnppo's critic_start), and a
# stall restart every 6 chunks: restart 1 with the output reset of the previous network, restart K >= 2 with
# position (p - K) mod p's network kept (TrainConfig.restart_source "reset-then-earlier"). Why, study by study
# (3 seeds each, README "Results so far"): the critic reset lifted A from 0.737 to 0.826
# (docs/runs/hnppo-critic-0-5-3s); a restart into the output reset opened every push door in 3/3 seeds
# (A 0.870, docs/runs/hnppo-combined-0-5-3s), but the seed that missed the first lever-pull door missed it
# from its task-1 network in every key draw and found it from its task-0 network (docs/runs/probe-attempts);
# a restart from the earlier networks opened the lever-pull pair in every seed (A 0.981 over tasks 0-3,
# docs/runs/hnppo-earlier-0-3-3s); this schedule, both in one, gave every task >= 0.91 in every seed
# after training (docs/runs/hnppo-alternate-0-5-3s), but in hnppo-fc one seed missed the push pair: the stall
# check read only the window's last chunk (0.001) after 0.021 and 0.040, and cut off the attempt that was finding
# it. Reading the window's best chunk (restart_check "window-best") changes no decision of the hnppo study and
# opened every door in every seed for hnppo-fc (docs/runs/hnppo-fc-window-0-5-3s). `--update-rule paper`
# restores the paper's step; on this preset pass `--lr 2e-6 --adam-flavor optax --hnet-init torch
# --no-schedule --critic-start previous` with it for the first cpu settings.
CPU = Preset("cpu", num_envs=128, rollout_steps=128, updates_per_task=(144,) * 6,
             epochs=4, minibatches=16, eval_every=12, eval_worlds=100,
             hnppo_adam_flavor="torch", hnppo_lr=1e-3, hnppo_max_grad_norm=0.5, hnppo_beta=5.0,
             hnppo_critic_lr=1e-3, hnppo_hnet_init="bias", hnppo_update_rule="output",
             hnppo_task_start="previous", hnppo_loss=PPO_BASELINE_LOSS, hnppo_critic_start="reset",
             hn_schedule=HNSchedule(updates_per_task=(144, 144, 240, 192, 168, 168), restart_every=6,
                                    restart_check="window-best", restart_start="previous-output-reset",
                                    restart_source="reset-then-earlier", end_task_at=0.9, carry_budget=True),
             doc="HN-PPO with the output update rule, the bias init and the previous-task start (PPO's Adam, lr "
                 "1e-3, clip 0.5, and PPO's loss on the generated network; fresh critic lr 1e-3), its task "
                 "schedule (early end at 0.9, budget carried, stall restarts: reset, then earlier networks) "
                 "and the critic reset; throughput: python -m experiments.bench_train "
                 "(docs/BENCHMARKS.md).")

# smoke: tiny, for tests and a first check that everything runs (the compile dominates).
SMOKE = Preset("smoke", num_envs=4, rollout_steps=16, updates_per_task=(2,) * 6, epochs=1, minibatches=2,
               eval_every=1, eval_worlds=2, episode_length=16)

PRESETS = {p.name: p for p in (PAPER, CPU, SMOKE)}

CPU_COST = CPU.doc
