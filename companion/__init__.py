"""Fault-tolerant flight-control companion (Diget, Hasan, Manoonpong): ESN -> AEKF -> NMPC."""
from companion.base.kernel_cache import configure as _configure_kernel_cache

__version__ = "0.1.0"
_configure_kernel_cache()  # before numba is imported: compiled kernels keyed by their sources
