"""Detection and prediction scores: confusion counts, Matthews correlation (paper eq. 18), NRMSE
(paper eq. 16)."""
from __future__ import annotations

import math

import numpy as np


def confusion(pred: np.ndarray, truth: np.ndarray) -> dict[str, int]:
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    return {"tp": int(np.sum(pred & truth)), "fp": int(np.sum(pred & ~truth)),
            "tn": int(np.sum(~pred & ~truth)), "fn": int(np.sum(~pred & truth))}


def mcc(pred: np.ndarray, truth: np.ndarray) -> float:
    """Matthews correlation coefficient, paper eq. (18); 0 when a marginal is empty."""
    c = confusion(pred, truth)
    tp, fp, tn, fn = (float(c[k]) for k in ("tp", "fp", "tn", "fn"))
    den = math.sqrt((tp + fp) * (tp + fn) * (tn + fp) * (tn + fn))
    return 0.0 if den == 0 else (tp * tn - fp * fn) / den


def nrmse(pred: np.ndarray, target: np.ndarray) -> float:
    """Paper eq. (16): RMS error over the target's range (finite pairs only)."""
    pred, target = np.asarray(pred, float), np.asarray(target, float)
    ok = np.isfinite(pred) & np.isfinite(target)
    rng = np.max(target[ok]) - np.min(target[ok])
    return float(np.sqrt(np.mean((pred[ok] - target[ok]) ** 2)) / rng) if rng > 0 else float("nan")
