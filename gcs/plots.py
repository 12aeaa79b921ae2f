"""Figures of a flight in the style of the paper's Fig. 2 (views) and Fig. 3 (errors, inputs).

matplotlib is imported lazily (the ``plots`` extra) with the file-only Agg backend.
Axes show north/east/up (up = -z of NED) so that the pictures read naturally.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from protocol.geometry import direction_distance, rotation_distance
from protocol.system import System

from .metrics import FlightLog

_VEHICLE_COLOURS = ("tab:blue", "tab:green", "tab:red", "tab:orange", "tab:purple", "tab:brown")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colour(i):
    return _VEHICLE_COLOURS[i % len(_VEHICLE_COLOURS)]


def vehicle_positions_of(system: System, log: FlightLog) -> np.ndarray:
    """x_i = x0 + R0 rho_i - l_i q_i for every row of the log, (K, n, 3)."""
    return log.x0[:, None, :] + np.einsum("kab,nb->kna", log.R0, system.attach) - system.link_length[None, :, None] * log.q


def plot_errors(system: System, log: FlightLog, path: str | Path) -> Path:
    """Fig. 3 (a)-(f): payload position, Psi_0, Psi_q, Psi_i, tensions, f_i and M_i."""
    plt = _pyplot()
    t = log.t
    fig, axes = plt.subplots(3, 2, figsize=(12, 11))
    ax = axes[0, 0]
    for k, name in enumerate(("north", "east", "down")):
        ax.plot(t, log.x0[:, k], color=("tab:blue", "tab:green", "tab:purple")[k], label=f"$x_0$ {name}")
        ax.plot(t, log.x0_des[:, k], "r--", lw=1)
    ax.set(title="(a) payload position ($x_0$ solid, $x_{0d}$ red dashed)", xlabel="t (s)", ylabel="m")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    ax.semilogy(t, np.maximum(rotation_distance(log.R0_des, log.R0), 1e-16))
    ax.set(title=r"(b) payload attitude error $\Psi_0=\frac{1}{2}\|R_0-R_{0d}\|^2$", xlabel="t (s)")
    ax = axes[1, 0]
    psi_q = direction_distance(log.q_des, log.q)
    for i in range(system.n):
        ax.semilogy(t, np.maximum(psi_q[:, i], 1e-16), color=_colour(i), label=f"link {i + 1}")
    ax.set(title=r"(c) link direction error $\Psi_{q_i}=\frac{1}{2}\|q_i-q_{id}\|^2$", xlabel="t (s)")
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    psi_r = rotation_distance(log.R_des, log.R)
    for i in range(system.n):
        ax.semilogy(t, np.maximum(psi_r[:, i], 1e-16), color=_colour(i), label=f"vehicle {i + 1}")
    ax.set(title=r"(d) vehicle attitude error $\Psi_i=\frac{1}{2}\|R_i-R_{ic}\|^2$", xlabel="t (s)")
    ax.legend(fontsize=8)
    ax = axes[2, 0]
    for i in range(system.n):
        ax.plot(t, log.tension[:, i], color=_colour(i), label=f"link {i + 1}")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set(title="(e) link tension", xlabel="t (s)", ylabel="N")
    ax.legend(fontsize=8)
    ax = axes[2, 1]
    for i in range(system.n):
        ax.plot(t, log.thrust[:, i], color=_colour(i), label=f"$f_{i + 1}$ (N)")
        if log.moment is not None:
            ax.plot(t, np.linalg.norm(log.moment[:, i], axis=1), color=_colour(i), ls=":", label=f"$|M_{i + 1}|$ (N m)")
    ax.set(title="(f) vehicle thrust $f_i$ and moment $|M_i|$", xlabel="t (s)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_views(system: System, log: FlightLog, path: str | Path, snapshot_times=(0, 1.66, 3.33, 5, 6.66, 8.33, 10)) -> Path:
    """Fig. 2: 3-D perspective, top and side views; desired red, actual blue, snapshots of the vehicles."""
    plt = _pyplot()
    xi = vehicle_positions_of(system, log)
    attach = log.x0[:, None, :] + np.einsum("kab,nb->kna", log.R0, system.attach)
    # plot coordinates: north, east, up
    def neu(p):
        return p[..., 0], p[..., 1], -p[..., 2]

    snaps = [int(np.argmin(abs(log.t - ts))) for ts in snapshot_times if ts <= log.t[-1] + 1e-9]
    fig = plt.figure(figsize=(12, 10))
    ax3 = fig.add_subplot(2, 2, (1, 2), projection="3d")
    top = fig.add_subplot(2, 2, 3)
    side = fig.add_subplot(2, 2, 4)
    for ax, axes_idx in ((top, (1, 0)), (side, (1, 2))):
        d = np.stack(neu(log.x0_des), -1)
        a = np.stack(neu(log.x0), -1)
        ax.plot(d[:, axes_idx[0]], d[:, axes_idx[1]], "r-", lw=1, label="desired payload")
        ax.plot(a[:, axes_idx[0]], a[:, axes_idx[1]], "b-", lw=1, label="payload")
        for k in snaps:
            v = np.stack(neu(xi[k]), -1)
            p = np.stack(neu(attach[k]), -1)
            for i in range(system.n):
                ax.plot([v[i, axes_idx[0]], p[i, axes_idx[0]]], [v[i, axes_idx[1]], p[i, axes_idx[1]]], "k-", lw=0.6)
                ax.plot(v[i, axes_idx[0]], v[i, axes_idx[1]], "o", color=_colour(i), ms=3)
            loop = np.vstack([p, p[:1]])
            ax.plot(loop[:, axes_idx[0]], loop[:, axes_idx[1]], "b-", lw=0.8)
            if ax is top:
                ax.annotate(f"t={log.t[k]:.2f}", (a[k, 1], a[k, 0]), fontsize=7)
        ax.set_aspect("equal", adjustable="datalim")
    top.set(title="top view", xlabel="east (m)", ylabel="north (m)")
    side.set(title="side view", xlabel="east (m)", ylabel="up (m)")
    top.legend(fontsize=8)
    n_, e_, u_ = neu(log.x0_des)
    ax3.plot(e_, n_, u_, "r-", lw=1)
    n_, e_, u_ = neu(log.x0)
    ax3.plot(e_, n_, u_, "b-", lw=1)
    for k in snaps:
        vn, ve, vu = neu(xi[k])
        pn, pe, pu = neu(attach[k])
        for i in range(system.n):
            ax3.plot([ve[i], pe[i]], [vn[i], pn[i]], [vu[i], pu[i]], "k-", lw=0.6)
        ax3.scatter(ve, vn, vu, c=[_colour(i) for i in range(system.n)], s=8)
        ax3.plot(np.append(pe, pe[0]), np.append(pn, pn[0]), np.append(pu, pu[0]), "b-", lw=0.8)
    ax3.set(title="3-D perspective (red desired, blue actual)", xlabel="east (m)", ylabel="north (m)", zlabel="up (m)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
