"""Measurement sources that read files (flight logs): the I/O the pure core does not do."""
