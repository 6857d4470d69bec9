"""Test session setup.

Synchronous CPU dispatch: with asynchronous dispatch, XLA:CPU (jax 0.10.2) sometimes left a
`device_get` waiting forever on the trainer's chunk and evaluation results with every worker thread idle
(seen twice in the trainer tests on 2 cores); executing each program to completion before the next avoids
it and costs nothing measurable here, where the host waits for every result anyway.
"""

import jax

jax.config.update("jax_cpu_enable_async_dispatch", False)
