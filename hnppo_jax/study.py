"""A continual-learning study as a library call: ``run_study(config, tasks, seeds, out=None) -> results``.

Seeds are vmapped in one program. Per task: an agent/env start, then ``updates // eval_every`` calls of one
compiled chunk program (``eval_every`` PPO updates), each followed by a held-out evaluation (the learning
curve); after the task, row i of the accuracy matrix R and (with ``out``) a checkpoint
(``checkpoints/after_task_<i>/``, an orbax checkpoint of the agent states, and ``after_task_<i>.progress.json``).
A resumed study ends with the same numbers as an uninterrupted one.

R[i][j] (success on task j after training task i): hnppo / hnppo-fc use the embedding of task min(i, j),
ppo-stored the network it stored for task min(i, j); ppo-finetune the current agent; ppo and hnppo-fresh (a new agent per task) the agent trained on task j
when j <= i and the current agent when j > i (``per_task_eval="own"``), or the current agent (trained on
task i) everywhere (``"current"``, the default: the reading that gives the paper's PPO its REM of 0.29;
with ``own`` these methods cannot forget by construction).

The compiled programs are cached per config (``functools.lru_cache`` on the frozen configs), so a second
study with the same config in one process compiles nothing. ``experiments.run_cl`` is the command-line
parser around :func:`run_study`.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from hnppo_jax.layout import SeedLayout, is_writer, place, seed_program, to_host
from hnppo_jax.timing import StudyClock, format_split, machine_info

PER_TASK_EVAL = ("current", "own")


# --------------------------------------------------------------------------------------------- the record


def study_record(config, tasks, seeds, per_task_eval: str = "current", method: str | None = None,
                 preset: str | None = None) -> dict:
    """The study's identity (written to study.json, compared on resume); JSON-normalized."""
    rec = {"config": dataclasses.asdict(config), "method": method or config.method, "tasks": list(tasks),
           "seeds": list(seeds), "preset": preset, "per_task_eval": per_task_eval,
           "protocol": config.protocol.name}
    return json.loads(json.dumps(rec))


def study_identity(record: dict) -> dict:
    """The part of a study record that decides its numbers.

    The config is rebuilt through the current dataclasses, so a field added after the study was recorded
    takes its default (the rule for new fields: their default is the old behaviour, e.g.
    ``PPOLossConfig.mean_bound_coef = 0``). A plain-PPO method never reads the ``hnppo`` section, so a
    change of HN-PPO's defaults must not orphan a PPO study's checkpoints."""
    from hnppo_jax.train import HN_METHODS

    # Where a branch's first tasks came from (hnppo_jax.branch) changes none of its numbers; the protocol's
    # name is compared through the config's own (a record from before it was one object has none).
    record = {k: v for k, v in record.items() if k not in ("branched_from", "protocol")}
    if not isinstance(record.get("config"), dict):
        return record
    try:
        config = json.loads(json.dumps(dataclasses.asdict(config_from_study(record))))
    except (TypeError, ValueError, KeyError):  # not a config this version can build: compare as written
        config = record["config"]
    # The config's own method: the record's may be a CLI alias (hnppo-fc-beta0 is hnppo-fc at beta 0).
    if config.get("method", record.get("method")) not in HN_METHODS:
        config = {k: v for k, v in config.items() if k != "hnppo"}
    return {**record, "config": config}


def config_from_study(study: dict):
    """The TrainConfig recorded in a study.json (dataclasses rebuilt from their asdict form)."""
    from door_mjx.env import EnvConfig
    from hnppo_jax.hnppo import HNPPOConfig
    from hnppo_jax.ppo_agent import PPOAgentConfig
    from hnppo_jax.protocol import from_legacy, protocol_from_dict
    from hnppo_jax.train import TrainConfig

    cfg = from_legacy(dict(study["config"]))  # a record from before the protocol was one object

    def rebuild(cls, d):
        d = dict(d)
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            v = d[f.name]
            if dataclasses.is_dataclass(f.default) and isinstance(v, dict):
                d[f.name] = rebuild(type(f.default), v)
            elif isinstance(v, list):
                d[f.name] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        return cls(**d)

    return TrainConfig(method=cfg["method"], env=rebuild(EnvConfig, cfg["env"]),
                       hnppo=rebuild(HNPPOConfig, cfg["hnppo"]), ppo=rebuild(PPOAgentConfig, cfg["ppo"]),
                       protocol=protocol_from_dict(cfg["protocol"], cfg["method"]),
                       **{k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.items()
                          if k not in ("method", "env", "hnppo", "ppo", "protocol")})


# --------------------------------------------------------------------------------------------- programs


@functools.lru_cache(maxsize=None)
def get_env(env_config):
    from door_mjx.env import DoorEnv

    return DoorEnv(env_config)


# Every program is vmapped over seeds; ``layout`` (hnppo_jax.layout.SeedLayout, None: one device) shards
# that axis over devices.


@functools.lru_cache(maxsize=None)
def chunk_program(program_key, layout=None):
    from hnppo_jax.train import make_train_chunk

    return seed_program(make_train_chunk(program_key, get_env(program_key.env)), (0, None, None), layout)


@functools.lru_cache(maxsize=None)
def reset_program(env_config, num_envs, layout=None):
    from hnppo_jax.train import TrainConfig, make_reset_envs

    cfg = TrainConfig(method="ppo", env=env_config, num_envs=num_envs, rollout_steps=1, minibatches=1,
                      updates_per_task=1, eval_every=1)
    return seed_program(make_reset_envs(cfg, get_env(env_config)), (0, None), layout)


@functools.lru_cache(maxsize=None)
def eval_program(env_config, n_worlds, eval_seed, stochastic=False, layout=None):
    from hnppo_jax.evaluate import make_evaluate

    return seed_program(make_evaluate(env_config, n_worlds, eval_seed, get_env(env_config), stochastic=stochastic),
                        (0, None), layout)


@functools.lru_cache(maxsize=None)
def finite_guard_program():
    """The jitted :func:`hnppo_jax.guards.keep_finite_per_seed` (one compile per state shape). It has no
    callback, so jit partitions it along the inputs' seed sharding by itself."""
    import jax

    from hnppo_jax.guards import keep_finite_per_seed

    return jax.jit(keep_finite_per_seed)


@functools.lru_cache(maxsize=None)
def agent_programs(config, layout=None, start=None):
    """Small agent-only programs (no env but the transfer gate's): init, task start, per-slot actor, and
    the per-seed fresh reward normalizers. ``start``: the fine-tuning agents' task start (make_agent)."""
    from hnppo_jax import train

    agent = train.make_agent(config, get_env(config.env), start=start)
    init = seed_program(lambda seed: agent.init(train.init_key(train.seed_key(seed))), (0,), layout)
    keys = seed_program(lambda seed, task: train.split_task_key(train.task_key(train.seed_key(seed), task)),
                        (0, None), layout)
    restart_keys = seed_program(lambda seed, task, attempt: train.split_task_key(
        train.restart_key(train.task_key(train.seed_key(seed), task), attempt)), (0, None, None), layout)
    begin = seed_program(agent.begin, (0, None, 0, None), layout)
    begin_from = seed_program(agent.begin, (0, None, 0, None, None), layout)  # a chosen source slot
    actor = seed_program(lambda s, slot: agent.params(s, slot)[0], (0, None), layout)
    reward_norm = seed_program(lambda seed: train.reward_normalizer_init(config.num_envs), (0,), layout)
    return {"init": init, "keys": keys, "restart_keys": restart_keys, "begin": begin, "begin_from": begin_from,
            "actor": actor,
            "reward_norm": reward_norm}



# --------------------------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, agents, actors: dict, progress: dict) -> None:
    """An orbax checkpoint of the agent states and per-task actors (`path/`), then the host-side progress
    (`path.progress.json`, written atomically last: a checkpoint counts only once both exist)."""
    import jax
    import orbax.checkpoint as ocp
    from flax import serialization

    tree = {"agents": serialization.to_state_dict(to_host(agents)),
            "actors": {str(k): serialization.to_state_dict(to_host(v)) for k, v in actors.items()}}
    if not is_writer():  # every process gathered the same values; process 0 writes them
        return
    _checkpointer().save(path.absolute(), tree, force=True)
    tmp = path.with_suffix(".progress.tmp")
    tmp.write_text(json.dumps(progress))
    os.replace(tmp, progress_path(path))


def _checkpointer(reader: bool = False):
    """orbax's PyTree checkpointer; in a multi-process run, one that only this process takes part in (the
    values are whole numpy arrays on every process: process 0 writes them, each process reads them)."""
    import jax
    import orbax.checkpoint as ocp

    if jax.process_count() == 1:
        return ocp.PyTreeCheckpointer()
    me = jax.process_index()
    opts = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me},
                                              barrier_sync_key_prefix=f"{'read' if reader else 'write'}{me}")
    return ocp.Checkpointer(ocp.PyTreeCheckpointHandler(multiprocessing_options=opts), multiprocessing_options=opts)


def progress_path(path: Path) -> Path:
    return path.with_suffix(".progress.json")


def load_checkpoint(path: Path, agents_template, actor_template):
    import jax
    import jax.numpy as jnp
    import orbax.checkpoint as ocp
    from flax import serialization

    tree = _checkpointer(reader=True).restore(path.absolute())
    to_jnp = lambda t: jax.tree_util.tree_map(jnp.asarray, t)  # noqa: E731
    agents = serialization.from_state_dict(agents_template, _absent_as_none(agents_template, tree["agents"]))
    actors = {int(k): to_jnp(serialization.from_state_dict(actor_template, v)) for k, v in tree["actors"].items()}
    return to_jnp(agents), actors, json.loads(progress_path(path).read_text())


def _absent_as_none(template, saved):
    """``saved`` with the template's None-valued state fields filled in where a checkpoint written before
    the field existed lacks them (an option that was off then, as every option added later is)."""
    import dataclasses

    if not (dataclasses.is_dataclass(template) and isinstance(saved, dict)):
        return saved
    absent = {f.name: None for f in dataclasses.fields(template)
              if f.name not in saved and getattr(template, f.name) is None}
    return {**saved, **absent}


def finished_checkpoints(out: Path) -> list[Path]:
    """The finished checkpoints of a study folder (orbax folder and progress file both there), oldest first."""
    folder = Path(out) / "checkpoints"
    done = [p for p in folder.glob("after_task_*") if p.is_dir() and progress_path(p).is_file()
            and p.name.rsplit("_", 1)[1].isdigit()] if folder.is_dir() else []
    done.sort(key=lambda p: int(p.name.rsplit("_", 1)[1]))
    return done


def last_checkpoint(out: Path):
    done = finished_checkpoints(out)
    return done[-1] if done else None


class CheckpointError(RuntimeError):
    """No finished checkpoint of a study could be loaded (every one damaged or from another version)."""


class StudyWriteError(RuntimeError):
    """Writing a study's checkpoint or outputs failed (a full disk, a read-only folder); what was finished
    before is intact and ``--resume`` continues from it."""


def load_latest_intact(out: Path, agents_template, actor_template, log=lambda line: None, record: dict | None = None):
    """``(path, agents, actors, progress)`` of the newest finished checkpoint that loads, or None when the
    study has none. A damaged one (cut, edited, non-finite, or written by another study: its progress file
    carries the study record, compared with ``record`` when given) is skipped with a log line (and rewritten
    when its task finishes again), so the study goes on from the one before it (same numbers: every task is a
    pure function of its start); :class:`CheckpointError` when none loads."""
    import jax

    from hnppo_jax.guards import tree_all_finite

    done = finished_checkpoints(out)
    failures = []
    for ck in reversed(done):
        try:
            agents, actors, progress = load_checkpoint(ck, agents_template, actor_template)
            if progress.get("done_tasks") != int(ck.name.rsplit("_", 1)[1]) + 1:
                raise ValueError(f"its progress file says {progress.get('done_tasks')} finished tasks")
            if record is not None and "study" in progress and study_identity(progress["study"]) != study_identity(record):
                raise ValueError("it was written by another study (its progress file records a different one)")
            if not bool(jax.device_get(tree_all_finite((agents, actors)))):
                raise ValueError("it holds non-finite parameters")
        except Exception as exc:  # orbax, msgpack and json raise many types for a damaged file
            reason = f"{type(exc).__name__}: {str(exc).splitlines()[0][:160] if str(exc) else ''}"
            failures.append(f"{ck.name} ({reason})")
            log(f"checkpoint {ck} could not be loaded ({reason}); trying the one before it")
            continue
        return ck, agents, actors, progress
    if failures:
        raise CheckpointError(f"no checkpoint of {out} could be loaded: {'; '.join(failures)}")
    return None



# --------------------------------------------------------------------------------------------- outputs


def format_time(s: float) -> str:
    s = int(max(s, 0))
    return f"{s // 3600}h{(s % 3600) // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def build_results(record: dict, config, tasks, seeds, progress: dict) -> dict:
    """The results dict of a study (``record`` plus R per seed, metrics, curves, counts) from its progress."""
    from hnppo_jax.metrics import aggregate_metrics, cl_metrics

    tasks, seeds = list(tasks), list(seeds)
    R = np.asarray(progress["rows"], np.float64).transpose(1, 0, 2)  # [seeds, N, N]
    D = np.asarray(progress["door_rows"], np.float64).transpose(1, 0, 2)
    per_seed = [cl_metrics(R[s]) for s in range(len(seeds))]
    agg = aggregate_metrics(per_seed)
    results = {
        **record,
        "accuracy_matrix": R.tolist(),
        "door_angle_matrix": D.tolist(),
        "distance_matrix": np.asarray(progress["dist_rows"], np.float64).transpose(1, 0, 2).tolist(),
        "metrics": agg,
        "after_training_success": [[float(R[s, i, i]) for i in range(len(tasks))] for s in range(len(seeds))],
        "curves": progress["curves"],
        "env_steps": progress["env_steps"],
        # what each task ran (below its budget where the protocol's end_task_at ended it early)
        "env_steps_per_task": [c["env_steps"][-1] for c in progress["curves"]],
        "nonfinite_updates": progress["nonfinite_updates"],
        "nonfinite_resets": progress["nonfinite_resets"],
        "nonfinite_rollbacks": progress["nonfinite_rollbacks"],
        # gated starts (hnppo.GATED_STARTS): per task, each seed's previous-network success at the start
        # (None: not gated)
        "start_transfer": progress.get("start_transfer", [None] * len(progress["rows"])),
        # stall restarts (TaskProtocol.restart_every): per task, per seed, the chunks after which it began again
        "restarts": progress.get("restarts", [[[] for _ in seeds] for _ in progress["rows"]]),
        # per task: its budget in chunks (with what earlier tasks passed on), the chunks it ran, and
        # whether the early end stopped it (TaskProtocol.end_task_at / carry_budget)
        "task_chunks": progress.get("task_chunks", [_task_chunks(config, t, c) for t, c in zip(tasks, progress["curves"])]),
        "wall_time_s": progress["wall_time_s"],
    }
    return results


def _task_chunks(config, task, curve) -> dict:
    """The ``task_chunks`` entry of a task recorded before the early end existed: its whole budget, run."""
    return {"budget": config.chunks(task), "run": len(curve["env_steps"]), "ended_early": False}


def write_outputs(out: Path, record: dict, config, method: str, tasks, seeds, progress: dict) -> dict:
    """Write results.json, curves.csv and the two plots into ``out`` (each through a temporary file and a
    rename, so a kill never leaves a half-written one); returns the results dict."""
    results = build_results(record, config, tasks, seeds, progress)
    seeds = list(seeds)
    _atomic_text(out / "results.json", json.dumps(results, indent=1))
    R = np.asarray(results["accuracy_matrix"])
    tmp = out / "curves.csv.tmp"
    try:
        _write_curves(tmp, method, seeds, progress)
        os.replace(tmp, out / "curves.csv")
    finally:
        tmp.unlink(missing_ok=True)
    from hnppo_jax.plots import study_figures

    study_figures(out, method, list(tasks), seeds, progress["curves"], R)
    return results


def _write_curves(tmp: Path, method: str, seeds, progress: dict) -> None:
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "seed", "task_position", "task", "env_steps_task", "env_steps_total",
                    "success", "door_angle", "distance", "train_success", "reward"])
        offset = 0
        for c in progress["curves"]:
            for s, seed in enumerate(seeds):
                for k, steps in enumerate(c["env_steps"]):
                    w.writerow([method, seed, c["position"], c["task"], steps, offset + steps,
                                c["success"][s][k], c["door_angle"][s][k], c["distance"][s][k], c["train_success"][s][k],
                                c["reward"][s][k]])
            offset += c["env_steps"][-1]


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_failed(exc: OSError, what: str, out: Path) -> StudyWriteError:
    """The error a failed write ends the study with: which file, why, what is intact, how to go on."""
    import errno as errno_lib

    name = errno_lib.errorcode.get(exc.errno, "") if exc.errno is not None else ""
    last = last_checkpoint(out)
    kept = (f"the last finished checkpoint, {last}, is intact" if last is not None
            else "no task had finished, so no checkpoint was written")
    fix = "free space and rerun" if exc.errno == errno_lib.ENOSPC else "fix the cause and rerun"
    return StudyWriteError(f"writing {what} failed: {exc.strerror or exc}{f' ({name})' if name else ''}; {kept}; "
                           f"{fix} the same command with --resume")


def _remove_stale_temporaries(out: Path) -> None:
    """A killed run's leftovers (our ``*.tmp`` files, orbax's temporary checkpoint folders): never trusted
    (see :func:`finished_checkpoints`), removed when the study resumes so that they do not pile up."""
    import shutil

    for p in list(out.glob("*.tmp*")) + list((out / "checkpoints").glob("*.tmp")) + list(
            (out / "checkpoints").glob("*.orbax-checkpoint-tmp*")):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def _remove_partial_checkpoint(path: Path) -> None:
    """What a failed checkpoint write leaves: the study's temporaries (:func:`_remove_stale_temporaries`) and
    an orbax folder without its progress file (the finished-checkpoint rule already ignores them; removed so
    that a full disk gets its space back)."""
    import shutil

    _remove_stale_temporaries(path.parent.parent)
    if path.is_dir() and not progress_path(path).is_file():
        shutil.rmtree(path, ignore_errors=True)


# --------------------------------------------------------------------------------------------- the study


@functools.lru_cache(maxsize=None)
def _select_seeds_program():
    import jax

    from hnppo_jax.guards import select_per_seed

    return jax.jit(select_per_seed)


def select_seeds(chosen, on_true, on_false):
    """The jitted :func:`hnppo_jax.guards.select_per_seed`: per seed, ``on_true``'s slice where ``chosen``
    [seeds] holds, else ``on_false``'s."""
    return _select_seeds_program()(chosen, on_true, on_false)


def begin_task(config, progs, reset_envs, seeds_arr, agents, pos, task, layout: SeedLayout | None = None,
               attempt: int = 0, source: int | None = None):
    """The seeds' ``(TaskCarry, slot)`` at the start of the task at position ``pos``: the agents' task start,
    fresh envs of ``task`` and fresh reward normalizers (``progs``: :func:`agent_programs`; ``reset_envs``:
    :func:`reset_program`; all built for ``layout``). ``attempt`` > 0: the keys of that stall restart
    (``TaskProtocol.restart_every``). ``source``: the earlier slot the start begins at (None: the previous;
    :meth:`hnppo_jax.protocol.TaskProtocol.restart_plan`)."""
    from hnppo_jax import train

    slot = train.agent_slot(config, pos)
    if attempt == 0:
        k_agent, k_env, k_carry = progs["keys"](seeds_arr, task)
    else:
        k_agent, k_env, k_carry = progs["restart_keys"](seeds_arr, task, attempt)
    agent = (progs["begin"](agents, slot, k_agent, task) if source is None
             else progs["begin_from"](agents, slot, k_agent, task, source))
    carry = train.TaskCarry(agent=agent, env_state=reset_envs(k_env, task),
                            reward_norm=progs["reward_norm"](seeds_arr), key=k_carry,
                            noise=place(train.noise_init(config, len(seeds_arr)), layout))
    return carry, slot



@dataclasses.dataclass
class StudyProgress:
    """What a study has finished: one entry per finished task in each list, the policy steps per seed so far,
    the wall time, and the study's identity. It is the checkpoint's progress file (:meth:`as_dict`) and the
    input of :func:`build_results`."""

    rows: list = dataclasses.field(default_factory=list)  # R's rows: [task][seed][task]
    door_rows: list = dataclasses.field(default_factory=list)
    dist_rows: list = dataclasses.field(default_factory=list)
    curves: list = dataclasses.field(default_factory=list)  # one learning-curve record per task
    env_steps: int = 0
    nonfinite_updates: list = dataclasses.field(default_factory=list)
    nonfinite_resets: list = dataclasses.field(default_factory=list)
    nonfinite_rollbacks: list = dataclasses.field(default_factory=list)
    start_transfer: list = dataclasses.field(default_factory=list)
    restarts: list = dataclasses.field(default_factory=list)  # [task][seed]: chunks after which it restarted
    task_chunks: list = dataclasses.field(default_factory=list)  # [task]: budget, chunks run, ended early
    wall_time_s: float = 0.0
    done_tasks: int = 0
    study: dict | None = None

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict, config, tasks, n_seeds: int) -> "StudyProgress":
        """A checkpoint's progress, with the fields that checkpoints written before them lack filled in as
        those studies ran (no rollbacks, no gate, no restarts, every task its whole budget)."""
        d = dict(d)
        done = d["done_tasks"]
        d.setdefault("nonfinite_rollbacks", [[0] * n_seeds for _ in range(done)])
        d.setdefault("start_transfer", [None] * done)
        d.setdefault("restarts", [[[] for _ in range(n_seeds)] for _ in range(done)])
        d.setdefault("task_chunks", [_task_chunks(config, tasks[q], d["curves"][q]) for q in range(done)])
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclasses.dataclass
class TaskOutcome:
    """One task's training: the seeds' carry at its end, its learning curve and what happened on the way."""

    carry: object
    slot: int
    curve: dict
    transfer: list | None
    nonfinite_updates: np.ndarray
    nonfinite_resets: np.ndarray
    rollbacks: np.ndarray
    restarts: list
    chunks_budget: int
    ended_early: bool


class _Study:
    """The compiled pieces of one study and the stages that use them, in the order :func:`run_study` calls
    them: :meth:`start_or_resume`, then per task :meth:`train_task`, :meth:`r_row` and :meth:`record_task`,
    then :meth:`finish`."""

    def __init__(self, config, tasks, seeds, out, *, resume, per_task_eval, record, label, log, on_progress,
                 layout):
        import jax.numpy as jnp

        from hnppo_jax import train

        if per_task_eval not in PER_TASK_EVAL:
            raise ValueError(f"per_task_eval must be one of {PER_TASK_EVAL}, got {per_task_eval!r}")
        tasks, seeds = tuple(int(t) for t in tasks), tuple(int(s) for s in seeds)
        if not tasks or not seeds:
            raise ValueError("run_study needs at least one task and one seed")
        if resume and out is None:
            raise ValueError("resume=True needs the study's folder (out)")
        layout = layout if layout is not None and layout.sharded else None
        if layout is not None:
            layout.check(len(seeds))
        self.config, self.tasks, self.seeds, self.layout = config, tasks, seeds, layout
        self.out = None if out is None else Path(out)
        self.per_task_eval = per_task_eval
        self.label = label or config.method
        self.log = log or (lambda line: None)
        self.clock = StudyClock()
        self._on_progress = on_progress or (lambda event: None)
        self.record = record if record is not None else study_record(config, tasks, seeds, per_task_eval,
                                                                     method=self.label)
        self.seeds_arr = place(jnp.asarray(seeds, jnp.uint32), layout)
        # On one device, called exactly as every other caller does: the lru caches then share one compile.
        self.on = {} if layout is None else {"layout": layout}
        # The task scheduling (restart, early end) shapes no program: every study shares the compiled programs.
        self.progs = agent_programs(config.without_schedule(), **self.on)
        self.protocol = config.protocol
        # A stall restart begins with a task start of its own (the protocol's restart_start and restart_plan):
        # per start, its config and programs, built when a restart first needs them.
        self._start_programs = {config.task_start: (config, self.progs)}
        self.chunk = chunk_program(config.program_key(), **self.on)
        self.reset_envs = reset_program(config.env, config.num_envs, **self.on)
        self.evaluate = eval_program(config.env, config.eval_worlds, config.eval_seed, **self.on)
        self.keep_finite = finite_guard_program()
        self.writer = self.out is not None and is_writer()
        self.fresh = config.method in train.FRESH_PER_TASK
        self.total_steps = sum(config.updates_per_task[t] * config.batch_size for t in tasks)
        self.rate = None  # the smoothed policy steps/s, for the ETA
        self.t_start = time.time()

    def programs_starting(self, start):
        """The config and programs of a task start other than the study's (for a stall restart)."""
        if start not in self._start_programs:
            config = self.config
            c = config.without_schedule()  # (its schedule's checks are of the study's own start)
            if config.is_hn:
                c = dataclasses.replace(c, hnppo=dataclasses.replace(c.hnppo, task_start=start))
                self._start_programs[start] = (c, agent_programs(c, **self.on))
            else:  # the fine-tuning agents take the start as an argument; a new agent per task has one
                extra = {} if start == "fresh" else {"start": start}
                self._start_programs[start] = (c, agent_programs(c, **self.on, **extra))
        return self._start_programs[start]

    # ---------------------------------------------------------------------------------------- start or resume

    def start_or_resume(self, resume: bool):
        """The agents, per-task actors and progress to go on from: fresh ones, or the last intact checkpoint's;
        with a folder, study.json is written first (a folder holding it is a study)."""
        agents = self.progs["init"](self.seeds_arr)
        actors: dict[int, object] = {}
        progress = StudyProgress()
        found = (load_latest_intact(self.out, agents, self.progs["actor"](agents, 0), self.log, self.record)
                 if resume else None)
        if found is not None:
            _, agents, actors, saved = found
            agents, actors = place(agents, self.layout), place(actors, self.layout)
            progress = StudyProgress.from_dict(saved, self.config, self.tasks, len(self.seeds))
            self.log(f"[{self.label}] resuming {self.out} after task position {progress.done_tasks - 1}")
        progress.study = self.record
        self.resumed_after = None if found is None else progress.done_tasks - 1
        if self.writer:
            out = self.out
            try:
                if resume and out.is_dir():
                    _remove_stale_temporaries(out)
                out.mkdir(parents=True, exist_ok=True)
                _atomic_text(out / "study.json", json.dumps(self.record, indent=1))
                (out / "checkpoints").mkdir(exist_ok=True)
            except OSError as exc:
                raise _write_failed(exc, str(out / "study.json"), out) from exc
        self.emit({"kind": "start", "env_steps": progress.env_steps, "resumed": found is not None,
                   "rows": progress.rows})
        self.t_start = time.time() - progress.wall_time_s
        return agents, actors, progress

    # ------------------------------------------------------------------------------------------- one task

    def train_task(self, agents, pos: int, progress: StudyProgress) -> TaskOutcome:
        """Task ``pos``: its start, then chunks of ``eval_every`` updates, each followed by an evaluation, the
        non-finite guard, and the protocol's early end and stall restarts."""
        import jax

        config, protocol, seeds, label, log = self.config, self.protocol, self.seeds, self.label, self.log
        n_seeds, task = len(seeds), self.tasks[pos]
        with self.clock.phase("task starts"):
            carry, slot = begin_task(config, self.progs, self.reset_envs, self.seeds_arr, agents, pos, task)
            jax.block_until_ready(carry)
        transfer = getattr(carry.agent, "start_transfer", None)
        transfer = None if transfer is None or pos == 0 else to_host(transfer).tolist()
        if transfer is not None:
            kept = [t >= config.hnppo.transfer_threshold for t in transfer]
            ways = (("previous embedding", "drawn") if config.hnppo.task_start == "embedding-gated"
                    else ("kept", "output reset"))
            log(f"[{label}] task {task} start: the previous network's success on it {np.round(transfer, 3).tolist()} "
                f"(training worlds) -> {[ways[0] if k else ways[1] for k in kept]}")
        curve = {"position": pos, "task": task, "env_steps": [], "success": [[] for _ in seeds],
                 "door_angle": [[] for _ in seeds], "distance": [[] for _ in seeds],
                 "train_success": [[] for _ in seeds], "reward": [[] for _ in seeds]}
        nf_updates = np.zeros(n_seeds, np.int64)
        nf_resets = np.zeros(n_seeds, np.float64)
        rollbacks = np.zeros(n_seeds, np.int64)
        good = (carry.agent, carry.reward_norm)  # each seed's last finite learner state, for the guard
        steps_task = 0
        # From the record, so a resumed study gives each task the budget the uninterrupted one would.
        n_chunks = config.chunks(task) + protocol.carried_chunks(config.chunks, self.tasks, progress.task_chunks)
        ended_early = False
        restarts: list[list[int]] = [[] for _ in seeds]
        chunk_steps = config.eval_every * config.batch_size
        for c in range(n_chunks):
            t0 = time.time()
            with self.clock.phase("chunks"):  # the rollouts and updates (the guard's read waits for them)
                carry, m = self.chunk(carry, slot, task)
                good, ok = self.keep_finite((carry.agent, carry.reward_norm), good)
                ok = to_host(ok)
            if not ok.all():
                carry = carry.replace(agent=good[0], reward_norm=good[1])
                rollbacks += ~ok
                log(f"[{label}] task {task} chunk {c + 1}: non-finite learner state in seed(s) "
                    f"{[seeds[i] for i in np.flatnonzero(~ok)]}; restored from before the chunk (nonfinite_rollbacks)")
            with self.clock.phase("evaluation"):
                ev = to_host(self.evaluate(self.progs["actor"](carry.agent, slot), task))
                m = to_host(m)
            dt = time.time() - t0
            steps_task += chunk_steps
            progress.env_steps += chunk_steps
            nf_updates += np.asarray(m["nonfinite_updates"]).sum(1)
            nf_resets += np.asarray(m["nonfinite_resets"]).sum(1) + np.asarray(ev["nonfinite_resets"])
            curve["env_steps"].append(steps_task)
            for s in range(n_seeds):
                curve["success"][s].append(float(ev["success"][s]))
                curve["door_angle"][s].append(float(ev["door_angle"][s]))
                curve["distance"][s].append(float(ev["distance"][s]))
                curve["train_success"][s].append(float(np.mean(m["train_success"][s])))
                curve["reward"][s].append(float(np.mean(m["reward"][s])))
            self._report_chunk(pos, c, n_chunks, dt, curve, ev, m, nf_updates, nf_resets, restarts, progress)
            # Before the restart: a task that ends restarts no seed.
            last = [curve["train_success"][s][-1] for s in range(n_seeds)]
            if protocol.ends_task(c + 1, n_chunks, last):
                ended_early = True
                log(f"[{label}] task {task} chunk {c + 1}: training success >= {protocol.end_task_at} in every seed; "
                    f"the task ends, {n_chunks - c - 1} chunks unspent"
                    + (" (passed to the next task)" if protocol.carry_budget and pos + 1 < len(self.tasks) else ""))
                break
            stalled = np.asarray(protocol.stalled_seeds(c + 1, n_chunks, curve["train_success"]))
            if stalled.any():
                with self.clock.phase("restarts"):
                    carry, good = self._restart(carry, good, stalled, agents, pos, c, restarts)
                    jax.block_until_ready(carry)
        return TaskOutcome(carry=carry, slot=slot, curve=curve, transfer=transfer, nonfinite_updates=nf_updates,
                           nonfinite_resets=nf_resets, rollbacks=rollbacks, restarts=restarts,
                           chunks_budget=n_chunks, ended_early=ended_early)

    def emit(self, event: dict) -> None:
        with self.clock.phase("events"):  # the caller's on_progress: TensorBoard, the progress bar
            self._on_progress(event)

    def _report_chunk(self, pos, c, n_chunks, dt, curve, ev, m, nf_updates, nf_resets, restarts, progress):
        """The chunk's event and log line (steps/s, success, ETA)."""
        from door_mjx.tasks import TASKS

        config, n_seeds, task = self.config, len(self.seeds), self.tasks[pos]
        step_rate = n_seeds * config.eval_every * config.batch_size / dt
        if c > 0 or self.rate is not None:  # the study's first chunk's time is mostly the compile's
            self.rate = step_rate if self.rate is None else 0.7 * self.rate + 0.3 * step_rate
        eta = "?" if self.rate is None else format_time((self.total_steps - progress.env_steps) * n_seeds / self.rate)
        self.emit({"kind": "chunk", "task": task, "position": pos, "chunk": c + 1, "chunks": n_chunks,
                   "env_steps": progress.env_steps, "total_env_steps": self.total_steps, "steps_per_s": step_rate,
                   "success": [curve["success"][s][-1] for s in range(n_seeds)],
                   "train_success": [curve["train_success"][s][-1] for s in range(n_seeds)],
                   "reward": [curve["reward"][s][-1] for s in range(n_seeds)],
                   "restarts": [len(r) for r in restarts], "nonfinite_updates": nf_updates.tolist(),
                   "nonfinite_resets": nf_resets.tolist()})
        self.log(f"[{self.label}] task {task} ({TASKS[task].name}) {pos + 1}/{len(self.tasks)} chunk {c + 1}/{n_chunks} "
                 f"steps {progress.env_steps}/{self.total_steps} per seed | {step_rate:.0f} "
                 f"steps/s | eval success {np.round(ev['success'], 3).tolist()} train {np.round(np.mean(m['train_success'], 1), 3).tolist()} "
                 f"| nonfinite {nf_updates.tolist()} | elapsed {format_time(time.time() - self.t_start)} eta {eta}")

    def _restart(self, carry, good, stalled, agents, pos, c, restarts):
        """The stalled seeds begin the task again from the protocol's restart start (other seeds go on)."""
        import jax.numpy as jnp

        protocol, seeds, task = self.protocol, self.seeds, self.tasks[pos]
        attempt = protocol.restart_attempt(c + 1)
        start, source = protocol.restart_plan(self.config.task_start, pos, attempt, task)
        again, _ = begin_task(*self.programs_starting(start), self.reset_envs, self.seeds_arr, agents, pos, task,
                              attempt=attempt, source=source)
        chosen = place(jnp.asarray(stalled), self.layout)
        carry = select_seeds(chosen, again, carry)
        good = select_seeds(chosen, (again.agent, again.reward_norm), good)
        for s in np.flatnonzero(stalled):
            restarts[s].append(c + 1)
        self.log(f"[{self.label}] task {task} chunk {c + 1}: training success below {protocol.restart_below} "
                 + ("" if protocol.restart_check == "last" else "in every chunk of the window ") + "in "
                 f"seed(s) {[seeds[i] for i in np.flatnonzero(stalled)]}; they begin the task again "
                 f"(stall restart {attempt}" + ("" if start == "fresh" else f", start {start}")
                 + (")" if source is None else f", from task {self.tasks[source]}'s network)"))
        return carry, good

    # ------------------------------------------------------------------------------------------- R's row

    def r_row(self, agents, actors, pos: int, outcome: TaskOutcome):
        """Row ``pos`` of R (and of the door-angle and distance matrices): every task of the sequence scored
        with the policy the method reads for it (module docstring). The diagonal is the last curve point."""
        from hnppo_jax import train

        config, n_seeds, curve = self.config, len(self.seeds), outcome.curve
        row = np.zeros((n_seeds, len(self.tasks)))
        door_row = np.zeros((n_seeds, len(self.tasks)))
        dist_row = np.zeros((n_seeds, len(self.tasks)))
        for q, tq in enumerate(self.tasks):
            if q == pos:  # the same program on the same params as the last curve point
                row[:, q] = [curve["success"][s][-1] for s in range(n_seeds)]
                door_row[:, q] = [curve["door_angle"][s][-1] for s in range(n_seeds)]
                dist_row[:, q] = [curve["distance"][s][-1] for s in range(n_seeds)]
                continue
            if config.scores_by_slot:
                actor = self.progs["actor"](agents, train.agent_slot(config, min(pos, q)))
            elif self.fresh and self.per_task_eval == "own" and q < pos:
                actor = actors[q]
            else:
                actor = actors[pos] if self.fresh else self.progs["actor"](agents, outcome.slot)
            ev = to_host(self.evaluate(actor, tq))
            row[:, q] = ev["success"]
            door_row[:, q] = ev["door_angle"]
            dist_row[:, q] = ev["distance"]
            outcome.nonfinite_resets += np.asarray(ev["nonfinite_resets"])
        return row, door_row, dist_row

    # ------------------------------------------------------------------------------------------- write

    def record_task(self, progress: StudyProgress, pos: int, outcome: TaskOutcome, rows, agents, actors) -> None:
        """Add the task to the progress, then (with a folder) write its checkpoint."""
        row, door_row, dist_row = rows
        progress.rows.append(row.tolist())
        progress.door_rows.append(door_row.tolist())
        progress.dist_rows.append(dist_row.tolist())
        progress.curves.append(outcome.curve)
        progress.nonfinite_updates.append(outcome.nonfinite_updates.tolist())
        progress.nonfinite_resets.append(outcome.nonfinite_resets.tolist())
        progress.nonfinite_rollbacks.append(outcome.rollbacks.tolist())
        progress.start_transfer.append(outcome.transfer)
        progress.restarts.append(outcome.restarts)
        progress.task_chunks.append({"budget": outcome.chunks_budget, "run": len(outcome.curve["env_steps"]),
                                     "ended_early": outcome.ended_early})
        progress.done_tasks = pos + 1
        progress.wall_time_s = time.time() - self.t_start
        if self.out is not None:
            ck = self.out / "checkpoints" / f"after_task_{pos}"
            try:
                with self.clock.phase("checkpoints"):
                    save_checkpoint(ck, agents, actors, progress.as_dict())
            except OSError as exc:
                _remove_partial_checkpoint(ck)
                raise _write_failed(exc, f"checkpoint {ck}", self.out) from exc
        task = self.tasks[pos]
        self.emit({"kind": "task", "task": task, "position": pos, "row": row.tolist(), "env_steps": progress.env_steps})
        self.log(f"[{self.label}] task {task} done: R row {np.round(row, 3).tolist()} "
                 f"({format_time(progress.wall_time_s)})")

    def write_timing(self, progress: StudyProgress) -> None:
        """Log where this process's wall time went and (writing process) keep it as timing.json: not in
        results.json, whose numbers a rerun reproduces and whose wall times it does not."""
        split = {**self.clock.split(), "tasks_done": progress.done_tasks,
                 "resumed_after": self.resumed_after, "env_steps_per_seed": progress.env_steps,
                 "machine": machine_info()}
        self.log(f"[{self.label}] time: {format_split(split)}")
        if self.writer:
            try:
                _atomic_text(self.out / "timing.json", json.dumps(split, indent=1))
            except OSError as exc:
                raise _write_failed(exc, str(self.out / "timing.json"), self.out) from exc

    def finish(self, progress: StudyProgress) -> dict:
        """The results dict; with a folder (on the writing process), results.json, curves.csv and the plots."""
        args = (self.record, self.config, self.tasks, self.seeds, progress.as_dict())
        if not self.writer:
            results = build_results(*args)
        else:
            try:
                with self.clock.phase("outputs"):
                    results = write_outputs(self.out, self.record, self.config, self.label, self.tasks, self.seeds,
                                            progress.as_dict())
            except OSError as exc:
                raise _write_failed(exc, f"the outputs (results.json, curves.csv, plots) in {self.out}",
                                    self.out) from exc
        self.write_timing(progress)
        self.log(f"[{self.label}] done: A {results['metrics']['mean']['accuracy']:.3f} "
                 f"REM {results['metrics']['mean']['remembering']:.3f} in {format_time(results['wall_time_s'])}"
                 + (f"; {self.out}/results.json" if self.writer else ""))
        return results


def run_study(config, tasks, seeds, out=None, *, resume: bool = False, per_task_eval: str = "current",
              stop_after_task: int | None = None, record: dict | None = None, label: str | None = None,
              log: Callable[[str], None] | None = None, on_progress: Callable[[dict], None] | None = None,
              layout: SeedLayout | None = None) -> dict:
    """Train ``config.method`` through ``tasks`` with every seed of ``seeds`` vmapped; returns the results dict.

    ``out`` (a folder): write study.json, a checkpoint after every task, and at the end results.json,
    curves.csv and the plots; ``resume=True`` continues after its last finished checkpoint (the caller
    checks that the folder holds the same study). ``out=None``: nothing is written, the results come back.
    ``per_task_eval``: ``"current"`` or ``"own"`` (module docstring). ``stop_after_task``: stop after that task
    position and return ``{"stopped": True, "progress": ...}``. ``record``: the study's identity written
    into study.json / results.json (default :func:`study_record`). ``label``: the method's name in logs
    and plots (default ``config.method``). ``log(line)``: human progress lines. ``on_progress(event)``:
    a dict at the start (``"kind": "start"``: env steps so far, whether it resumed, R's rows so far), after
    every chunk (``"kind": "chunk"``: task, position, chunk, env steps, per-seed eval success, train
    success, reward, the task's restarts and non-finite counts so far, steps/s) and every task
    (``"kind": "task"``: its R row per seed, env steps).
    ``layout``: the seed axis split over devices (:class:`hnppo_jax.layout.SeedLayout`; None: one device);
    a seed's keys do not depend on it (its float32 rounding does: docs/SCALING.md). In a multi-process run
    every process calls this with the same arguments and process 0 writes the files.
    """
    import jax

    study = _Study(config, tasks, seeds, out, resume=resume, per_task_eval=per_task_eval, record=record,
                   label=label, log=log, on_progress=on_progress, layout=layout)
    with study.clock.listening():
        with study.clock.phase("setup"):  # the agents' init (its compile) or the checkpoint read
            agents, actors, progress = study.start_or_resume(resume)
            jax.block_until_ready(agents)
        for pos in range(progress.done_tasks, len(study.tasks)):
            outcome = study.train_task(agents, pos, progress)
            agents = outcome.carry.agent
            if study.fresh:
                actors[pos] = study.progs["actor"](agents, outcome.slot)
            with study.clock.phase("R rows"):
                rows = study.r_row(agents, actors, pos, outcome)
            study.record_task(progress, pos, outcome, rows, agents, actors)
            if stop_after_task is not None and pos >= stop_after_task:
                study.log(f"[{study.label}] stopping after task position {pos} (--stop-after-task)")
                study.write_timing(progress)
                return {"stopped": True, "progress": progress.as_dict()}
        return study.finish(progress)
