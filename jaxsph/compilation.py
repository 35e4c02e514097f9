"""JAX's persistent compilation cache, on by default, and a count of what a process compiled.

A run compiles some fifty XLA programs before its first step (the h solve, the forces, the neighbour search,
the chunk of steps; most of its start-up on a CPU).  JAX's persistent compilation cache keeps them on disk,
so a second run of the same problem (the same shapes and static capacities) loads them instead of compiling.
jaxsph turns it on where it starts a run (``initial_state``, the command line's verbs):

- in ``$XDG_CACHE_HOME/jaxsph/jax`` (default ``~/.cache/jaxsph/jax``);
- ``JAXSPH_COMPILATION_CACHE=<folder>`` puts it there instead, ``JAXSPH_COMPILATION_CACHE=off`` (or ``0``,
  ``false``, ``no``) leaves it off;
- a cache set up for JAX itself (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is left as it is.

Programs that compile in less than ``MIN_COMPILE_SECONDS`` are not stored (JAX's default is 1 s, which
leaves out most of a run's small programs).  The cache is trusted input: do not share its folder with users
you do not trust (see JAX's documentation of ``set_cache_dir``).

``counts()`` returns how many programs this process compiled, in how many seconds, and how many it loaded from
the cache (the command line prints them with ``--verbose``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

#: the environment variable with the cache folder, or ``off``
ENV = "JAXSPH_COMPILATION_CACHE"
OFF = ("off", "0", "false", "no", "none")
#: programs compiled faster than this are not written to the cache
MIN_COMPILE_SECONDS = 0.2

_state = {"checked": False, "dir": None}
_counts = {"requests": 0, "seconds": 0.0, "hits": 0}


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jaxsph" / "jax"


def enable() -> str | None:
    """Turn the persistent cache on (once per process; see the module docstring) and start counting
    compilations.  Returns the cache folder in use, or None when it is off."""
    import jax

    _listen()
    if _state["checked"]:
        return _state["dir"]
    _state["checked"] = True
    current = jax.config.jax_compilation_cache_dir
    if current:                                # the user's own JAX set-up wins
        _state["dir"] = current
        return current
    wish = os.environ.get(ENV, "").strip()
    if wish.lower() in OFF:
        return None
    folder = Path(wish).expanduser() if wish else default_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:                            # (a read-only home: run without the cache)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    _state["dir"] = str(folder)
    return _state["dir"]


@dataclass(frozen=True)
class Counts:
    """Compilations of this process so far: programs compiled by XLA, programs loaded from the persistent cache
    instead, and the seconds both took (JAX's backend-compile events, which cover the cache look-ups)."""
    compiles: int
    seconds: float
    cache_hits: int

    def __sub__(self, other: Counts) -> Counts:
        return Counts(self.compiles - other.compiles, self.seconds - other.seconds,
                      self.cache_hits - other.cache_hits)

    def describe(self) -> str:
        return (f"{self.compiles} programs compiled, {self.cache_hits} loaded from the compilation cache "
                f"({self.seconds:.1f} s)")


def counts() -> Counts:
    return Counts(_counts["requests"] - _counts["hits"], _counts["seconds"], _counts["hits"])


def _listen():
    """Register the counters with ``jax.monitoring`` (once)."""
    if _state.get("listening"):
        return
    from jax import monitoring

    def duration(event, seconds, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            _counts["requests"] += 1
            _counts["seconds"] += seconds

    def event(name, **kwargs):
        if name == "/jax/compilation_cache/cache_hits":
            _counts["hits"] += 1

    monitoring.register_event_duration_secs_listener(duration)
    monitoring.register_event_listener(event)
    _state["listening"] = True
