"""Figures drawn from saved arrays (never from a live run), so they can be redrawn at will."""
from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _load(d: Path) -> dict:
    with np.load(d / "arrays.npz") as z:
        return {k: z[k] for k in z.files}


def plot_flight(d: str | Path) -> list[Path]:
    """3D trajectory against the reference, position errors, motor thrusts (and fault estimates)."""
    d = Path(d)
    a = _load(d)
    t, x, ref, u = a["t"], a["x"], a["ref"], a["u"]
    paths = []
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(ref[:, 1], ref[:, 2], ref[:, 3], "k--", lw=1, label="reference")
    ax.plot(x[:, 6], x[:, 8], x[:, 10], "C0", lw=1.5, label="flown")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend()
    paths.append(_save(fig, d / "trajectory3d.png"))

    fig, axs = plt.subplots(3, 1, sharex=True, figsize=(7, 6))
    for i, (k, name) in enumerate(((6, "x"), (8, "y"), (10, "z"))):
        axs[i].plot(t, x[:, k] - ref[:, i + 1])
        axs[i].set_ylabel(f"{name} error [m]")
        axs[i].grid(alpha=0.3)
    axs[-1].set_xlabel("time [s]")
    paths.append(_save(fig, d / "position_error.png"))

    fig, axs = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for i in range(u.shape[1]):
        axs[0].plot(t, u[:, i], lw=0.8, label=f"F{i + 1}")
    axs[0].set_ylabel("thrust command [N]")
    axs[0].legend(ncol=6, fontsize=7)
    for i in range(u.shape[1]):
        axs[1].plot(t, a["theta"][:, i], f"C{i}--", lw=0.8)
        axs[1].plot(t, a["theta_hat"][:, i], f"C{i}", lw=0.8)
    axs[1].set_ylabel("fault: true (--), estimate")
    axs[1].set_xlabel("time [s]")
    paths.append(_save(fig, d / "motors.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def redraw(d: str | Path) -> list[Path]:
    """Redraw whatever figures a result directory holds (dispatch on its summary's ``kind``)."""
    d = Path(d)
    if d.is_file():  # a live flight's log (companion run)
        from companion.app.logs import plot_log

        return plot_log(d)
    summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").exists() else {}
    kind = summary.get("kind", "flight")
    if kind == "flight":
        return plot_flight(d)
    from companion.experiments import campaigns

    return campaigns.redraw(kind, d)
