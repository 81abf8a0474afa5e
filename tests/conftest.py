"""Test configuration: float64, a persistent compilation cache, shared compiled runs."""

import os

import jax

jax.config.update("jax_enable_x64", True)
_cache = os.environ.get("SMCJAX_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
# the CLI (smcjax.cli.main) turns the persistent cache on too: point it at the same folder
os.environ.setdefault("SMCJAX_CACHE_DIR", os.path.abspath(_cache))
