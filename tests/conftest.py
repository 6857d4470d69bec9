"""Test session setup: a per-session persistent JAX compilation cache, so identical programs (the env step
inside several trainer/eval programs, the same program built by several tests) compile once.
"""

import tempfile

import jax

_CACHE_DIR = tempfile.mkdtemp(prefix="hnppo_jax_test_cache_")
jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
