"""The six DoorGym tasks of the seed paper (Table 1), as data.

A task is three signs, not a separate model: which side the hinge is on, which way the door opens, and
whether the handle is a pull bar or a latched lever. Everything the scene needs follows from them, so a task
index can be a traced integer inside a compiled program.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

PULL, LEVER = 0, 1


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    handle: int  # PULL or LEVER
    hinge_side: int  # +1: hinge on the robot's right (+y), -1: on its left (-y)
    opening: int  # +1: opens toward the robot (pull), -1: away from it (push)

    @property
    def door_range(self) -> tuple[float, float]:
        # Opening toward the robot is a positive rotation about +z for a right hinge; mirror for left.
        sign = self.hinge_side * self.opening
        return (0.0, 1.57) if sign > 0 else (-1.57, 0.0)


TASKS: tuple[Task, ...] = (
    Task("pull-right-pull", PULL, +1, +1),
    Task("pull-left-pull", PULL, -1, +1),
    Task("lever-right-pull", LEVER, +1, +1),
    Task("lever-left-pull", LEVER, -1, +1),
    Task("lever-right-push", LEVER, +1, -1),
    Task("lever-left-push", LEVER, -1, -1),
)
NUM_TASKS = len(TASKS)


def task_table() -> dict[str, jnp.ndarray]:
    """Per-task columns, indexable by a traced task id."""
    return {
        "handle": jnp.asarray([t.handle for t in TASKS], jnp.int32),
        "hinge_side": jnp.asarray([t.hinge_side for t in TASKS], jnp.float32),
        "opening": jnp.asarray([t.opening for t in TASKS], jnp.float32),
        "door_range": jnp.asarray(np.array([t.door_range for t in TASKS]), jnp.float32),
    }


def check_task_id(task: int) -> int:
    if isinstance(task, bool) or not isinstance(task, (int, np.integer)):
        raise ValueError(f"task id must be an int in [0, {NUM_TASKS}), got {task!r}")
    if not 0 <= int(task) < NUM_TASKS:
        raise ValueError(f"task id must be in [0, {NUM_TASKS}), got {task}")
    return int(task)
