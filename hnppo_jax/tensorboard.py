"""A study's progress as TensorBoard curves: ``TensorBoardLog(folder, seeds)`` is an ``on_progress`` callback
of :func:`hnppo_jax.study.run_study`.

Per seed, at every chunk (step: the seed's policy steps since the study began): eval success, train
success, train reward, policy steps/s, the task's stall restarts so far and its non-finite counts; after
every task, the R matrix so far as an image (mean over seeds, one cell per (row, task)).

The events are written with tensorboardX's record writer in the caller's thread and flushed at every
chunk, so a failed write (a full disk) raises where the study can report it like its other outputs
(tensorboardX's ``SummaryWriter`` writes from a background thread, where an error is lost and a full queue
blocks). Every start of a study writes a new event file whose first event purges every step after the
one it starts from (a resumed study's checkpoint), so the curves continue without a duplicated step (TensorBoard's own purge,
as ``SummaryWriter(purge_step=...)`` writes it).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

CELL = 24  # pixels per R cell in the image


class TensorBoardLog:
    """Writes into ``folder`` (created at the first event). ``seeds``: the study's, in order."""

    def __init__(self, folder: Path, seeds):
        self.folder = Path(folder)
        self.seeds = [int(s) for s in seeds]
        self._writer = None
        self._rows: list[list[float]] = []

    # ------------------------------------------------------------------ writing

    def _open(self, purge_after: int | None):
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto import event_pb2

        self.folder.mkdir(parents=True, exist_ok=True)
        # one file per start; the suffix keeps two starts in one second apart, in order (TensorBoard reads the
        # files sorted by name, and a later file's purge applies to what the earlier ones wrote)
        self._writer = EventsWriter(os.path.join(str(self.folder), "events"), f".{time.time_ns()}")
        if purge_after is not None:
            self._write(event_pb2.Event(step=purge_after + 1, wall_time=time.time(),
                                        session_log=event_pb2.SessionLog(status=event_pb2.SessionLog.START)))

    def _write(self, event) -> None:
        self._writer.write_event(event)

    def _scalar(self, tag: str, value: float, step: int) -> None:
        from tensorboardX import summary
        from tensorboardX.proto import event_pb2

        self._write(event_pb2.Event(wall_time=time.time(), step=int(step), summary=summary.scalar(tag, float(value))))

    def _image(self, tag: str, image: np.ndarray, step: int) -> None:
        from tensorboardX import summary
        from tensorboardX.proto import event_pb2

        self._write(event_pb2.Event(wall_time=time.time(), step=int(step),
                                    summary=summary.image(tag, image, dataformats="HWC")))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    # ------------------------------------------------------------------ events

    def __call__(self, event: dict) -> None:
        try:
            self._log(event)
        except OSError as exc:  # a full disk: the study ends as for its other outputs (docs/RELIABILITY.md)
            from hnppo_jax.study import _write_failed

            self._writer = None
            raise _write_failed(exc, f"the TensorBoard events in {self.folder}", self.folder.parent) from exc

    def _log(self, event: dict) -> None:
        kind = event["kind"]
        if kind == "start":
            self._rows = [list(np.mean(r, axis=0)) for r in event.get("rows", [])]
            # whatever an earlier start wrote past this start's steps is purged (a resumed study, or one begun
            # again after a failure before its first checkpoint)
            self._open(event["env_steps"])
            return
        if self._writer is None:
            self._open(None)
        step = event["env_steps"]
        if kind == "chunk":
            for s, seed in enumerate(self.seeds):
                prefix = f"seed_{seed}"
                self._scalar(f"{prefix}/eval_success", event["success"][s], step)
                self._scalar(f"{prefix}/train_success", event["train_success"][s], step)
                self._scalar(f"{prefix}/train_reward", event["reward"][s], step)
                self._scalar(f"{prefix}/restarts", event["restarts"][s], step)
                self._scalar(f"{prefix}/nonfinite_updates", event["nonfinite_updates"][s], step)
                self._scalar(f"{prefix}/nonfinite_resets", event["nonfinite_resets"][s], step)
            self._scalar("policy_steps_per_s", event["steps_per_s"], step)
            self._scalar("task_position", event["position"], step)
        elif kind == "task":
            self._rows.append(list(np.mean(np.asarray(event["row"], np.float64), axis=0)))
            self._image("R_matrix", r_image(self._rows), step)
        self._writer.flush()


def r_image(rows) -> np.ndarray:
    """``[H, W, 3]`` uint8: the rows of R so far (values in [0, 1]) as gray cells, one ``CELL`` square each,
    the rows not yet trained left black."""
    rows = np.asarray(rows, np.float64)
    n = rows.shape[1]
    full = np.zeros((n, n))
    full[:rows.shape[0]] = rows
    cells = np.clip(np.round(full * 255), 0, 255).astype(np.uint8)
    img = np.kron(cells, np.ones((CELL, CELL), np.uint8))
    return np.repeat(img[:, :, None], 3, axis=2)

