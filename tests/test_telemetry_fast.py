"""The clock estimator's statistics in plain floats give numpy's numbers, bit for bit."""
import random
import struct
from collections import deque

import numpy as np

from companion.app.telemetry import percentile95, theil_sen_slope


def _numpy_theil_sen(t, y):
    t, y = np.array(t), np.array(y)
    i, j = np.triu_indices(len(t), 1)
    dt = t[j] - t[i]
    ok = dt > 0
    return float(np.median((y[j] - y[i])[ok] / dt[ok])) if ok.any() else None


def _b(x):
    return None if x is None else struct.pack("<d", x)


def test_percentile95_is_numpys():
    rng = random.Random(1)
    for n in list(range(1, 60)) + [rng.randrange(60, 401) for _ in range(300)] + [400] * 50:
        kind = rng.randrange(3)
        if kind == 0:
            v = [rng.expovariate(1.0) * 10 ** rng.randint(-3, 3) for _ in range(n)]
        elif kind == 1:
            v = [float(rng.randrange(5)) for _ in range(n)]  # ties
        else:
            v = [rng.uniform(-1e3, 1e3) for _ in range(n)]
        d = deque(v, maxlen=400)
        want = float(np.percentile(np.fromiter(d, float), 95))
        assert _b(percentile95(d)) == _b(want), f"n={n}: {percentile95(d)!r} != {want!r}"


def test_theil_sen_is_numpys():
    rng = random.Random(2)
    for _ in range(2000):
        n = rng.randrange(1, 21)
        t = sorted(rng.choice((float(rng.randrange(6)), rng.uniform(0, 1e4))) for _ in range(n))
        y = [rng.gauss(0, 3) for _ in range(n)]
        want = _numpy_theil_sen(t, y)
        assert _b(theil_sen_slope(t, y)) == _b(want), f"t={t} y={y}"
    assert theil_sen_slope([1.0, 1.0], [0.0, 5.0]) is None


def test_position_frame_is_the_cores():
    from companion.core.frames import ned_to_core, ned_to_core_xyz

    rng = random.Random(3)
    for _ in range(200):
        v = [rng.uniform(-1e4, 1e4), rng.choice((0.0, -0.0, rng.uniform(-5, 5))), rng.uniform(-50, 50)]
        assert [struct.pack("<d", x) for x in ned_to_core_xyz(*v)] == [struct.pack("<d", x) for x in ned_to_core(v)]
