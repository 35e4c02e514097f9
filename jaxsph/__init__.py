"""jaxsph: differentiable SPH with physical viscosity (Sijacki & Springel 2006) in JAX."""
from .state import Config, HydroConfig, NeighbourBackend, Params, Precision, State
from .kernels import Kernel

__version__ = "0.1.0"

__all__ = ["Config", "HydroConfig", "NeighbourBackend", "Params", "Precision", "State", "Kernel", "__version__"]
