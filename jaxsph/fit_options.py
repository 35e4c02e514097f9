"""The choices of a fit that both the ``[fit]`` validation (``config``) and ``calibrate`` know, importable
without jax or optax: the analytic flows a fit can target and the optimiser names.  (The parameters a fit
varies are ``state.PARAMETERS``; the snapshot fields it compares, ``io.SNAPSHOT_FIELDS``.)
"""
from __future__ import annotations

#: analytic flows of ``jaxsph.analytic`` a fit can target (``calibrate.ProfileTarget``); each is also the
#: built-in problem whose initial conditions it needs
PROFILES = ("couette", "poiseuille", "shear_wave")
#: learning rate (in log space) of the optimisers other than L-BFGS
LEARNING_RATE = 0.05


def optax_optimizer(name: str):
    """The optax factory of optimiser ``name`` ("adam", "sgd", ...), or None for "lbfgs" (``calibrate.fit``
    drives optax's L-BFGS direction itself).  ``ValueError`` (callers prefix the key and the name) if optax
    has no such optimiser."""
    if name == "lbfgs":
        return None
    import optax

    make = getattr(optax, name, None)
    if make is None or not callable(make) or name.startswith("_"):
        raise ValueError("not an optax optimiser (e.g. 'lbfgs', 'adam', 'sgd')")
    return make
