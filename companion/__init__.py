"""Fault-tolerant flight-control companion (Diget, Hasan, Manoonpong): ESN -> AEKF -> NMPC."""
__version__ = "0.1.0"
