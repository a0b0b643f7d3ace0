"""``companion`` with an estimator whose output turns NaN at flight time T (for the estimator
failsafe test): ``python tests/harness/nan_companion.py --nan-at T run ARGS...``.

The flight is the normal ``companion run`` (:func:`companion.cli.main`) in its own process; only
the estimator the live companion builds is wrapped, after it is built, so the failsafe is
exercised end to end: fallback hover trim, STATUSTEXT, AUTO.LAND, exit 22. Test-only: it does
not ship in the package.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from companion.app import session  # noqa: E402
from companion.cli import main  # noqa: E402


class NanAfter:
    """An estimator whose output turns NaN once ``clock()`` (the flight time) reaches ``t_nan``."""

    def __init__(self, est, t_nan: float, clock):
        self.est, self.t_nan, self.clock = est, t_nan, clock

    def __getattr__(self, k):
        if k == "est":  # not yet set (copy/pickle build the object without __init__)
            raise AttributeError(k)
        return getattr(self.est, k)

    def reset(self, x0, theta0=None):
        self.est.reset(x0) if theta0 is None else self.est.reset(x0, theta0)

    def step(self, y, u, r_diag=None, **kw):
        x, th = self.est.step(y, u, r_diag, **kw)
        if self.clock() >= self.t_nan:
            return np.full_like(x, np.nan), th
        return x, th


def with_nan_estimator(t_nan: float) -> type:
    """The live Companion with its estimator wrapped in :class:`NanAfter` (flight time ``t``)."""

    class NanCompanion(session.Companion):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            est = NanAfter(self.est, t_nan, lambda: self.t)
            self.est = self.pipe.estimator = self.health.est = est

    return NanCompanion


def run(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="nan_companion", description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--nan-at", type=float, required=True, metavar="T",
                    help="flight time [s] from which the estimator's state output is NaN")
    args, rest = ap.parse_known_args(argv)
    session.Companion = with_nan_estimator(args.nan_at)  # what companion.cli's run imports
    return main(rest)


if __name__ == "__main__":
    raise SystemExit(run(sys.argv[1:]))
