"""In-process experiment shell around the core (plant from sim_bridge.physics)."""
