"""PNG figures of a run, as the paper plots them (matplotlib, Agg backend; coordinator side only).

observer_error.png  ||w~_i(k)|| = ||x0(k) - w_i(k)||   (paper Fig. 2a, log scale)
observer_state.png  w_j(k) of one follower (Fig. 2b shows w_2)
tracking_error.png  e_i(k) = y_i(k) - y0(k)           (Fig. 3)
plant_state.png     x_j(k) of one follower (Fig. 4 shows x_2)
outputs.png         y0(k) and every y_i(k)
min_state.png       min_r x_i,r(k) per follower: positivity at a glance
Negative state entries are marked with red crosses and the region below zero is shaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from poscon.shared.record.trajectory import POSITIVITY_TOL, Trajectory


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _mark_negative(ax, k: np.ndarray, values: np.ndarray) -> int:
    """Shade y < 0 and cross every negative entry; returns how many were marked."""
    ax.axhspan(min(ax.get_ylim()[0], -1e-9), 0, color="red", alpha=0.06, lw=0)
    ax.axhline(0, color="k", lw=0.6)
    v = values.reshape(len(values), -1)
    kk, _ = np.nonzero(v < -POSITIVITY_TOL)
    if kk.size:
        ax.plot(k[kk], v[v < -POSITIVITY_TOL], "x", color="red", ms=4, label="negative entry")
    return int(kk.size)


def _components(ax, k: np.ndarray, values: np.ndarray, name: str) -> int:
    """One line per component of a (T+1, n) signal, negative entries marked; returns how many."""
    for r in range(values.shape[1]):
        ax.plot(k, values[:, r], label=f"{name},{r + 1}")
    return _mark_negative(ax, k, values)


def write_figures(traj: Trajectory, out_dir: str | Path, title: str = "", focus: int | None = None) -> list[Path]:
    """Write the figures into ``out_dir`` (created); returns the paths. ``focus``: the follower
    whose w and x are plotted (default 2 as in the paper, else the first)."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    k = traj.k
    ids = sorted(traj.followers)
    fid = focus if focus in traj.followers else (2 if 2 in traj.followers else ids[0])
    paths: list[Path] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    fig, ax = plt.subplots(figsize=(7, 4))
    for i in ids:
        err = np.linalg.norm(traj.x0 - traj.followers[i].w, axis=1)
        ax.semilogy(k, np.maximum(err, 1e-300), label=f"follower {i}")
    ax.set(xlabel="step k", ylabel="||x0 - w_i||", title=f"{title} observer errors (Fig. 2a)")
    ax.legend(fontsize=8)
    save(fig, "observer_error.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    _components(ax, k, traj.followers[fid].w, f"w_{fid}")
    ax.set(xlabel="step k", ylabel=f"w_{fid}(k)", title=f"{title} observer state of follower {fid} (Fig. 2b)")
    ax.legend(fontsize=8)
    save(fig, "observer_state.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    for i in ids:
        ax.plot(k, traj.followers[i].e.reshape(len(k), -1)[:, 0], label=f"e_{i}")
    ax.axhline(0, color="k", lw=0.6)
    ax.set(xlabel="step k", ylabel="e_i(k) = y_i - y0", title=f"{title} tracking errors (Fig. 3)")
    ax.legend(fontsize=8)
    save(fig, "tracking_error.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    nneg = _components(ax, k, traj.followers[fid].x, f"x_{fid}")
    ax.set(xlabel="step k", ylabel=f"x_{fid}(k)",
           title=f"{title} state of follower {fid} (Fig. 4)" + (f": {nneg} negative entries" if nneg else ""))
    ax.legend(fontsize=8)
    save(fig, "plant_state.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(k, traj.y0.reshape(len(k), -1)[:, 0], "k--", lw=2, label="leader y0")
    for i in ids:
        ax.plot(k, traj.followers[i].y.reshape(len(k), -1)[:, 0], label=f"y_{i}")
    ax.set(xlabel="step k", ylabel="output", title=f"{title} outputs")
    ax.legend(fontsize=8)
    save(fig, "outputs.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    for i in ids:
        ax.plot(k, traj.followers[i].x.min(axis=1), label=f"follower {i}")
    _mark_negative(ax, k, np.stack([traj.followers[i].x.min(axis=1) for i in ids], axis=1))
    ax.set(xlabel="step k", ylabel="min_r x_i,r(k)", title=f"{title} smallest state entry (positivity)")
    ax.legend(fontsize=8)
    save(fig, "min_state.png")
    return paths
