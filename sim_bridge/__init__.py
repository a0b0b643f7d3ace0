"""Bundled stand-in for a PX4 flight controller: the plant (physics) and, on top, a MAVLink vehicle."""
from companion.base import kernel_cache as _kernel_cache  # noqa: F401 (numba's cache keyed by the sources, before numba loads)
