"""In-process experiment shell around the core: a plant of :mod:`sim_bridge.plants` flown by the
pipeline (``flight``), campaigns of such flights (``campaigns``, ``motor_sweep``, ``rotor_loss``,
``sensor_faults``, ``anomaly_exp``), the real-log experiments (``esn_real``, ``aekf_real``), run
locally or on Dask (``execution``); each registers the figures it draws from its saved arrays with
``figures``, which ``companion plot DIR`` calls. The command line is :mod:`companion.cli`'s."""
