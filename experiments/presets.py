"""Study size presets for ``experiments.run_cl`` (every field can be overridden by a CLI flag)."""

from __future__ import annotations

import dataclasses

from hnppo_jax.ppo_agent import PPO_BASELINE_LOSS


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
    # the paper rule's per-group Adam rates (hnppo.HNPPOConfig; None: head_lr, lr, lr)
    hnppo_head_bias_lr: float | None = None
    hnppo_hidden_lr: float | None = None
    hnppo_embedding_lr: float | None = None
    hnppo_hnet_init: str | None = None
    hnppo_update_rule: str | None = None
    hnppo_task_start: str | None = None
    hnppo_chunk_size: int | None = None  # a chunked (compact) hypernetwork (hnppo_jax/hypernet.py)
    hnppo_hypernet_hidden: tuple[int, ...] | None = None
    hnppo_base_vector: bool | None = None  # a chunked network's trainable base vector (hnppo_jax/hypernet.py)
    hnppo_own_log_std: bool | None = None  # each task's log std stored apart from the generated network
    hnppo_task_heads: bool | None = None  # each task's mean layer stored apart from the generated network
    # HN-PPO's loss (None: the paper's, hnppo.HNPPO_LOSS): a hnppo.ppo.PPOLossConfig
    hnppo_loss: object | None = None
    # The task protocol run_cl takes when --protocol is not given (hnppo_jax.protocol.PROTOCOLS). A preset
    # whose HN-PPO starts a task at a drawn embedding (the reference's) has no earlier network to restart
    # from, so it defaults to the paper's protocol.
    protocol: str = "paper"
    doc: str = ""


PAPER = Preset(
    "paper",
    num_envs=8, rollout_steps=4096,
    # 12M policy steps (tasks 0-3) / 24M (tasks 4-5) at 32,768 steps per update: 366 / 732 updates.
    updates_per_task=(366, 366, 366, 366, 732, 732),
    epochs=10, minibatches=256, eval_every=6, eval_worlds=100)

# cpu: the default, sized for this 2-core machine and chosen by time to 0.9, not by steps/s: 128 envs x 128
# steps = 16,384 policy steps per update, 4 epochs x 16 minibatches of 1,024, 144 updates (2.36M policy steps)
# per task before the protocol's budget scale, a 100-world evaluation every 12 updates. HN-PPO takes the
# "output" update rule with the "bias" init and the previous-task start (hnppo_jax/head_step.py): the current
# task's generated network takes PPO's own step (PyTorch-form Adam, lr 1e-3, clip 0.5, PPO's loss) and every
# earlier task's is held at its target. Why these choices: docs/DECISIONS.md, "The cpu preset". The task
# protocol (budgets, early end, restarts, critic reset) is chosen apart from the preset: hnppo_jax/protocol.py.
CPU = Preset("cpu", num_envs=128, rollout_steps=128, updates_per_task=(144,) * 6,
             epochs=4, minibatches=16, eval_every=12, eval_worlds=100,
             hnppo_adam_flavor="torch", hnppo_lr=1e-3, hnppo_max_grad_norm=0.5, hnppo_beta=5.0,
             hnppo_critic_lr=1e-3, hnppo_hnet_init="bias", hnppo_update_rule="output",
             hnppo_task_start="previous", hnppo_loss=PPO_BASELINE_LOSS, protocol="adaptive",
             doc="HN-PPO with the output update rule, the bias init and the previous-task start (PPO's Adam, lr "
                 "1e-3, clip 0.5, and PPO's loss on the generated network; fresh critic lr 1e-3); throughput: "
                 "python -m experiments.bench.train (docs/BENCHMARKS.md).")

# compact: the cpu preset's budget, batch and optimizer with HN-PPO as the paper means it: the paper's update
# rule (a regularized lookahead step that trains every hypernetwork layer and the embeddings), the torch
# init, the drawn task start, and a chunked hypernetwork (von Oswald et al., ICLR 2020) of hidden (64, 64)
# and chunks of 256: 22,232 trainable numbers, fewer than the six tasks' networks it generates (a compression
# ratio of 0.34). A drawn start leaves no earlier network to restart from, so its protocol is the paper's.
# Why: docs/DECISIONS.md, "A compact hypernetwork (chunked)".
COMPACT = dataclasses.replace(
    CPU, name="compact", hnppo_hnet_init="torch", hnppo_update_rule="paper", hnppo_task_start="drawn",
    hnppo_chunk_size=256, hnppo_hypernet_hidden=(64, 64), protocol="paper",
    doc="HN-PPO as the paper means it on the cpu preset's budget: the paper's regularized lookahead rule, torch "
        "init, drawn start and a chunked hypernetwork of 22,232 numbers (ratio 0.34 to six tasks' networks); "
        "paper protocol.")

# compact-adaptive: the compact network under the adaptive protocol as far as a chunked network can take it: a
# task starts at the previous task's embedding (previous-embedding) and the protocol is adaptive-embedding
# (restart 1 at a drawn embedding, then earlier tasks' embeddings; no critic reset, so pair it with hnppo-fc,
# whose critic is new at every start and restart). Why: docs/DECISIONS.md, "A compact hypernetwork (chunked)",
# H4 and H5.
COMPACT_ADAPTIVE = dataclasses.replace(
    COMPACT, name="compact-adaptive", hnppo_task_start="previous-embedding", protocol="adaptive-embedding",
    doc="the compact preset with the previous task's embedding as a task's start and the adaptive-embedding "
        "protocol (use with --method hnppo-fc: a fresh critic at every start and restart).")

# compact-base: compact-adaptive with a trainable base vector beside the chunked body (one number per generated
# number, shared by every task) and the bias init (head at 0, base at PPO's init: every embedding starts at
# PPO's initial actor): 27,692 trainable numbers for hnppo-fc, a ratio of 0.83. Why: docs/DECISIONS.md, "A
# compact hypernetwork (chunked)", H9.
COMPACT_BASE = dataclasses.replace(
    COMPACT_ADAPTIVE, name="compact-base", hnppo_hnet_init="bias", hnppo_base_vector=True,
    doc="the compact-adaptive preset with a trainable base vector beside the chunked body and the bias init "
        "(27,692 numbers for hnppo-fc, ratio 0.83); use with --method hnppo-fc.")

# compact-heads: compact-base with a stored mean layer and log std per task (--own-log-std --task-heads), each
# task begun at the previous task's network whole (previous-embedding with its head and log std copied): 30,032
# numbers for hnppo-fc, a ratio of 0.90. The configuration of H17, the best compact row on the tuning seeds.
# Why, and its held-out rows: docs/DECISIONS.md, "A compact hypernetwork (chunked)", H15 to H17.
COMPACT_HEADS = dataclasses.replace(
    COMPACT_BASE, name="compact-heads", hnppo_own_log_std=True, hnppo_task_heads=True,
    doc="the compact-base preset with a stored mean layer and log std per task, a task begun at the previous "
        "task's whole network (30,032 numbers for hnppo-fc, ratio 0.90); use with --method hnppo-fc.")

# paper-full: the cpu preset's budget, batch and critic with HN-PPO as the paper means it on the full-size
# hypernetwork: the paper's regularized lookahead rule training every layer and the embeddings, the bias init
# (head kernel 0, head bias PPO's initial actor), a task begun at the previous task's embedding, per-group Adam
# rates (head bias 1e-3, head kernel 1.5e-5, hidden layers 1e-7, embeddings 1e-4), and the
# adaptive-embedding-output-reset protocol: the configuration of H20 (issue 30's target 1). Why, and its
# held-out row: docs/DECISIONS.md, "The paper-full preset".
PAPER_FULL = dataclasses.replace(
    CPU, name="paper-full", hnppo_update_rule="paper", hnppo_task_start="previous-embedding",
    hnppo_head_lr=1.5e-5, hnppo_head_bias_lr=1e-3, hnppo_hidden_lr=1e-7, hnppo_embedding_lr=1e-4,
    protocol="adaptive-embedding-output-reset",
    doc="HN-PPO as the paper means it, full size: the paper's regularized lookahead rule on every hypernetwork "
        "layer and the embeddings, bias init, previous-embedding start, per-group rates (head bias 1e-3, head "
        "kernel 1.5e-5, hidden 1e-7, embeddings 1e-4), adaptive-embedding-output-reset protocol; use with "
        "--method hnppo-fc.")

# smoke: tiny, for tests and a first check that everything runs (the compile dominates).
SMOKE = Preset("smoke", num_envs=4, rollout_steps=16, updates_per_task=(2,) * 6, epochs=1, minibatches=2,
               eval_every=1, eval_worlds=2, episode_length=16)

PRESETS = {p.name: p for p in (PAPER, CPU, COMPACT, COMPACT_ADAPTIVE, COMPACT_BASE, COMPACT_HEADS, PAPER_FULL, SMOKE)}

CPU_COST = CPU.doc
