"""jaxsph: differentiable SPH with physical viscosity (Sijacki & Springel 2006) in JAX.

The public API: what a notebook or script calls, importable from ``jaxsph`` itself::

    from jaxsph import Config, Params, problems, simulate

The names are resolved lazily (PEP 562), so ``import jaxsph`` -- and ``python -m jaxsph --help`` -- imports
neither jax nor jax-md; the first use of a name imports the module that defines it.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> the module that defines it (relative to the package)
_EXPORTS = {
    # the three kinds of data and the static choices
    "Config": "state", "HydroConfig": "state", "ViscosityConfig": "state", "ViscosityModel": "state",
    "NeighbourBackend": "state", "TimeStepping": "state", "Params": "state", "Precision": "state", "State": "state",
    "CoolingConfig": "state", "CoolingModel": "state", "FeedbackConfig": "state", "StarFormationConfig": "state",
    "StarFormationModel": "state", "BoundaryConfig": "state", "WallTreatment": "state", "Kernel": "kernels",
    "CosmologyConfig": "cosmology",
    # building and stepping a run
    "initial_state": "initial", "initial_state_from_ic": "initial", "make_step": "integrate",
    "simulate": "runner", "run_steps": "runner", "NumericalError": "runner",
    # calibration
    "DifferentiableRun": "differentiable", "fit": "calibrate", "FitResult": "calibrate",
    "snapshot_target": "calibrate", "profile_target": "calibrate", "xray_map_target": "calibrate",
    # files and configurations
    "read_snapshot": "io", "write_snapshot": "io", "read_initial_conditions": "io",
    "load_config": ("config", "load"), "RunSpec": "config", "ConfigError": "config",
    "InitialConditions": "ics",
}
#: submodules users reach as ``jaxsph.problems`` etc.
_MODULES = ("problems", "analytic", "diagnostics", "gravity", "kernels", "cooling", "feedback", "star_formation",
            "analysis", "arrangements", "glass", "walls", "cosmology", "cosmic_ics", "halos", "treepm")

__all__ = sorted(_EXPORTS) + list(_MODULES) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        where = _EXPORTS[name]
        module, attr = where if isinstance(where, tuple) else (where, name)
        value = getattr(importlib.import_module(f".{module}", __name__), attr)
        globals()[name] = value
        return value
    if name in _MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
