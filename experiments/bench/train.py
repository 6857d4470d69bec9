"""Training throughput: env against full training, the iteration's split, compiles, seeds, and brax's PPO.

    python -m experiments.bench.train [--preset cpu] [--method hnppo] [--repeats 3] [--brax-steps 1179648]

The config is the one ``python -m experiments.run_cl --preset P --method M`` trains (the same
``build_parser``/``build_config``, with the same overrides), and the programs are run_cl's own builders
(fresh instances, so that their compilations can be counted). Phases, in order:

1. **Six-task study**: run_cl's per-task start and chunk loop for task ids 0..5 at positions (slots)
   0..5: one chunk of ``eval_every`` updates, then the per-slot actor and the held-out evaluation, as run_cl's
   progress lines do. The chunk is compiled ahead of time (``lower().compile()``, which the later calls
   reuse); every compilation during the phase is counted from jax.monitoring's compile events (per program)
   and timed (tracing + lowering + XLA compile): ``compiles_for_six_tasks`` is the chunk program's count,
   ``compile_s`` the whole study's compile time. Task 0 runs ``--repeats`` chunks: their medians give
   ``train_policy_steps_per_s`` (``eval_every * num_envs * rollout_steps`` policy steps per chunk + actor +
   evaluation) and the 1-seed chunk time; tasks 1..5 run one chunk each (``train_policy_steps_per_s_by_task``).
2. **Split of one iteration** (one PPO update, ``hnppo_jax.train.make_update``), each piece a separately
   jitted program built from the trainer's own builders: the rollout (``train.make_rollout``: the
   ``num_envs x rollout_steps`` scan with ``auto_reset_step``, the agent's actor and critic held fixed; this
   is also ``env_policy_steps_per_s``), the update (``train.make_learn``: the bootstrap values, GAE,
   advantage normalization and ``epochs x minibatches`` agent updates on one batch; its pieces before the
   steps timed on their own: ``learn_batch_s``, ``learn_shuffle_s``, and ``learn_steps_s`` the rest), the
   env alone and raw MuJoCo C at the same batch (``cpu_backend_over_raw``, from
   ``experiments.bench.env.cpu_limits``), the env alone again timed in the loop beside the rollout
   (``cpu_backend_in_loop_policy_steps_per_s``; ``rollout_over_cpu_backend`` is the rollout over it), one whole update as one program (``update_program_s``: the
   rollout and the learn joined as the chunk's scan body joins them, so that the chunk's overhead over its
   pieces splits into ``update_program_over_pieces`` and ``chunk_over_update_program``; the chunk, the whole
   update and the pieces are timed in one loop, so that their ratios hold under a shared machine's load), and
   the evaluation of phase 1 amortized over ``eval_every`` updates. For HN-PPO the update is timed at task 0 and at task 5
   (after the starts of tasks 0..5, so the regularizer has five earlier tasks) in alternation:
   ``update_cost_task5_over_task0`` (null for ppo, ppo-finetune and hnppo-fresh, which always trains slot 0).
   ``train_over_env_in_loop`` is the rollout over the chunk per update (both timed here, from one carry)
   plus phase 1's evaluation per update: ``train_over_env`` divides phase 1's first chunks of task 0 by a
   rollout timed later, from a later policy, and the physics' cost moves with the policy.
3. **Seeds**: run_cl's chunk program (seeds vmapped inside) on ``--seeds`` stacked seeds against the 1-seed
   chunk, the two timed alternately (``wall_3_seeds_over_1``).
3b. **One minibatch step** (issue 13): the agent's step alone, at task 5 for HN-PPO (five earlier tasks
   held; for the output rule the trainer's step inside an open head session), on a synthetic minibatch of
   the trainer's shape: ``update_step_ms`` (median over ``--repeats`` (at least 9) of 16 steps in one ``lax.scan``, state donated, as the
   trainer runs them: :func:`_time_scanned_steps`), the bytes its
   passes move (``update_step_bytes``, :func:`step_traffic_bytes`) and the fused minimum
   (``update_step_min_bytes``), ``machine_copy_gbps`` (:func:`machine_copy_gbps`, in the same run), and
   ``update_step_over_floor`` = step time / (bytes / bandwidth); PPO's step on the same minibatch shape
   (``update_step_over_ppo``); for the output rule also the step that writes the head every time
   (``update_step_ms_head_per_step``, the trainer's path before the session); for the paper rule also the
   same step without the lookahead (``update_step_no_lookahead_over_ppo``: the regularizer's gradient taken
   at theta) and without the regularizer (``update_step_no_regularizer_over_ppo``: beta = 0), each over
   PPO's step. The agent's step, PPO's and the variants are timed alternately, so their ratios hold under a
   shared machine's load.
4. **Peer** (skipped with ``--no-brax``): brax's ``brax.training.agents.ppo.train`` on
   ``door_mjx.brax_env.BraxDoorEnv(task=0)`` and our plain PPO (``--method ppo`` with the same overrides),
   both for the same ``--brax-steps`` (rounded up to whole chunks, at least four) on the same physics backend,
   with the same batch: brax's ``num_envs`` = ours, ``unroll_length`` = ``rollout_steps`` (or the largest
   divisor of it that keeps our minibatch size), ``batch_size x num_minibatches`` trajectories per update,
   ``num_minibatches`` = ours, ``num_updates_per_batch`` = ``epochs``, so each of brax's training steps is one
   of our updates (``num_envs x rollout_steps`` env steps) and each of its epochs (``num_evals``) one of our
   chunks; gamma, GAE lambda, clipping, value and entropy coefficients, gradient clipping and the 64-64 tanh
   networks as ours; ``--brax-lr``. Throughput is training only on both sides (brax with
   ``run_evals=False``, ours without the periodic evaluation) over the epochs / chunks during which nothing
   compiled (jax.monitoring's compile events; brax compiles in its first two epochs): brax's from the times
   of its progress callbacks. Success: both final policies (ours: the Gaussian mean; brax:
   ``deterministic=True``) on the ``eval_worlds`` held-out worlds of task 0 with one evaluator
   (hnppo_jax.evaluate's loop with a policy function). If brax's train fails on the chosen backend, the peer
   (ours too) falls back to mjx and the JSON says so (``brax_backend``, ``brax_error``). What still
   differs: brax's policy is a tanh-squashed Gaussian with a state-dependent std, its rewards are not
   normalized, its time-limit ends are masked rather than bootstrapped, and its auto-reset returns an env to
   the episode's first state (same world) where ours draws a new world.

Every figure is a median of ``--repeats`` timed calls after compile (the peer: all its compile-free chunks /
epochs together). The last line is a JSON object. Cost with the defaults (cpu preset, hnppo, 3 repeats, the
peer) on the 2-core CPU: about 25 minutes, most of it HN-PPO chunks (about a minute each: 8 in phase 1, 3 of
3 seeds in phase 3).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import statistics
import sys
import time

from experiments import run_cl
from hnppo_jax import study as study_lib
from hnppo_jax.timing import machine_info
from experiments.presets import PRESETS

NUM_TASKS = 6
MIN_PEER_CHUNKS = 4  # brax compiles in its first two epochs; at least two clean ones remain
DEFAULT_BRAX_STEPS = 1_179_648  # 72 updates of the cpu preset's 16,384-step batch (our PPO: 0.99 on task 0)
SEEDS_1 = (1,)
SEEDS_N = (1, 27182, 31415, 2, 3, 4, 5, 6)
TARGETS = {  # issue 6
    "train_over_env": (">=", 0.8),
    "train_policy_steps_per_s": (">=", 4000.0),
    "compiles_for_six_tasks": ("<=", 1),
    "compile_s": ("<=", 60.0),
    "update_cost_task5_over_task0": ("<=", 1.3),
    "wall_3_seeds_over_1": ("<=", 3.0),
}
PEER_KEYS = ("brax_backend", "brax_error", "peer_env_steps", "brax_unroll_length", "brax_batch_size",
             "brax_num_minibatches", "brax_policy_steps_per_s", "brax_reported_sps", "brax_clean_epochs",
             "brax_compiles", "brax_compile_s", "brax_success", "ours_ppo_policy_steps_per_s", "ours_ppo_success",
             "ours_over_brax")
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")
BACKEND_COMPILE = COMPILE_EVENTS[2]


# --------------------------------------------------------------------------------------------- parsing


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench.train", description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu", help=f"one of {', '.join(PRESETS)} (default cpu)")
    p.add_argument("--method", default="hnppo", help=f"one of {', '.join(run_cl.METHOD_CHOICES)} (default hnppo)")
    for flag in ("--num-envs", "--rollout-steps", "--epochs", "--minibatches", "--eval-every", "--eval-worlds"):
        p.add_argument(flag, type=int, default=None, help="default: the preset's")
    p.add_argument("--update-rule", choices=("paper", "output"), default=None,
                   help="HN-PPO's update rule (default: the preset's; see run_cl --help)")
    p.add_argument("--chunk-size", type=int, default=None,
                   help="HN-PPO: a chunked (compact) hypernetwork of this chunk size, under the paper rule with the "
                        "torch init, the drawn start and the paper protocol (run_cl --chunk-size)")
    p.add_argument("--hypernet-hidden", default=None, help="HN-PPO: the hypernetwork's hidden widths, e.g. 64,64")
    p.add_argument("--own-log-std", action="store_true",
                   help="HN-PPO, paper rule: a log std of the task's own (run_cl --own-log-std)")
    p.add_argument("--task-heads", action="store_true",
                   help="HN-PPO, paper rule: a stored actor mean layer per task (run_cl --task-heads)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats per figure (medians)")
    p.add_argument("--seeds", type=int, default=3, help="seeds of the vmapped run compared with 1 seed (default 3)")
    p.add_argument("--brax-steps", type=int, default=DEFAULT_BRAX_STEPS,
                   help="env steps of the peer comparison, for brax's PPO and ours (rounded up to whole chunks)")
    p.add_argument("--brax-lr", type=float, default=3e-4, help="brax PPO's learning rate")
    p.add_argument("--no-brax", action="store_true", help="skip the brax peer (its keys are then null)")
    p.add_argument("--backend", choices=("auto", "mjx", "mujoco"), default="auto",
                   help="physics: auto = MuJoCo C on CPU (via the callback), MJX elsewhere")
    p.add_argument("--threads", type=int, default=0, help="MuJoCo C threads (0: all cores)")
    return p


HN_METHOD_NAMES = ("hnppo-fresh", "hnppo", "hnppo-fc", "hnppo-fc-beta0")


def _run_cl_config(args, parser, method, peer=False):
    """The TrainConfig run_cl builds for these flags (run_cl's parser and build_config; errors via ``parser``).

    The budget is one chunk per task (``--updates-per-task eval_every``): the benchmark sets its own budgets,
    and the chunk program does not depend on them (TrainConfig.program_key drops them)."""
    pre = PRESETS[args.preset]
    eval_every = pre.eval_every if args.eval_every is None else args.eval_every
    argv = ["--method", method, "--out", "bench-train-unused", "--preset", args.preset, "--backend", args.backend,
            "--threads", str(args.threads), "--updates-per-task", str(eval_every)]
    for name in ("num_envs", "rollout_steps", "epochs", "minibatches", "eval_every", "eval_worlds"):
        v = getattr(args, name)
        if v is not None:
            argv += ["--" + name.replace("_", "-"), str(v)]
    if method in HN_METHOD_NAMES and (args.chunk_size or args.hypernet_hidden):
        if args.chunk_size:
            argv += ["--chunk-size", str(args.chunk_size), "--update-rule", "paper", "--hnet-init", "torch",
                     "--task-start", "drawn", "--protocol", "paper", "--lr", "2e-6", "--adam-flavor", "optax"]
        if args.hypernet_hidden:
            argv += ["--hypernet-hidden", args.hypernet_hidden]
    if not peer:  # run_cl's own check rejects them for a method other than HN-PPO's
        argv += ["--own-log-std"] * args.own_log_std + ["--task-heads"] * args.task_heads
    if args.update_rule is not None and method in HN_METHOD_NAMES and not args.chunk_size:
        argv += ["--update-rule", args.update_rule]
        if args.update_rule == "paper" and PRESETS[args.preset].hnppo_update_rule == "output":
            # the paper rule with the preset's previous optimizer (the output rule's lr is PPO's)
            argv += ["--lr", "2e-6", "--adam-flavor", "optax", "--hnet-init", "torch"]
    return run_cl.build_config(run_cl.build_parser().parse_args(argv), parser)


def brax_batch_shape(num_envs: int, rollout_steps: int, minibatches: int) -> dict:
    """brax PPO's (unroll_length, batch_size, num_minibatches) with our update's env steps and minibatches.

    brax collects ``batch_size * num_minibatches`` trajectories of ``unroll_length`` steps per training step,
    ``num_envs`` at a time. Ours: ``num_envs * rollout_steps`` steps in ``minibatches`` minibatches. The
    largest ``unroll_length`` dividing ``rollout_steps`` whose trajectory count splits into ``minibatches``
    (``unroll_length = rollout_steps`` whenever ``minibatches`` divides ``num_envs``).
    """
    for unroll in sorted((u for u in range(1, rollout_steps + 1) if rollout_steps % u == 0), reverse=True):
        trajectories = num_envs * (rollout_steps // unroll)
        if trajectories % minibatches == 0:
            return {"unroll_length": unroll, "batch_size": trajectories // minibatches, "num_minibatches": minibatches}
    raise ValueError("unreachable: unroll_length 1 always fits")  # TrainConfig: minibatches divides the batch


def parse(argv=None, parser=None):
    """Arguments and both configs (the benchmarked method's and the PPO peer's); every problem is a
    parser.error, before anything is compiled. ``parser``: :func:`build_parser`'s, or one a probe extended
    with flags of its own."""
    parser = build_parser() if parser is None else parser
    args = parser.parse_args(argv)
    if args.preset not in PRESETS:
        parser.error(f"unknown preset {args.preset!r}; choose one of {', '.join(PRESETS)}")
    if args.method not in run_cl.METHOD_CHOICES:
        parser.error(f"unknown method {args.method!r}; choose one of {', '.join(run_cl.METHOD_CHOICES)}")
    for name in ("num_envs", "rollout_steps", "epochs", "minibatches", "eval_every", "eval_worlds", "repeats",
                 "seeds", "brax_steps"):
        v = getattr(args, name)
        if v is not None and v < 1:
            parser.error(f"--{name.replace('_', '-')} must be positive, got {v}")
    if args.seeds < 2:
        parser.error(f"--seeds must be >= 2 (it is compared with 1 seed), got {args.seeds}")
    if args.seeds > len(SEEDS_N):
        parser.error(f"--seeds must be <= {len(SEEDS_N)}, got {args.seeds}")
    if not args.brax_lr > 0:
        parser.error(f"--brax-lr must be > 0, got {args.brax_lr}")
    if args.threads < 0:
        parser.error(f"--threads must be >= 0, got {args.threads}")
    config = _run_cl_config(args, parser, args.method)
    peer_config = _run_cl_config(args, parser, "ppo", peer=True)
    return args, config, peer_config


# --------------------------------------------------------------------------------------------- helpers


class _CompileLog:
    """jax.monitoring listener (registered once per process): compile events while ``on``."""

    def __init__(self):
        self.on = False
        self.events: list[tuple[str, float, str]] = []

    def __call__(self, name, duration, **kw):
        if self.on and name in COMPILE_EVENTS:
            self.events.append((name, float(duration), str(kw.get("fun_name", ""))))

    def start(self):
        self.events = []
        self.on = True

    def stop(self):
        self.on = False
        return list(self.events)


@functools.lru_cache(maxsize=None)
def _compile_log() -> _CompileLog:
    import jax

    log = _CompileLog()
    jax.monitoring.register_event_duration_secs_listener(log)
    return log


def _block(tree):
    import jax

    return jax.block_until_ready(tree)


def _timed(fn, *a):
    t0 = time.perf_counter()
    out = _block(fn(*a))
    return out, time.perf_counter() - t0


def _median(xs):
    return statistics.median(xs)


def _r(x, nd=4):
    return None if x is None else round(float(x), nd)


def _split_programs(config, env):
    """The trainer's update in its two pieces (hnppo_jax.train.make_update's), each jitted and vmapped over
    seeds: ``rollout(carry, slot, task_id) -> (carry, traj, critic)`` (make_rollout with the slot's actor and
    critic, held fixed) and ``learn(agent_state, traj, critic, key) -> (agent_state, metrics)`` (make_learn:
    the bootstrap values, GAE, advantage normalization and the agent's minibatch steps)."""
    import jax

    from hnppo_jax import train

    agent = train.make_agent(config)
    trainer_rollout = train.make_rollout(config, env)

    def rollout(carry, slot, task_id):
        actor, critic = agent.params(carry.agent, slot)
        carry, traj = trainer_rollout(carry, actor, critic, task_id)
        return carry, traj, critic

    return jax.jit(jax.vmap(rollout, in_axes=(0, None, None))), jax.jit(jax.vmap(train.make_learn(config)))


def _update_program(config, env):
    """One whole update (``hnppo_jax.train.make_update``: the rollout and the learn in one program, as the
    chunk's scan body runs them), jitted and vmapped over seeds as the chunk is: with the two pieces apart
    and the chunk, it says whether the chunk's overhead over its pieces comes from joining them in one
    program or from the scan over updates."""
    import jax

    from hnppo_jax import train

    return jax.jit(jax.vmap(train.make_update(config, env), in_axes=(0, None, None)))


def _learn_pieces(config, traj, critic, key, repeats):
    """Seconds of the update's two pieces before its minibatch steps, each its own jitted program vmapped
    over seeds as the update is: ``train.rollout_batch`` (GAE and the flat batch) and the ``epochs``
    shuffles of ``train.epoch_minibatches`` (medians of ``repeats`` calls after a warm-up)."""
    import jax

    from hnppo_jax import train

    batch_program = jax.jit(jax.vmap(lambda t, c: train.rollout_batch(config, t, c)))

    def shuffles(batch, k):
        return jax.lax.scan(lambda k, _: train.epoch_minibatches(config, batch, k), k, None, length=config.epochs)[1]

    shuffle_program = jax.jit(jax.vmap(shuffles))
    batch = _block(batch_program(traj, critic))
    _block(shuffle_program(batch, key))
    batch_t = [_timed(batch_program, traj, critic)[1] for _ in range(repeats)]
    shuffle_t = [_timed(shuffle_program, batch, key)[1] for _ in range(repeats)]
    return _median(batch_t), _median(shuffle_t)


def _learn_head_per_step(config):
    """make_learn with the output rule's head written at every minibatch step (``hnppo.make_update_step``,
    the trainer's path before the head session), jitted and vmapped as :func:`_split_programs`' learn."""
    import jax

    from hnppo_jax import train
    from hnppo_jax.hnppo import make_update_step

    agent = train.make_agent(config)
    per_step = train.Agent(agent.init, agent.begin, agent.params, make_update_step(config.hnppo))  # open/close: identity
    return jax.jit(jax.vmap(train.make_learn(config, per_step)))


class _Study:
    """The study's programs for one config (fresh instances of hnppo_jax.study's builders, nothing shared
    with its caches but the env) and its per-task start, as hnppo_jax.study.run_study does it; separate so
    that compile time and each phase can be timed on their own."""

    def __init__(self, config):
        self.config = config
        self.progs = study_lib.agent_programs.__wrapped__(config)
        self.chunk = study_lib.chunk_program.__wrapped__(config.program_key())
        self.reset_envs = study_lib.reset_program.__wrapped__(config.env, config.num_envs)
        self.evaluate = study_lib.eval_program.__wrapped__(config.env, config.eval_worlds, config.eval_seed)

    def init(self, seeds):
        import jax.numpy as jnp

        seeds_arr = jnp.asarray(seeds, jnp.uint32)
        return seeds_arr, self.progs["init"](seeds_arr)

    def begin(self, seeds_arr, agents, pos, task):
        carry, slot = study_lib.begin_task(self.config, self.progs, self.reset_envs, seeds_arr, agents, pos, task)
        return _block(carry), slot

    def iteration(self, carry, slot, task):
        """One run_cl chunk: ``(carry, chunk_s, eval_s)`` (eval_s: per-slot actor + held-out evaluation)."""
        import jax

        t0 = time.perf_counter()
        carry, m = self.chunk(carry, slot, task)
        _block((carry, m))
        t1 = time.perf_counter()
        actor = self.progs["actor"](carry.agent, slot)
        jax.device_get(self.evaluate(actor, task))
        jax.device_get(m)
        return carry, t1 - t0, time.perf_counter() - t1


def _compile_counts(events, names):
    """Backend compilations per program name (events' fun_name is 'jit(<python name>)')."""
    out = {}
    for key, fun in names.items():
        out[key] = sum(1 for e, _, f in events if e == BACKEND_COMPILE and f == f"jit({fun})")
    return out


# --------------------------------------------------------------------------------------------- phases


def phase_study(config, repeats, log):
    """Six tasks at positions 0..5 through run_cl's programs; counts and times every compilation."""
    import jax

    study = _Study(config)
    clog = _compile_log()
    steps_chunk = config.eval_every * config.batch_size
    clog.start()
    t_start = time.perf_counter()
    seeds_arr, agents = study.init(SEEDS_1)
    by_task, chunk_t0, eval_t0, states = {}, [], [], {}
    for pos, task in enumerate(range(NUM_TASKS)):
        carry, slot = study.begin(seeds_arr, agents, pos, task)
        if pos == 0:  # ahead of time (the jitted programs' calls reuse these executables): no timed compile
            study.chunk.lower(carry, slot, task).compile()
            study.progs["actor"].lower(carry.agent, slot).compile()
            actor_shape = jax.eval_shape(study.progs["actor"], carry.agent, slot)
            study.evaluate.lower(actor_shape, task).compile()
        n = repeats if pos == 0 else 1
        times = []
        for _ in range(n):
            carry, c_s, e_s = study.iteration(carry, slot, task)
            times.append(c_s + e_s)
            if pos == 0:
                chunk_t0.append(c_s)
                eval_t0.append(e_s)
        by_task[task] = steps_chunk / _median(times)
        log(f"  task {task} (slot {slot}): {by_task[task]:9.0f} policy steps/s incl. updates and evaluation "
            f"({_median(times):.2f} s per chunk of {config.eval_every} updates)")
        if pos == 0:
            states["carry_task0"] = carry
        agents = carry.agent
    wall = time.perf_counter() - t_start
    events = clog.stop()
    states["agents_task5"] = agents
    chunk_fun = "train_chunk"
    names = {"chunk": chunk_fun, "begin": "begin", "reset": "reset_envs", "evaluate": "evaluate"}
    counts = _compile_counts(events, names)
    cache = {"chunk": study.chunk._cache_size(), "begin": study.progs["begin"]._cache_size(),
             "reset": study.reset_envs._cache_size(), "actor": study.progs["actor"]._cache_size(),
             "evaluate": study.evaluate._cache_size(), "keys": study.progs["keys"]._cache_size(),
             "init": study.progs["init"]._cache_size()}
    compile_s = sum(d for _, d, _ in events)
    chunk_compile_s = sum(d for _, d, f in events if f in (chunk_fun, f"jit({chunk_fun})"))
    res = {
        "study": study, "states": states,
        "train_policy_steps_per_s": by_task[0],  # median over task 0's chunk + actor + evaluation times
        "train_policy_steps_per_s_by_task": {str(k): _r(v, 1) for k, v in by_task.items()},
        "chunk_s": _median(chunk_t0), "eval_s": _median(eval_t0),
        "compiles_for_six_tasks": counts["chunk"],
        "compiles_by_program": counts,
        "jit_cache_sizes": cache,
        "backend_compiles_six_tasks": sum(1 for e, _, _ in events if e == BACKEND_COMPILE),
        "compile_s": compile_s, "compile_chunk_s": chunk_compile_s, "six_task_wall_s": wall,
    }
    log(f"  compiles: {counts} (jit caches {cache}); compile time {compile_s:.1f} s "
        f"(chunk {chunk_compile_s:.1f} s); six-task phase {wall:.1f} s")
    return res


def phase_split(config, study_res, repeats, log):
    """Rollout alone, update alone (task 0 and, for HN-PPO, task 5), evaluation from the study."""
    rollout, update = _split_programs(config, study_lib.get_env(config.env))
    whole = _update_program(config, study_lib.get_env(config.env))
    carry = study_res["states"]["carry_task0"]
    slot0 = 0
    _block(whole(carry, slot0, 0))  # compile + warm-up (from the task-0 carry; the rollout below moves on)
    carry, traj, critic = _block(rollout(carry, slot0, 0))  # compile + warm-up
    agent0 = carry.agent
    hn_regularized = config.is_hn and config.method != "hnppo-fresh"
    agent5 = study_res["states"]["agents_task5"] if hn_regularized else None
    if agent5 is not None:
        assert int(agent5.task_id[0]) == NUM_TASKS - 1 and int(agent5.target_mask[0].sum()) == NUM_TASKS - 1
    # The learn key: the trainer's is split from carry.key; any key costs the same.
    _block(update(agent0, traj, critic, carry.key))  # compile + warm-up
    if agent5 is not None:
        _block(update(agent5, traj, critic, carry.key))
    legacy, legacy_agent = None, agent5 if agent5 is not None else agent0
    if config.is_hn and config.hnppo.update_rule == "output":
        legacy = _learn_head_per_step(config)
        _block(legacy(legacy_agent, traj, critic, carry.key))
    chunk = study_res["study"].chunk  # compiled in phase 1
    from experiments.bench import env as bench_env

    on_cpu = config.env.resolved_backend() == "mujoco"
    backend = None
    if on_cpu:
        # The env alone, timed in the loop with the rollout, so that rollout_over_cpu_backend is one load's
        # ratio (cpu_limits' figure is timed after the loop; docs/BENCHMARKS.md, "The trainer's rollout
        # against the env, in one loop").
        backend = bench_env.backend_program(study_lib.get_env(config.env), config.num_envs, config.rollout_steps)
        _block(backend[0](*backend[1:]))
    roll_t, up0_t, up5_t, legacy_t, whole_t, chunk_t, backend_t = [], [], [], [], [], [], []
    for r in range(repeats):
        # The chunk and the whole update are timed in the same loop as the pieces (their outputs dropped: the
        # pieces go on from carry), so that the overhead compares figures taken under one load: on a shared
        # VM, a chunk timed minutes away from the pieces once showed 22% that was not there.
        chunk_t.append(_timed(chunk, carry, slot0, 0)[1] / config.eval_every)
        whole_t.append(_timed(whole, carry, slot0, 0)[1])
        (carry, traj, critic), dt = _timed(rollout, carry, slot0, 0)
        roll_t.append(dt)
        if backend is not None:
            backend_t.append(_timed(*backend)[1])
        # Task 0 and task 5 alternate which goes first (the same program; only the agent state differs).
        order = ((agent0, up0_t), (agent5, up5_t)) if r % 2 == 0 else ((agent5, up5_t), (agent0, up0_t))
        for agent_state, times in order:
            if agent_state is not None:
                times.append(_timed(update, agent_state, traj, critic, carry.key)[1])
        if legacy is not None:
            legacy_t.append(_timed(legacy, legacy_agent, traj, critic, carry.key)[1])
    rollout_s, update_s = _median(roll_t), _median(up0_t)
    batch_s, shuffle_s = _learn_pieces(config, traj, critic, carry.key, repeats)
    eval_s_per_update = study_res["eval_s"] / config.eval_every
    limits = {"cpu_backend": None, "raw": None}
    if on_cpu:
        limits = bench_env.cpu_limits(study_lib.get_env(config.env), config.num_envs, config.rollout_steps,
                                      repeats, per_step_calls=False)
    total = rollout_s + update_s + eval_s_per_update
    res = {
        "env_policy_steps_per_s": config.batch_size / rollout_s,
        "cpu_backend_policy_steps_per_s": limits["cpu_backend"], "raw_mujoco_policy_steps_per_s": limits["raw"],
        # the env alone timed beside the rollout (cpu_limits' own cpu_backend figure is timed after the loop)
        "cpu_backend_in_loop_policy_steps_per_s": config.batch_size / _median(backend_t) if backend_t else None,
        "rollout_s": rollout_s, "update_s": update_s, "eval_s_per_update": eval_s_per_update,
        "iteration_s": total,
        "rollout_frac": rollout_s / total, "update_frac": update_s / total, "eval_frac": eval_s_per_update / total,
        "chunk_s_per_update": _median(chunk_t),
        "update_s_task0": update_s,
        # the update's pieces (task 0): the flat batch with GAE, the epochs' shuffles, and the rest (the steps)
        "learn_batch_s": batch_s, "learn_shuffle_s": shuffle_s,
        "learn_steps_s": update_s - batch_s - shuffle_s,
        "update_s_task5": _median(up5_t) if up5_t else None,
        "update_cost_task5_over_task0": (_median(up5_t) / update_s) if up5_t else None,
        # the output rule's update with the head written at every minibatch step (before the head session),
        # at task 5 when there is one: the same program and inputs as update_s_task5 otherwise
        "update_s_head_per_step": _median(legacy_t) if legacy_t else None,
    }
    up_ref = res["update_s_task5"] if up5_t else update_s
    res["head_per_step_over_session"] = res["update_s_head_per_step"] / up_ref if legacy_t else None
    res["overhead_s_per_update"] = res["chunk_s_per_update"] - rollout_s - update_s
    # Training over the env with both taken from the same carry in this loop: the study phase's chunks run
    # from a task's start, and the physics' cost moves with the policy (docs/BENCHMARKS.md, "The epoch
    # permutation, training against the env from one state, and the study's floor").
    res["train_over_env_in_loop"] = rollout_s / (res["chunk_s_per_update"] + eval_s_per_update)
    # the overhead in two: joining rollout and learn in one program, and the scan over eval_every updates
    res["update_program_s"] = _median(whole_t)
    res["update_program_over_pieces"] = res["update_program_s"] / (rollout_s + update_s)
    res["chunk_over_update_program"] = res["chunk_s_per_update"] / res["update_program_s"]
    if limits["raw"]:
        log(f"  the limit at this batch: the env alone (CPU backend, random actions) {limits['cpu_backend']:.0f} "
            f"policy steps/s, raw MuJoCo C {limits['raw']:.0f}; the trainer's rollout "
            f"{res['env_policy_steps_per_s'] / res['cpu_backend_in_loop_policy_steps_per_s']:.2f}x the env alone "
            f"timed beside it ({res['cpu_backend_in_loop_policy_steps_per_s']:.0f})")
    log(f"  per update: rollout {rollout_s:.3f} s ({res['rollout_frac']:.0%}), update {update_s:.3f} s "
        f"({res['update_frac']:.0%}), evaluation {eval_s_per_update:.3f} s ({res['eval_frac']:.0%}); the chunk "
        f"takes {res['chunk_s_per_update']:.3f} s per update (overhead {res['overhead_s_per_update']:+.3f} s); "
        f"with the evaluation, the rollout over the chunk {res['train_over_env_in_loop']:.2f}")
    log(f"  one update as one program (rollout and learn joined, no scan over updates) {res['update_program_s']:.3f} s: "
        f"{res['update_program_over_pieces']:.2f}x its pieces apart; the chunk per update "
        f"{res['chunk_over_update_program']:.2f}x it")
    log(f"  the update's pieces: the batch with GAE {batch_s:.3f} s, the {config.epochs} epochs' shuffles "
        f"{shuffle_s:.3f} s, the {config.epochs * config.minibatches} minibatch steps {res['learn_steps_s']:.3f} s")
    if legacy_t:
        log(f"  the same update writing the head at every minibatch step: {res['update_s_head_per_step']:.3f} s "
            f"({res['head_per_step_over_session']:.2f}x the head session's)")
    if up5_t:
        log(f"  update at task 5 {res['update_s_task5']:.3f} s vs task 0 {update_s:.3f} s: "
            f"{res['update_cost_task5_over_task0']:.2f}x")
    return res


def phase_seeds(config, study_res, n_seeds, repeats, log):
    """run_cl's chunk on ``n_seeds`` seeds (one more compile: a new batch shape) vs 1 seed. The seeds'
    task-0 carries come from the 1-seed programs and are stacked (what run_cl's seed-vmapped start gives)."""
    import jax
    import jax.numpy as jnp

    study = study_res["study"]
    clog = _compile_log()
    carries = []
    for seed in SEEDS_N[:n_seeds]:
        seeds_arr, agents = study.init((seed,))
        carry, slot = study.begin(seeds_arr, agents, 0, 0)
        carries.append(carry)
    carry = _block(jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *carries))
    clog.start()
    study.chunk.lower(carry, slot, 0).compile()
    compile_s = sum(d for _, d, _ in clog.events)
    # The 1-seed chunk (its program compiled in phase 1; the first seed's carry) alternates with the n-seed
    # one, so that their ratio is taken under one load. Both start from their task-0 carries at every call
    # (outputs dropped): the physics' cost moves with the policy, so a carry that went on would compare a
    # trained policy's steps with an untrained one's.
    times, times_1 = [], []
    for _ in range(repeats):
        times_1.append(_timed(study.chunk, carries[0], slot, 0)[1])
        times.append(_timed(study.chunk, carry, slot, 0)[1])
    events = clog.stop()
    chunk_n, chunk_1 = _median(times), _median(times_1)
    ratio = chunk_n / chunk_1
    log(f"  chunk: {n_seeds} seeds {chunk_n:.2f} s vs 1 seed {chunk_1:.2f} s: {ratio:.2f}x "
        f"(compile for {n_seeds} seeds {compile_s:.1f} s)")
    return {"seeds_vmapped": n_seeds, "chunk_s_1_seed": chunk_1, "chunk_s_n_seeds": chunk_n,
            "wall_n_seeds_over_1": ratio, "wall_3_seeds_over_1": ratio if n_seeds == 3 else None,
            "compile_n_seeds_s": compile_s,
            "compiles_n_seeds": sum(1 for e, _, f in events if e == BACKEND_COMPILE and f == "jit(train_chunk)")}


def machine_copy_gbps(n_floats: int = 1 << 26, repeats: int = 5) -> float:
    """The machine's memory bandwidth as a numpy copy of ``n_floats`` float32 (256 MB by default) moves it:
    (bytes read + bytes written) / time, median of ``repeats``."""
    import numpy as np

    src = np.ones(n_floats, np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)  # touch the pages before timing
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        times.append(time.perf_counter() - t0)
    return 2 * src.nbytes / _median(times) / 1e9


def step_traffic_bytes(fn, *args) -> dict:
    """The bytes a step moves, counted from its jaxpr (``jax.make_jaxpr(fn)(*args)``) two ways:

    - ``passes``: every top-level equation reads its operands and writes its results once (a pass over
      each array the algorithm names: the gradient, the clip, each Adam, the guard's select...; a nested
      jitted call counts as one pass). The count issue 13 asks for; its floor assumes no fusion across passes.
    - ``read`` / ``write`` / ``total``: every input the step uses, read once, and every output it computes,
      written once (an input passed straight through to an output moves nothing: jit keeps the buffer).
      The floor of a perfectly fused, in-place step.
    """
    import jax

    jaxpr = jax.make_jaxpr(fn)(*args).jaxpr
    is_var = lambda v: hasattr(v, "aval") and not hasattr(v, "val")  # noqa: E731  (literals are not arrays)
    nbytes = lambda v: math.prod(v.aval.shape) * v.aval.dtype.itemsize  # noqa: E731
    used, passes = set(), 0
    for eqn in jaxpr.eqns:
        ins = [v for v in eqn.invars if is_var(v)]
        used.update(id(v) for v in ins)
        passes += sum(nbytes(v) for v in ins) + sum(nbytes(v) for v in eqn.outvars if is_var(v))
    invar_ids = {id(v) for v in jaxpr.invars}
    read = sum(nbytes(v) for v in jaxpr.invars if id(v) in used)
    write = sum(nbytes(v) for v in jaxpr.outvars if is_var(v) and id(v) not in invar_ids)
    return {"read": read, "write": write, "total": read + write, "passes": passes}


def held_state(config, task: int):
    """HN-PPO's state at task position ``task`` with every earlier task started and held (their slots in
    the regularizer), as a study leaves it: what a step at that task costs does not depend on training."""
    import jax

    from hnppo_jax import hnppo

    hc = config.hnppo
    state = hnppo.hnppo_init(jax.random.PRNGKey(0), hc)
    for t in range(task + 1):
        state = hnppo.start_task(state, t, jax.random.PRNGKey(t + 1), hc)
    return state


def _synthetic_minibatch(config, key):
    """A minibatch of the trainer's shape (``batch_size / minibatches`` samples) with finite values: a
    step's cost does not depend on them."""
    import jax

    from hnppo_jax.ppo import PPOBatch

    n = config.batch_size // config.minibatches
    spec = config.hnppo.network if config.is_hn else config.ppo.network
    ks = jax.random.split(key, 6)
    return PPOBatch(obs=jax.random.normal(ks[0], (n, spec.obs_dim)), actions=jax.random.normal(ks[1], (n, spec.action_dim)),
                    old_log_probs=jax.random.normal(ks[2], (n,)) - 8.0, old_values=jax.random.normal(ks[3], (n,)),
                    advantages=jax.random.normal(ks[4], (n,)), returns=jax.random.normal(ks[5], (n,)))


def _time_scanned_steps(*calls, repeats, steps=16):
    """Per ``(step, args)`` in ``calls``: the median over ``repeats`` of one step's time when ``steps`` of
    them run in a ``lax.scan`` (as the trainer's epochs x minibatches do), the state donated to the call.
    The calls' repeats alternate (A, B, A, B, ...), so that a ratio between two of them is taken under the
    same load on a shared machine. Why not back-to-back jitted calls: without donation each call copies
    every state buffer it passes through (for HN-PPO the whole 29 MB hypernetwork, though a step leaves it
    untouched), which the trainer's scan never does."""
    import jax

    def compiled(step, args):
        def run(state, *rest):
            return jax.lax.scan(lambda c, _: (step(c, *rest)[0], None), state, None, length=steps)[0]

        scanned = jax.jit(run, donate_argnums=0)
        state = jax.tree_util.tree_map(lambda x: x.copy(), args[0])  # the caller's state stays valid
        state = scanned(state, *args[1:])
        _block(state)  # compile
        return scanned, state

    runs = [compiled(step, args) for step, args in calls]
    times = [[] for _ in calls]
    for _ in range(repeats):
        for i, ((step, args), (scanned, state)) in enumerate(zip(calls, runs)):
            t0 = time.perf_counter()
            state = scanned(state, *args[1:])
            _block(state)
            times[i].append((time.perf_counter() - t0) / steps)
            runs[i] = (scanned, state)
    return [_median(t) for t in times]


def paper_step_variants(config) -> dict:
    """The paper rule's step without its lookahead (the regularizer's gradient at theta) and without its
    regularizer (beta = 0), as configs: the parts the step phase times beside the step (and
    ``experiments.probes.step_kernels`` counts)."""
    change = lambda **kw: dataclasses.replace(config, hnppo=dataclasses.replace(config.hnppo, **kw))  # noqa: E731
    return {"no_lookahead": change(lookahead=False), "no_regularizer": change(beta=0.0)}


def phase_step(config, peer_config, study_res, repeats, log):
    """One minibatch step of the agent (issue 13), at task 5 for HN-PPO (five earlier tasks held): its time,
    the bytes it must move (:func:`step_traffic_bytes`), the machine's copy bandwidth measured here, and
    their ratio ``update_step_over_floor``; and PPO's own step on the same minibatch shape
    (``update_step_over_ppo``). For the output rule the step is the trainer's (``Agent.update`` inside an
    open head session, the head written once per rollout); ``update_step_ms_head_per_step`` is the same
    step writing the head every time (``hnppo.make_update_step``: the trainer's path before the session)."""
    import jax

    from hnppo_jax import train
    from hnppo_jax.hnppo import make_update_step

    one = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # noqa: E731  (1-seed batch -> unbatched)
    hn_regularized = config.is_hn and config.method != "hnppo-fresh"
    state = one(study_res["states"]["agents_task5"] if hn_regularized else study_res["states"]["carry_task0"].agent)
    batch = _synthetic_minibatch(config, jax.random.PRNGKey(0))
    agent = train.make_agent(config)
    working = jax.jit(agent.open)(state)
    ppo_agent = train.make_agent(peer_config)
    ppo_state = jax.jit(ppo_agent.init)(jax.random.PRNGKey(0))
    # The agent's step and PPO's alternate, so their ratio is taken under one load; a step is cheap to time,
    # so it gets at least 9 repeats.
    step_repeats = max(repeats, 9)
    calls = [(agent.update, (working, batch)), (ppo_agent.update, (ppo_agent.open(ppo_state), batch))]
    # The paper rule's step without its lookahead (the regularizer's gradient at theta) and without its
    # regularizer (beta = 0), in the same alternation: where the step's time over PPO's goes.
    parts = hn_regularized and config.hnppo.update_rule == "paper" and config.hnppo.beta > 0
    if parts:
        for variant_config in paper_step_variants(config).values():
            variant = train.make_agent(variant_config)
            calls.append((variant.update, (variant.open(state), batch)))
    step_s, ppo_s, *part_s = _time_scanned_steps(*calls, repeats=step_repeats)
    traffic = step_traffic_bytes(agent.update, working, batch)
    gbps = machine_copy_gbps()
    floor_s = traffic["passes"] / (gbps * 1e9)
    fused_floor_s = traffic["total"] / (gbps * 1e9)
    res = {"update_step_ms": step_s * 1e3, "update_step_bytes": traffic["passes"],
           "update_step_min_bytes": traffic["total"], "machine_copy_gbps": gbps,
           "update_step_floor_ms": floor_s * 1e3, "update_step_over_floor": step_s / floor_s,
           "update_step_over_fused_floor": step_s / fused_floor_s, "update_step_ms_head_per_step": None}
    if config.is_hn and config.hnppo.update_rule == "output":
        res["update_step_ms_head_per_step"] = 1e3 * _time_scanned_steps((make_update_step(config.hnppo),
                                                                         (state, batch)), repeats=step_repeats)[0]
    res["ppo_update_step_ms"] = 1e3 * ppo_s
    res["update_step_over_ppo"] = res["update_step_ms"] / res["ppo_update_step_ms"]
    res["update_step_no_lookahead_over_ppo"] = part_s[0] / ppo_s if parts else None
    res["update_step_no_regularizer_over_ppo"] = part_s[1] / ppo_s if parts else None
    log(f"  minibatch step {res['update_step_ms']:.2f} ms; its passes move {traffic['passes'] / 1e6:.2f} MB "
        f"(inputs read and outputs written once: {traffic['total'] / 1e6:.2f} MB); copy bandwidth {gbps:.1f} GB/s; "
        f"floor {res['update_step_floor_ms']:.3f} ms: {res['update_step_over_floor']:.2f}x the floor "
        f"({res['update_step_over_fused_floor']:.1f}x the fused floor); PPO's step "
        f"{res['ppo_update_step_ms']:.2f} ms ({res['update_step_over_ppo']:.2f}x)"
        + ("" if res["update_step_ms_head_per_step"] is None else
           f"; writing the head at every step {res['update_step_ms_head_per_step']:.2f} ms")
        + ("" if not parts else
           f"; without the lookahead {res['update_step_no_lookahead_over_ppo']:.2f}x PPO's, without the "
           f"regularizer {res['update_step_no_regularizer_over_ppo']:.2f}x"))
    return res


def _success(env_config, n_worlds, eval_seed, act, params):
    """Task-0 success of ``act(params, obs)`` on the held-out worlds (hnppo_jax.evaluate's loop)."""
    import jax

    from hnppo_jax.evaluate import make_evaluate

    evaluate = make_evaluate(env_config, n_worlds, eval_seed, study_lib.get_env(env_config), policy=act)
    return float(jax.device_get(jax.jit(evaluate)(params, 0)["success"]))


def _ours_ppo(peer_config, n_chunks, log):
    """Our plain PPO on task 0 for ``n_chunks`` chunks (no periodic evaluation): env steps/s over the chunks
    during which nothing compiled, and the final actor's success."""
    import jax

    from hnppo_jax.evaluate import gaussian_mean_policy

    study = _Study(peer_config)
    seeds_arr, agents = study.init(SEEDS_1)
    carry, slot = study.begin(seeds_arr, agents, 0, 0)
    study.chunk.lower(carry, slot, 0).compile()
    clog = _compile_log()
    times = []
    for _ in range(n_chunks):
        clog.start()
        t0 = time.perf_counter()
        carry, m = study.chunk(carry, slot, 0)
        _block((carry, m))
        if not clog.stop():  # the same rule as brax's side: chunks during which nothing compiled
            times.append(time.perf_counter() - t0)
    steps_chunk = peer_config.eval_every * peer_config.batch_size
    rate = steps_chunk * len(times) / sum(times) if times else None
    actor = jax.device_get(jax.tree_util.tree_map(lambda x: x[0], study.progs["actor"](carry.agent, slot)))
    success = _success(peer_config.env, peer_config.eval_worlds, peer_config.eval_seed,
                       gaussian_mean_policy, actor)
    log(f"  ours (PPO): {rate or float('nan'):9.0f} env steps/s over {len(times)} chunks without compilation; "
        f"success {success:.2f} after {steps_chunk * n_chunks} env steps")
    return rate, success


def _brax_ppo(peer_config, shape, n_chunks, lr, log):
    """brax's PPO on task 0; env steps/s from the progress callbacks after the first (which follows the
    compile of brax's training epoch), and the final deterministic policy's success."""
    import jax
    import jax.numpy as jnp
    from brax.training.agents.ppo import networks as brax_networks
    from brax.training.agents.ppo import train as brax_ppo

    from door_mjx.brax_compat import ensure_brax_compat
    from door_mjx.brax_env import BraxDoorEnv

    ensure_brax_compat()
    c = peer_config
    env_config, backend = c.env, c.env.backend
    env = BraxDoorEnv(task=0, config=env_config)
    steps = n_chunks * c.eval_every * c.batch_size
    hidden = c.ppo.network.hidden
    factory = functools.partial(brax_networks.make_ppo_networks, policy_hidden_layer_sizes=hidden,
                                value_hidden_layer_sizes=hidden, activation=jnp.tanh)
    clog = _compile_log()
    marks = []  # (time, env steps, brax's own training/sps of the epoch, compile events so far)

    def progress(num_steps, metrics):
        sps = metrics.get("training/sps")
        marks.append((time.perf_counter(), int(num_steps), None if sps is None else float(sps), len(clog.events)))

    # run_evals=False: brax's own evaluator (training worlds) is not run, so both sides time training only.
    # (It used to fail with the mujoco backend, "mesh should be the same across the entire program", until
    # door_mjx.brax_compat's replicating pmap took brax's axis name 'i'; that is not why it is off.)
    # bootstrap_on_timeout stays off: it needs info["time_out"], which brax's EpisodeWrapper does not set.
    clog.start()
    try:
        make_policy, params, _ = brax_ppo.train(
            environment=env, num_timesteps=steps, episode_length=env_config.episode_length, num_envs=c.num_envs,
            unroll_length=shape["unroll_length"], batch_size=shape["batch_size"],
            num_minibatches=shape["num_minibatches"], num_updates_per_batch=c.epochs, learning_rate=lr,
            entropy_cost=c.ppo.loss.ent_coef, discounting=c.gamma, gae_lambda=c.gae_lambda,
            clipping_epsilon=c.ppo.loss.clip_eps, vf_loss_coefficient=c.ppo.loss.vf_coef,
            max_grad_norm=c.ppo.max_grad_norm, normalize_observations=False,
            network_factory=factory, num_evals=n_chunks + 1, run_evals=False, seed=0, progress_fn=progress)
    finally:
        events = clog.stop()
    if len(marks) != n_chunks or marks[-1][1] != steps:
        raise RuntimeError(f"brax PPO reported {[m[1] for m in marks]} env steps, expected {n_chunks} epochs "
                           f"ending at {steps}")
    # After compile: the intervals between consecutive progress callbacks (one training epoch = one of our
    # chunks each) during which nothing compiled. brax compiles its training epoch at the first call and
    # again at the second (the first call's inputs come from the replicating shim, later ones from the
    # pmap's own outputs), so the first two epochs drop out.
    clean = [(b[0] - a[0], b[1] - a[1], b[2]) for a, b in zip(marks, marks[1:]) if b[3] == a[3]]
    rate = sum(n for _, n, _ in clean) / sum(t for t, _, _ in clean) if clean else None
    sps = [x for _, _, x in clean if x is not None]
    info = {"brax_clean_epochs": len(clean),
            "brax_compiles": sum(1 for e, _, _ in events if e == BACKEND_COMPILE),
            "brax_compile_s": sum(d for _, d, _ in events),
            "brax_reported_sps": _median(sps) if sps else None}
    params = jax.device_get(params)  # plain host arrays: no pmap shardings into our evaluator's program
    key = jax.random.PRNGKey(0)
    success = _success(c.env, c.eval_worlds, c.eval_seed,
                       lambda p, obs: make_policy(p, deterministic=True)(obs, key)[0], params)
    log(f"  brax PPO ({backend}): {rate or float('nan'):9.0f} env steps/s over {len(clean)} epochs without "
        f"compilation (its own training/sps median {info['brax_reported_sps'] or float('nan'):.0f}; "
        f"{info['brax_compiles']} compilations, {info['brax_compile_s']:.1f} s); success {success:.2f} after "
        f"{steps} env steps")
    return rate, success, info


def phase_peer(args, peer_config, log):
    shape = brax_batch_shape(peer_config.num_envs, peer_config.rollout_steps, peer_config.minibatches)
    steps_chunk = peer_config.eval_every * peer_config.batch_size
    n_chunks = max(MIN_PEER_CHUNKS, math.ceil(args.brax_steps / steps_chunk))
    backend = peer_config.env.backend
    res = {"brax_backend": backend, "brax_error": None, "peer_env_steps": n_chunks * steps_chunk, **{
        f"brax_{k}": v for k, v in shape.items()}}
    log(f"  {n_chunks} chunks of {steps_chunk} env steps each side; brax: num_envs {peer_config.num_envs}, "
        f"unroll_length {shape['unroll_length']}, batch_size {shape['batch_size']}, num_minibatches "
        f"{shape['num_minibatches']}, num_updates_per_batch {peer_config.epochs}")
    try:
        b_rate, b_success, b_info = _brax_ppo(peer_config, shape, n_chunks, args.brax_lr, log)
    except Exception as exc:  # noqa: BLE001  (any failure of brax on this backend: fall back to mjx)
        if backend == "mjx":
            raise
        res["brax_error"] = f"{type(exc).__name__}: {str(exc)[:300]}"
        log(f"  brax PPO failed on {backend} ({res['brax_error']}); the peer falls back to mjx on both sides")
        backend = "mjx"
        res["brax_backend"] = backend
        peer_config = dataclasses.replace(peer_config, env=dataclasses.replace(peer_config.env, backend=backend))
        b_rate, b_success, b_info = _brax_ppo(peer_config, shape, n_chunks, args.brax_lr, log)
    o_rate, o_success = _ours_ppo(peer_config, n_chunks, log)
    res.update({"brax_policy_steps_per_s": b_rate, "brax_success": b_success, **b_info,
                "ours_ppo_policy_steps_per_s": o_rate, "ours_ppo_success": o_success,
                "ours_over_brax": o_rate / b_rate if o_rate and b_rate else None})
    return res


# --------------------------------------------------------------------------------------------- main


def run(args, config, peer_config, log=print) -> dict:
    import jax

    dev = jax.devices()[0]
    log(f"device: {dev.device_kind} ({dev.platform}); backend {config.env.backend}; method {config.method} "
        f"({args.method}); preset {args.preset}: {config.num_envs} envs x {config.rollout_steps} steps = "
        f"{config.batch_size} per update, {config.epochs} epochs x {config.minibatches} minibatches, "
        f"evaluation of {config.eval_worlds} worlds every {config.eval_every} updates; {args.repeats} repeats")
    t0 = time.perf_counter()
    el = lambda: f"({time.perf_counter() - t0:.0f} s)"  # noqa: E731
    log(f"[1/4] six-task study (run_cl's programs) {el()}")
    study = phase_study(config, args.repeats, log)
    log(f"[2/4] split of one iteration {el()}")
    split = phase_split(config, study, args.repeats, log)
    log(f"[3/4] {args.seeds} seeds vmapped vs 1 {el()}")
    seeds = phase_seeds(config, study, args.seeds, args.repeats, log)
    log(f"[+] one minibatch step against the memory floor and PPO's step {el()}")
    step = phase_step(config, peer_config, study, args.repeats, log)
    peer = {k: None for k in PEER_KEYS}
    if args.no_brax:
        log(f"[4/4] brax peer skipped (--no-brax) {el()}")
    else:
        log(f"[4/4] peer: brax's PPO against ours (plain PPO), same batch and budget {el()}")
        peer.update(phase_peer(args, peer_config, log))
    train_rate = study["train_policy_steps_per_s"]
    out = {
        "device": dev.device_kind, "platform": dev.platform, "jax": jax.__version__,
        "backend": config.env.backend, "preset": args.preset, "method": args.method,
        "num_envs": config.num_envs, "rollout_steps": config.rollout_steps, "batch": config.batch_size,
        "epochs": config.epochs, "minibatches": config.minibatches, "eval_every": config.eval_every,
        "eval_worlds": config.eval_worlds, "episode_length": config.env.episode_length, "repeats": args.repeats,
        "env_policy_steps_per_s": _r(split["env_policy_steps_per_s"], 1),
        "train_policy_steps_per_s": _r(train_rate, 1),
        "train_over_env": _r(train_rate / split["env_policy_steps_per_s"]),
        "train_over_env_in_loop": _r(split["train_over_env_in_loop"]),
        "cpu_backend_policy_steps_per_s": _r(split["cpu_backend_policy_steps_per_s"], 1),
        "raw_mujoco_policy_steps_per_s": _r(split["raw_mujoco_policy_steps_per_s"], 1),
        "cpu_backend_over_raw": _r(split["cpu_backend_policy_steps_per_s"] / split["raw_mujoco_policy_steps_per_s"])
        if split["raw_mujoco_policy_steps_per_s"] else None,
        "cpu_backend_in_loop_policy_steps_per_s": _r(split["cpu_backend_in_loop_policy_steps_per_s"], 1),
        # the trainer's rollout over the env alone, both timed in one loop
        "rollout_over_cpu_backend": _r(split["env_policy_steps_per_s"] / split["cpu_backend_in_loop_policy_steps_per_s"])
        if split["cpu_backend_in_loop_policy_steps_per_s"] else None,
        "train_policy_steps_per_s_by_task": study["train_policy_steps_per_s_by_task"],
        # the iteration's pieces to the microsecond, so that ratios of them hold at a tiny config too
        "rollout_s": _r(split["rollout_s"], 6), "update_s": _r(split["update_s"], 6),
        # the update's pieces to the microsecond: a small batch's shuffle takes under 0.1 ms on a fast CPU
        "learn_batch_s": _r(split["learn_batch_s"], 6), "learn_shuffle_s": _r(split["learn_shuffle_s"], 6),
        "learn_steps_s": _r(split["learn_steps_s"], 6),
        "eval_s_per_update": _r(split["eval_s_per_update"], 6), "iteration_s": _r(split["iteration_s"], 6),
        "rollout_frac": _r(split["rollout_frac"]), "update_frac": _r(split["update_frac"]),
        "eval_frac": _r(split["eval_frac"]), "chunk_s_per_update": _r(split["chunk_s_per_update"], 6),
        "overhead_s_per_update": _r(split["overhead_s_per_update"]),
        "update_program_s": _r(split["update_program_s"]),
        "update_program_over_pieces": _r(split["update_program_over_pieces"]),
        "chunk_over_update_program": _r(split["chunk_over_update_program"]),
        "compiles_for_six_tasks": study["compiles_for_six_tasks"],
        "compiles_by_program": study["compiles_by_program"], "jit_cache_sizes": study["jit_cache_sizes"],
        "backend_compiles_six_tasks": study["backend_compiles_six_tasks"],
        "compile_s": _r(study["compile_s"], 2), "compile_chunk_s": _r(study["compile_chunk_s"], 2),
        "six_task_wall_s": _r(study["six_task_wall_s"], 2),
        "update_s_task0": _r(split["update_s_task0"]), "update_s_task5": _r(split["update_s_task5"]),
        "update_cost_task5_over_task0": _r(split["update_cost_task5_over_task0"]),
        "update_s_head_per_step": _r(split["update_s_head_per_step"]),
        "head_per_step_over_session": _r(split["head_per_step_over_session"]),
        "seeds_vmapped": seeds["seeds_vmapped"], "chunk_s_1_seed": _r(seeds["chunk_s_1_seed"]),
        "chunk_s_n_seeds": _r(seeds["chunk_s_n_seeds"]), "wall_n_seeds_over_1": _r(seeds["wall_n_seeds_over_1"]),
        "wall_3_seeds_over_1": _r(seeds["wall_3_seeds_over_1"]), "compile_n_seeds_s": _r(seeds["compile_n_seeds_s"], 2),
        "compiles_n_seeds": seeds["compiles_n_seeds"],
        **{k: (_r(v, 4) if isinstance(v, float) else v) for k, v in step.items()},
        **{k: (_r(v, 4) if isinstance(v, float) else v) for k, v in peer.items()},
    }
    out["targets"] = {k: {"target": f"{op} {v}", "met": None if out[k] is None else
                          bool(out[k] >= v if op == ">=" else out[k] <= v)} for k, (op, v) in TARGETS.items()}
    out["bench_wall_s"] = _r(time.perf_counter() - t0, 1)
    out["machine"] = machine_info()  # a figure names the machine that printed it
    log(f"train {out['train_policy_steps_per_s']} vs env {out['env_policy_steps_per_s']} policy steps/s "
        f"(ratio {out['train_over_env']}); compiles for six tasks {out['compiles_for_six_tasks']} "
        f"({out['compile_s']} s); task 5 / task 0 update {out['update_cost_task5_over_task0']}; "
        f"{args.seeds} seeds / 1 {out['wall_n_seeds_over_1']}; ours / brax {out['ours_over_brax']}")
    print(json.dumps(out), flush=True)
    return out


def main(argv=None) -> dict:
    args, config, peer_config = parse(argv)
    import jax

    # As run_cl: synchronous CPU dispatch (the host waits for every program anyway).
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    return run(args, config, peer_config, functools.partial(print, flush=True))


if __name__ == "__main__":
    main(sys.argv[1:])
