"""Test session setup.

Synchronous CPU dispatch, as experiments.run_cl uses: the host waits for every result anyway, and it keeps
one program running at a time on the 2-core machines.
"""

import jax

jax.config.update("jax_cpu_enable_async_dispatch", False)
