"""The shared base: what both the companion and sim-bridge stand on.

- :mod:`~companion.base.config`: typed, frozen, validated YAML configs and the one loader
  :func:`~companion.base.config.load` (``load(kind, name, **overrides)``);
- :mod:`~companion.base.mavio`: MAVLink I/O primitives (write sink, ``.tlog`` recorder, link errors);
- :mod:`~companion.base.security`: MAVLink 2 signing keys, allowlists, link policy;
- :mod:`~companion.base.px4`: PX4's flight-mode numbers and their HEARTBEAT encoding;
- :mod:`~companion.base.net`: local socket helpers (a free port).

Nothing here imports ``companion.core``, ``companion.app``, ``companion.experiments`` or
``sim_bridge`` (the dependency rule in docs/architecture.md).
"""
