"""Test session setup.

Synchronous CPU dispatch, as experiments.run_cl uses: the host waits for every result anyway, and it keeps
one program running at a time on the 2-core machines. Offscreen OpenGL for the render tests.
"""

from experiments.render import choose_gl

choose_gl()  # MUJOCO_GL is read when mujoco is imported: set it (as the render command does) before that

import jax  # noqa: E402

jax.config.update("jax_cpu_enable_async_dispatch", False)
