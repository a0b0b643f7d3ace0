"""The configuration files that ship with the package (installed as ``companion.configs``).

This folder holds data, not code: vehicle, controller, estimator, anomaly-detector, companion and
simulator settings, the scenarios and the shipped trained detectors. The build maps it into the
``companion`` package, so a wheel install reads the same files with :mod:`importlib.resources`
(:func:`companion.base.config.resolve`); a user's own files are given by path.
"""
