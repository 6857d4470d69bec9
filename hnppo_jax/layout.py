"""Where a study's seeds run: one device, or the seed axis split over a mesh of devices (and processes).

Every program of a study is a function vmapped over seeds; seeds never talk to each other. So the seed
axis shards with no collective at all: :func:`seed_program` wraps the vmapped function in ``jax.shard_map``
over a one-axis ``Mesh`` named ``"seeds"``, each device running the same per-seed program on its own
seeds. Inside a shard the MuJoCo C backend's ``pure_callback`` is called once per device with that
device's envs only (XLA:CPU runs the devices' programs side by side), so both physics engines shard.

A seed's keys come from its seed value alone (:func:`hnppo_jax.train.seed_key`) and the per-seed program is
the same on every layout; what changes is how many seeds each device's program vmaps, and with it XLA's
float32 rounding, exactly as when the seed list changes (docs/SCALING.md).

Multi-process (``jax.distributed``): the mesh spans every process's devices; each process passes the same
host values in, computes its own seeds, and :func:`to_host` gathers the per-seed outputs on every process
(``multihost_utils.process_allgather``) so the host-side study code sees whole arrays. Files are written
by process 0 only (:func:`is_writer`).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable

SEED_AXIS = "seeds"


@dataclasses.dataclass(frozen=True)
class SeedLayout:
    """``devices``: how many devices the seed axis is split over (1: today's single-device programs,
    unchanged). In a multi-process run it counts the devices of all processes."""

    devices: int = 1

    def __post_init__(self):
        if isinstance(self.devices, bool) or not isinstance(self.devices, int) or self.devices < 1:
            raise ValueError(f"SeedLayout.devices must be a positive int, got {self.devices!r}")

    @property
    def sharded(self) -> bool:
        return self.devices > 1

    def check(self, n_seeds: int) -> None:
        """A clear error, before anything is compiled, when the seeds cannot be laid out."""
        import jax

        if n_seeds % self.devices:
            raise ValueError(f"{n_seeds} seed(s) do not split evenly over --devices {self.devices}; "
                             f"give a multiple of {self.devices} seeds")
        have = jax.device_count()
        if self.devices > have:
            raise ValueError(f"--devices {self.devices}: only {have} {jax.default_backend()} device(s) are visible "
                             f"(on CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N makes N)")
        if jax.process_count() > 1 and self.devices != have:
            raise ValueError(f"--devices {self.devices}: a multi-process run shards over every process's devices; "
                             f"give --devices {have}")

    def mesh(self):
        import jax
        import numpy as np
        from jax.sharding import Mesh

        return Mesh(np.asarray(jax.devices()[: self.devices]), (SEED_AXIS,))


def seed_program(fn: Callable, in_axes: tuple, layout: SeedLayout | None = None) -> Callable:
    """``jit(vmap(fn, in_axes))``, with the vmapped axis sharded over ``layout``'s mesh when it has more
    than one device (arguments with axis ``None`` are replicated; every output has the seed axis first)."""
    import jax
    from jax.sharding import PartitionSpec as P

    batched = jax.vmap(fn, in_axes=in_axes)
    if layout is None or not layout.sharded:
        return jax.jit(batched)
    specs = tuple(P() if axis is None else P(SEED_AXIS) for axis in in_axes)
    # check_vma=False: the per-seed code has no collectives, so JAX's tracking of which values vary over
    # the mesh axis (which would ask every loop carry to be marked) buys nothing here.
    return jax.jit(jax.shard_map(batched, mesh=layout.mesh(), in_specs=specs, out_specs=P(SEED_AXIS),
                                 check_vma=False))


def place(tree: Any, layout: SeedLayout | None) -> Any:
    """Host or single-device per-seed arrays onto the layout (seed axis first); unchanged on one device."""
    if layout is None or not layout.sharded:
        return tree
    import jax
    from jax.sharding import NamedSharding, PartitionSpec as P

    sharding = NamedSharding(layout.mesh(), P(SEED_AXIS))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def to_host(tree: Any) -> Any:
    """Every leaf as a whole numpy array on this process (gathered across processes when needed)."""
    import jax
    import numpy as np

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    return jax.tree_util.tree_map(one, tree)


def is_writer() -> bool:
    """Whether this process writes the study's files (process 0; always in a single-process run)."""
    import jax

    return jax.process_index() == 0


def initialize_distributed() -> bool:
    """``jax.distributed.initialize`` when the environment describes a multi-process run; returns whether it
    did. Reads ``HNPPO_COORDINATOR`` (host:port), ``HNPPO_NUM_PROCESSES`` and ``HNPPO_PROCESS_ID``, else
    leaves detection to JAX (SLURM, Open MPI, ... when ``HNPPO_DISTRIBUTED=1``). On CPU the collectives
    that gather results go over gloo."""
    import jax

    coordinator = os.environ.get("HNPPO_COORDINATOR")
    if coordinator is None and os.environ.get("HNPPO_DISTRIBUTED") != "1":
        return False
    # Before any backend starts (asking for the backend would start it); it only matters on CPU.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator is None:
        jax.distributed.initialize()
        return True
    try:
        n, pid = int(os.environ["HNPPO_NUM_PROCESSES"]), int(os.environ["HNPPO_PROCESS_ID"])
    except (KeyError, ValueError) as exc:
        raise ValueError("HNPPO_COORDINATOR is set: HNPPO_NUM_PROCESSES and HNPPO_PROCESS_ID must be integers") from exc
    if not 0 <= pid < n:
        raise ValueError(f"HNPPO_PROCESS_ID={pid} must be in [0, HNPPO_NUM_PROCESSES={n})")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=n, process_id=pid)
    return True
