"""The live companion: a thin MAVLink shell around the pure core (``companion run``).

- :mod:`.settings`  -- ``configs/companion.yaml`` as a typed, frozen config
- :mod:`.link`      -- transports (UDP/TCP/serial), parser, typed messages, handlers, tlog
- :mod:`.telemetry` -- autopilot state and the 9-channel measurement with per-channel freshness
- :mod:`.plan`      -- the flight plan as one trajectory: takeoff, settle, mission, landing
- :mod:`.outputs`   -- motor (SET_ACTUATOR_CONTROL_TARGET) and body-rate (SET_ATTITUDE_TARGET) outputs
- :mod:`.session`   -- the I/O shell: connection, the fixed-rate loop and deadlines, the parts wired together
- :mod:`.sequence`  -- the flight sequence as a pure state machine (phases, transitions, how a run ends)
- :mod:`.failsafe`  -- the failsafe checks, pure (stale telemetry, link lost, OFFBOARD left, bad estimate, signals)
- :mod:`.reports`   -- fault estimates and in-flight reports to the ground (NAMED_VALUE_FLOAT, STATUSTEXT)
- :mod:`.commands`  -- COMMAND_LONG with retries, MAV_RESULT by name
- :mod:`.logs`      -- the signal log (CSV, written between steps, flushed), events (JSON lines), ``plot_log``
- :mod:`.warmup`    -- kernels compiled or loaded before connecting, ``companion warmup``, start-up times
- :mod:`.cli`       -- ``companion run``, ``companion warmup``
"""
