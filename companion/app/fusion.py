"""Fusion of the assembled measurement rows into the pipeline's estimator, on the autopilot clock.

The :class:`~companion.app.telemetry.MeasurementAssembler` keeps time-stamped rows (the 9 channels:
attitude, rates and position, NaN where a channel has no sample at that stamp; then the position
sample's vertical velocity, for the excitation's vertical-drop trigger); :func:`fuse` hands
the rows that are ready to :meth:`~companion.core.pipeline.FTCPipeline.observe` in time order. Which
rows are ready depends on the clock: in lockstep every row up to now (the link neither delays nor
reorders); in real time the complete rows, and the others once older than the link's delay spread
(:func:`fusion_lag_ms`), so a late sample can still join its row.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from companion.app.telemetry import VZ_COL
from companion.core.model import NY


#: no channel measured: the template of the newest values a fusion returns (copied, never written)
NAN_Y = np.full(NY, np.nan)


def fusion_lag_ms(meas, clock: str, tel) -> float:
    """How long an incomplete row waits for its missing samples [ms]: 0 in lockstep; in real time
    the link's delay spread (95th percentile) plus ``tel.fusion_lag_margin_ms``, within
    [``tel.fusion_lag_min_ms``, ``tel.fusion_lag_max_ms``], plus the least-delayed samples' own
    delay where round trips measured it (the autopilot clock then runs that much ahead of their
    stamps)."""
    if clock == "lockstep":
        return 0.0
    spread = min(tel.fusion_lag_max_ms, max(tel.fusion_lag_min_ms, meas.delay_spread_p95_ms + tel.fusion_lag_margin_ms))
    return spread + meas.link_delay_ms


def fuse(meas, pipe, clock: str, tel, now_ms: float, t0_ms: float,
         on_row: Callable[[float, np.ndarray], None] | None = None, step: bool = True,
         y: np.ndarray | None = None) -> np.ndarray:
    """Fuse the rows of ``meas`` that are ready at autopilot time ``now_ms`` into ``pipe`` (flight
    time: stamp minus ``t0_ms``); ``on_row(t, row)`` is called for each row the pipeline took (a
    late one is counted by the pipeline, its ``n_late_rows``). Returns the newest value of each
    channel among them (NaN where none), for the log and the reports: written into ``y`` if given
    (channels of no row keep what ``y`` held). ``step``: a control step's fusion, which counts its
    use of the latest samples (False: rows fused between steps, :func:`next_row_ready_ms`)."""
    if y is None:
        y = NAN_Y.copy()
    for t_ms, row in meas.take_rows(now_ms, fusion_lag_ms(meas, clock, tel)):
        t = (t_ms - t0_ms) / 1000.0
        channels = row[:NY]
        if not pipe.observe(t, channels, vz=float(row[VZ_COL])):
            continue
        ok = np.isfinite(channels)
        y[ok] = channels[ok]
        if on_row is not None:
            on_row(t, row)
    if step:
        meas.mark_used()  # freshness bookkeeping (stale-row counters) as take() keeps it
    return y


def next_row_ready_ms(meas, clock: str, tel, now_ms: float) -> float:
    """How long until the oldest row still buffered is ready to fuse by its age [ms] (0: it is;
    inf: no row is buffered). A row that completes earlier is ready on its sample's arrival."""
    t = meas.oldest_row_ms()
    if t is None:
        return math.inf
    return max(0.0, t + fusion_lag_ms(meas, clock, tel) - now_ms)


__all__ = ["fuse", "fusion_lag_ms", "next_row_ready_ms"]
