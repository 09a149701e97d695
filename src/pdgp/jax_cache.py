"""JAX's persistent compilation cache for the ``pdgp`` command line.

Compiling a LIP model's NLL + gradient takes tens of seconds on a small machine, as long as
dozens of its evaluations. The compiled programs of a fit take the data as arguments
(:mod:`pdgp.gp.objective`), so a later fit of the same kernel and subset size — in any process —
finds its programs in the cache instead of compiling them again.

The CLI calls :func:`enable` (importing :mod:`pdgp` does not: a library does not write into its
user's directories unasked). Where the cache lives:

* ``PDGP_JAX_CACHE`` in the environment: ``off`` (or ``0``, ``none``, empty) disables it, any
  other value is the directory;
* else, if JAX's own ``JAX_COMPILATION_CACHE_DIR`` is set (e.g. by the test suite), that one,
  untouched;
* else ``$XDG_CACHE_HOME/pdgp/jax`` (``~/.cache/pdgp/jax`` without XDG_CACHE_HOME).

Programs that compile in under :data:`MIN_COMPILE_SECONDS` are not stored. Entries are
JAX's (keyed by the program, the compiler options, the JAX version and the device), so a stale
entry is never used; deleting the directory is always safe.
"""

from __future__ import annotations

import os
from pathlib import Path

#: the environment variable that moves or disables the cache
ENV_VAR = "PDGP_JAX_CACHE"
#: values of :data:`ENV_VAR` that disable the cache
OFF_VALUES = ("off", "0", "none", "false", "")
#: programs compiling faster than this (seconds) are not written to the cache
MIN_COMPILE_SECONDS = 0.5


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/pdgp/jax``, or ``~/.cache/pdgp/jax``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "pdgp" / "jax"


def cache_dir() -> Path | None:
    """The directory :func:`enable` uses (None: disabled), from the environment (module docstring)."""
    value = os.environ.get(ENV_VAR)
    if value is not None:
        return None if value.strip().lower() in OFF_VALUES else Path(value).expanduser()
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    return default_dir()


def enable() -> Path | None:
    """Turn on JAX's persistent compilation cache in :func:`cache_dir` (created if missing).
    Returns the directory, or None when disabled or when it cannot be created (then JAX
    compiles as without a cache; nothing fails)."""
    import jax

    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.environ.get(ENV_VAR) is not None:
        jax.config.update("jax_compilation_cache_dir", str(path))
    if not os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return path
