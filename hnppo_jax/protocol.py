"""The task protocol: how long each task trains, when it ends early, when a stalled attempt restarts and
what it restarts from, and whether a new task's critic starts fresh. One object for every method.

A protocol is separate from the method: the same ``TaskProtocol`` decides for PPO, fine-tuning and every
HN-PPO variant, so a comparison under one protocol differs only in the methods. Its decisions read only
the training rollouts' success per chunk (never the held-out evaluation) and run on the host between
compiled chunks: the study loop (:mod:`hnppo_jax.study`), the branch replay (:mod:`hnppo_jax.branch`) and
the presets all call the methods below.

Named protocols (:data:`PROTOCOLS`) are immutable entries: a changed meaning gets a new name, and a study
records the protocol it ran (study.json, results.json), so it resumes with it. Why each part of
``adaptive`` exists: docs/DECISIONS.md, "The adaptive protocol".
"""

from __future__ import annotations

import dataclasses
from types import MappingProxyType

from hnppo_jax.methods import FINETUNE_METHODS, FRESH_CRITIC, FRESH_PER_TASK

RESTART_SOURCES = ("previous", "earlier", "reset-then-earlier")
RESTART_CHECKS = ("last", "window-best")
# The task starts a restart may begin with: the names of hnppo.TASK_STARTS that a fine-tuning agent with
# stored networks can take too (hnppo_jax.train.make_agent).
CARRIED_STARTS = ("previous", "previous-output-reset", "previous-shrink-perturb")
# The stall restart's settings at their off values: what a protocol without restarts holds (RESTART_OFF),
# and the part of it that only a restart from an earlier network reads (START_OFF: a method with a new agent
# per task holds these).
START_OFF = MappingProxyType({"restart_start": None, "restart_source": "previous", "pull_restart_start": None})
RESTART_OFF = MappingProxyType({"restart_check": "last", **START_OFF})


def _rate(name, value, low_open: bool) -> None:
    ok = (not isinstance(value, bool) and isinstance(value, (int, float))
          and (0.0 < value <= 1.0 if low_open else 0.0 <= value <= 1.0))
    if not ok:
        raise ValueError(f"{name} must be a training success rate in {'(0, 1]' if low_open else '[0, 1]'}, "
                         f"got {value!r}")


@dataclasses.dataclass(frozen=True)
class TaskProtocol:
    """One study's task protocol.

    Fields:
      name: its name (a :data:`PROTOCOLS` key, or ``custom`` when flags changed a named one).
      budget_scale: per task id, the factor on the preset's updates per task (None: 1 everywhere); the
        product is rounded to whole evaluation chunks (:meth:`budgets`).
      end_task_at: a task ends after the first chunk in which every seed's training success is at least
        this (None: every task runs its whole budget).
      carry_budget: the chunks a task leaves unspent are added to the next task's budget.
      restart_every: every this many chunks of a task (but its last), a seed whose training success is
        below ``restart_below`` begins the task again with new keys (0: never).
      restart_check: what the stall check reads: the window's ``last`` chunk or its best (``window-best``).
      restart_start: the task start a restart begins with (None: the method's own start).
      restart_source: the network it starts from: the previous task's (``previous``); restart K at position
        p from position (p - 1 - K) mod p's (``earlier``); or restart 1 with ``restart_start`` at the
        previous network and restart K >= 2 with the method's own start at position (p - K) mod p's
        (``reset-then-earlier``).
      pull_restart_start: at a door that opens toward the robot (a pull door, ``door_mjx.tasks``), every stall
        restart begins with this start at an earlier network: restart 1 at the previous task's, restart
        K >= 2 at position (p - K) mod p's; ``restart_start`` and ``restart_source`` then rule the push
        doors alone (None: every door restarts alike; ``drawn``: every pull-door restart draws a new
        network, which reads no earlier one). Why: docs/DECISIONS.md, "H18" and "H19".
      critic_reset: a new task's critic starts at a fresh PPO init (methods that carry their critic).

    Methods that start a new agent at every task (ppo, hnppo-fresh) take the budgets, the early end and
    the stall restart; their restart is a new agent, so the start fields do not apply to them. Methods
    whose critic is new at every task anyway (those two, hnppo-fc, ppo-stored) have no critic to reset.
    :meth:`for_method` drops what a method cannot take from a named protocol; given by hand, it is refused.
    """

    name: str = "paper"
    budget_scale: tuple[float, ...] | None = None
    end_task_at: float | None = None
    carry_budget: bool = False
    restart_every: int = 0
    restart_below: float = 0.01
    restart_check: str = "last"
    restart_start: str | None = None
    restart_source: str = "previous"
    pull_restart_start: str | None = None
    critic_reset: bool = False

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a protocol needs a name, got {self.name!r}")
        if self.budget_scale is not None:
            from door_mjx.tasks import NUM_TASKS

            scale = tuple(float(s) for s in self.budget_scale)
            if len(scale) != NUM_TASKS or any(not s > 0 for s in scale):
                raise ValueError(f"budget_scale needs {NUM_TASKS} positive factors (one per task id), got "
                                 f"{self.budget_scale!r}")
            object.__setattr__(self, "budget_scale", scale)
        if self.end_task_at is not None:
            _rate("end_task_at", self.end_task_at, low_open=True)
        if not isinstance(self.carry_budget, bool):
            raise ValueError(f"carry_budget must be a bool, got {self.carry_budget!r}")
        if self.carry_budget and self.end_task_at is None:
            raise ValueError("carry_budget passes on the chunks a task leaves unspent, and only end_task_at "
                             "ends a task early: set end_task_at too")
        if isinstance(self.restart_every, bool) or not isinstance(self.restart_every, int) or self.restart_every < 0:
            raise ValueError(f"restart_every must be an int >= 0 (chunks; 0: no stall restart), got {self.restart_every!r}")
        _rate("restart_below", self.restart_below, low_open=False)
        if self.restart_check not in RESTART_CHECKS:
            raise ValueError(f"restart_check must be one of {RESTART_CHECKS}, got {self.restart_check!r}")
        if self.restart_source not in RESTART_SOURCES:
            raise ValueError(f"restart_source must be one of {RESTART_SOURCES}, got {self.restart_source!r}")
        if not self.restart_every:
            for field, off in RESTART_OFF.items():
                if getattr(self, field) != off:
                    raise ValueError(f"{field} is part of the stall restart: set restart_every too")
        if not isinstance(self.critic_reset, bool):
            raise ValueError(f"critic_reset must be a bool, got {self.critic_reset!r}")

    # ----------------------------------------------------------------------------- per method

    def for_method(self, method: str) -> "TaskProtocol":
        """This protocol as ``method`` takes it: a method with a new agent per task has no network to
        restart from and no critic to reset, so those fields go to their off values (the name stays)."""
        p = dataclasses.replace(self, critic_reset=False) if method in FRESH_CRITIC else self
        if method in FRESH_PER_TASK:
            p = dataclasses.replace(p, **START_OFF)
        return p

    def check_method(self, method: str, task_start: str) -> None:
        """Refuse a field ``method`` cannot take (ValueError, one line). ``task_start``: the method's own
        start of a new task (hnppo.TASK_STARTS' names; ``fresh`` for a new agent per task)."""
        if self.critic_reset and method in FRESH_CRITIC:
            raise ValueError(f"protocol {self.name!r}: {method}'s critic is new at every task already, so it "
                             "cannot take critic_reset=True")
        if method in FRESH_PER_TASK:
            for field, off in START_OFF.items():
                if getattr(self, field) != off:
                    raise ValueError(f"protocol {self.name!r}: {method} starts a new agent at every task (a "
                                     f"restart is a new agent too), so it cannot take {field}={getattr(self, field)!r}")
            return
        from hnppo_jax.hnppo import EMBEDDING_STARTS

        if self.critic_reset and task_start in EMBEDDING_STARTS:
            raise ValueError(f"protocol {self.name!r}: its critic reset writes the new task's critic into a start "
                             f"that begins at the previous network, and {method}'s task start {task_start!r} only "
                             "picks an embedding (choose another task start, e.g. previous, or another protocol)")
        carried = method in FINETUNE_METHODS
        from hnppo_jax.hnppo import GATED_STARTS, TASK_STARTS

        for field in ("restart_start", "pull_restart_start"):
            start = getattr(self, field)
            if start is None:
                continue
            allowed = CARRIED_STARTS if carried else TASK_STARTS
            if start not in allowed:
                raise ValueError(f"protocol {self.name!r}: {method} cannot take {field}={start!r}; choose one "
                                 f"of {allowed}")
            # A gated start records its measured transfer in the agent's state, which only a study whose own
            # task start is gated carries.
            if start in GATED_STARTS and task_start not in GATED_STARTS:
                raise ValueError(f"protocol {self.name!r}: {field}={start!r} measures the previous network's "
                                 f"transfer, which only a gated task start records; {method}'s task start is "
                                 f"{task_start!r}")
        # 'earlier' begins every restart with the restart start at an earlier network; 'reset-then-earlier'
        # only its later ones, with the task start (checked below), so its first may be a drawn network.
        if self.restart_source == "earlier" and self.restart_task_start(task_start) == "drawn":
            raise ValueError("restart_source='earlier' needs a restart start that begins at an earlier network "
                             "(previous, previous-output-reset, ...), not 'drawn'")
        if self.restart_source == "reset-then-earlier":
            if self.restart_task_start(task_start) == task_start:
                raise ValueError("restart_source='reset-then-earlier' alternates two starts: set a restart_start "
                                 f"other than the task start {task_start!r}")
            if task_start == "drawn":
                raise ValueError("restart_source='reset-then-earlier' begins later restarts with the task start at "
                                 "an earlier network: the task start cannot be 'drawn'")

    def restart_task_start(self, task_start: str) -> str:
        """The start a stall restart begins with: ``restart_start``, else the method's own."""
        return self.restart_start or task_start

    def host_free(self) -> "TaskProtocol":
        """This protocol without its host-side scheduling (what shapes compiled programs: the critic
        reset alone), so that studies that differ only in their schedule share their programs."""
        return TaskProtocol(name="-", critic_reset=self.critic_reset)

    # ----------------------------------------------------------------------------- budgets

    def budgets(self, base: tuple[int, ...], eval_every: int) -> tuple[int, ...]:
        """Per task id, the updates this protocol gives a task whose preset budget is ``base[t]``: the
        scaled budget rounded to whole chunks of ``eval_every`` updates (at least one)."""
        if self.budget_scale is None:
            return tuple(base)
        return tuple(max(1, round(b * s / eval_every)) * eval_every for b, s in zip(base, self.budget_scale))

    # ----------------------------------------------------------------------------- decisions

    def ends_task(self, chunk: int, n_chunks: int, train_success) -> bool:
        """After 1-based ``chunk`` of ``n_chunks``: every seed at least ``end_task_at`` ends the task."""
        return (self.end_task_at is not None and chunk < n_chunks
                and all(s >= self.end_task_at for s in train_success))

    def stalled_seeds(self, chunk: int, n_chunks: int, train_success) -> list[bool]:
        """Per seed, whether a stall restart begins it again after this chunk. ``train_success[s]``: seed
        s's training success per chunk of this task so far (chunks 1..``chunk``)."""
        due = bool(self.restart_every) and chunk % self.restart_every == 0 and chunk < n_chunks
        if not due:
            return [False] * len(train_success)
        for s in train_success:
            if len(s) < chunk:
                raise ValueError(f"stalled_seeds needs every chunk of the task up to chunk {chunk}, got {len(s)}")
        window = chunk - 1 if self.restart_check == "last" else chunk - self.restart_every
        return [max(s[window:chunk]) < self.restart_below for s in train_success]

    def restart_attempt(self, chunk: int) -> int:
        """The number of the stall restart after this chunk (it picks the restart's keys and source)."""
        return chunk // self.restart_every

    def carried_chunks(self, chunks_of, tasks, task_chunks: list[dict]) -> int:
        """What the tasks recorded in ``task_chunks`` left unspent for the next (``carry_budget``): their
        own budgets (``chunks_of(task_id)``) less the chunks they ran (a recorded budget already holds what
        it was passed, so it is not the base)."""
        if not self.carry_budget:
            return 0
        return sum(chunks_of(tasks[q]) - tc["run"] for q, tc in enumerate(task_chunks))

    def restart_plan(self, task_start: str, position: int, attempt: int,
                     task: int | None = None) -> tuple[str, int | None]:
        """``(start, source_slot)`` of stall restart ``attempt`` (>= 1) of task id ``task`` at ``position``:
        the task start it begins with and the earlier slot whose network that start reads (None: the
        previous slot, as the first attempt). ``task_start``: the method's own start. ``task`` is needed
        only by a protocol whose restarts depend on the door (``pull_restart_start``)."""
        if self.pull_restart_start is not None and position >= 1 and attempt >= 1:
            if task is None:
                raise ValueError(f"protocol {self.name!r} restarts by the kind of door: restart_plan needs the task id")
            from door_mjx.tasks import TASKS, check_task_id

            if TASKS[check_task_id(task)].opening > 0:
                if self.pull_restart_start == "drawn":  # begins at no network, so it reads no slot
                    return "drawn", None
                return self.pull_restart_start, (None if attempt == 1 else (position - attempt) % position)
        restart_start = self.restart_task_start(task_start)
        if self.restart_source == "previous" or position < 1 or attempt < 1:
            return restart_start, None
        if self.restart_source == "earlier":
            return restart_start, (position - 1 - attempt) % position
        if attempt == 1:  # reset-then-earlier
            return restart_start, None
        return task_start, (position - attempt) % position


PAPER = TaskProtocol(name="paper")
# adaptive: the schedule the HN methods ran before the protocol was separate from them (docs/DECISIONS.md).
ADAPTIVE = TaskProtocol(name="adaptive", budget_scale=(1.0, 1.0, 5 / 3, 4 / 3, 7 / 6, 7 / 6), end_task_at=0.9,
                        carry_budget=True, restart_every=6, restart_check="window-best",
                        restart_start="previous-output-reset", restart_source="reset-then-earlier",
                        critic_reset=True)
# adaptive-embedding: adaptive for a hypernetwork that starts a task by its embedding alone (a chunked one,
# task start previous-embedding): the same budgets, early end, carry and stall check, but the restarts and
# the critic reset that solve the output layer replaced by what an embedding can do: the first restart of a
# task begins at a newly drawn embedding (a new network from the same hypernetwork, in place of the output
# reset), later ones at an earlier task's embedding, and the critic is the one the embedding generates.
ADAPTIVE_EMBEDDING = dataclasses.replace(ADAPTIVE, name="adaptive-embedding", restart_start="drawn",
                                         critic_reset=False)
# The -by-door entries (H18, docs/DECISIONS.md): the restart start chosen by the kind of door. At a pull door
# a restart keeps an earlier network whole (the previous task's first, then older ones), since resetting the
# output throws away the pull that a lever pull needs; at a push door every restart begins at the previous
# network with what would pull removed (its output reset; for an embedding, a drawn one).
ADAPTIVE_BY_DOOR = dataclasses.replace(ADAPTIVE, name="adaptive-by-door", restart_source="previous",
                                       pull_restart_start="previous")
ADAPTIVE_EMBEDDING_BY_DOOR = dataclasses.replace(ADAPTIVE_EMBEDDING, name="adaptive-embedding-by-door",
                                                 restart_source="previous", pull_restart_start="previous-embedding")
# adaptive-embedding-push-reset (H19): a chunked network with task heads restarts at a push door from the
# previous task's embedding with its own mean layer and log std at PPO's init (the store's output reset in an
# embedding's terms), and at a pull door from a drawn embedding, as adaptive-embedding with
# restart_source="previous" does at every door.
ADAPTIVE_EMBEDDING_PUSH_RESET = dataclasses.replace(
    ADAPTIVE_EMBEDDING, name="adaptive-embedding-push-reset", restart_source="previous",
    restart_start="previous-embedding-head-reset", pull_restart_start="drawn")
# adaptive-embedding-output-reset (H20): a full-size hypernetwork under the paper rule restarts at a push door
# from the previous network with its output layer reset (the head solve writes PPO's init into the task's
# generated output layer), and at a pull door from a drawn embedding: a push door needs what would pull
# removed, a lever pull a new direction (docs/DECISIONS.md, "H20").
ADAPTIVE_EMBEDDING_OUTPUT_RESET = dataclasses.replace(
    ADAPTIVE_EMBEDDING, name="adaptive-embedding-output-reset", restart_source="previous",
    restart_start="previous-output-reset", pull_restart_start="drawn")
PROTOCOLS = {p.name: p for p in (PAPER, ADAPTIVE, ADAPTIVE_EMBEDDING, ADAPTIVE_BY_DOOR, ADAPTIVE_EMBEDDING_BY_DOOR,
                                 ADAPTIVE_EMBEDDING_PUSH_RESET, ADAPTIVE_EMBEDDING_OUTPUT_RESET)}


def named(name: str) -> TaskProtocol:
    """The registered protocol ``name`` (ValueError naming the choices otherwise)."""
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; choose one of {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


def identify(protocol: TaskProtocol, method: str) -> str:
    """The registered name whose entry, as ``method`` takes it, has exactly ``protocol``'s fields, else
    ``custom``."""
    fields = lambda p: {k: v for k, v in dataclasses.asdict(p).items() if k != "name"}  # noqa: E731
    for name, p in PROTOCOLS.items():
        if fields(p.for_method(method)) == fields(protocol):
            return name
    return "custom"


def from_legacy(config: dict) -> dict:
    """A config dict recorded before the protocol was one object (its schedule as flat fields, the
    critic reset as hnppo.critic_start) with those fields moved into ``config["protocol"]``, named by
    :func:`identify`."""
    if "protocol" in config:
        return config
    config = dict(config)
    fields = {k: config.pop(k) for k in ("end_task_at", "carry_budget", "restart_every", "restart_below",
                                          "restart_check", "restart_start", "restart_source") if k in config}
    method = config.get("method", "hnppo")
    hn = config.get("hnppo") or {}
    fields["critic_reset"] = method == "hnppo" and hn.get("critic_start") == "reset"
    ups = tuple(config.get("updates_per_task") or ())
    # Its budgets are what ran; a non-uniform schedule is recorded as their ratio to the first task's.
    fields["budget_scale"] = tuple(u / ups[0] for u in ups) if len(set(ups)) > 1 else None
    proto = TaskProtocol(name="custom", **fields).for_method(method)
    proto = dataclasses.replace(proto, name=identify(proto, method))
    config["protocol"] = dataclasses.asdict(proto)
    return config


def protocol_from_dict(d: dict, method: str | None = None) -> TaskProtocol:
    """The TaskProtocol of its asdict form. With ``method``, one recorded as ``custom`` (it matched no
    entry when it ran) is named by today's registry: an entry added later for exactly what it ran names it,
    and an entry's meaning never changes, so a recorded name stays right."""
    d = dict(d)
    if isinstance(d.get("budget_scale"), list):
        d["budget_scale"] = tuple(d["budget_scale"])
    protocol = TaskProtocol(**d)
    if method is not None and protocol.name == "custom":
        protocol = dataclasses.replace(protocol, name=identify(protocol, method))
    return protocol


