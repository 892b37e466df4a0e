"""PNG figures of a run, as the paper plots them (matplotlib, Agg; coordinator side only).

observer_error.png  ||w~_i(k)|| = ||x0(k) - w_i(k)||   (paper Fig. 2a, log scale)
observer_state.png  w_j(k) of one follower (Fig. 2b shows w_2)
tracking_error.png  e_i(k) = y_i(k) - y0(k)           (Fig. 3)
plant_state.png     x_j(k) of one follower (Fig. 4 shows x_2)
outputs.png         y0(k) and every y_i(k)
min_state.png       min_r x_i,r(k) per follower: positivity at a glance
Negative state entries are marked with red crosses and the region below zero is shaded.

Long series are drawn through :func:`envelope`: per pixel column of the axes, the smallest and
the largest sample it covers, in time order. A line through those points spans, in every pixel
column, the same range as the full line (each column reaches its samples' extremes, and
consecutive columns join), so a single-step spike still shows, on linear and log axes alike (log
is monotone: the extremes are the same samples). Negative-entry crosses are drawn one per pixel
column and component that holds a negative entry, at that column's most negative sample: every
column with a negative entry is marked; the count in the title is over all entries.

matplotlib is imported only when a figure is made (``make_figures``), without pyplot: figures are
plain ``matplotlib.figure.Figure`` objects on an Agg canvas, never registered with a GUI.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from poscon.shared.record import derived
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.trajectory import Trajectory

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FIGSIZE = (7.0, 4.0)
"""Inches."""
DPI = 110
# Fixed margins instead of tight_layout (which draws every figure once more to measure it): room
# for the tick labels, the axis labels and a one-line title at this size.
_MARGINS = {"left": 0.115, "right": 0.975, "bottom": 0.12, "top": 0.92}
WIDTH_PX = round((_MARGINS["right"] - _MARGINS["left"]) * FIGSIZE[0] * DPI)
"""The axes' width in pixels: the number of envelope columns (the data span a little less, inside
the axes' margins, so a column never covers more than one pixel)."""
_PNG_COMPRESSION = 1
"""zlib level of the PNGs: Pillow's default (6) compresses much slower for files only a little smaller."""
_LOG_Y = {"observer_error"}
_TICKS = 10
NAMES = ("observer_error", "observer_state", "tracking_error", "plant_state", "outputs", "min_state")


def _runs(v: np.ndarray, width: int) -> tuple[np.ndarray, int, int]:
    """v (n, r) cut into runs of c = ceil(n / width) samples: (blocks (runs, c, r), c, runs). The
    last run is padded with the last sample (never a new extreme; its index clips back to n - 1)."""
    n = v.shape[0]
    c = -(-n // width)
    runs = -(-n // c)
    pad = runs * c - n
    vp = np.concatenate([v, np.repeat(v[-1:], pad, axis=0)]) if pad else v
    return vp.reshape(runs, c, -1), c, runs


def envelope(k: np.ndarray, values: np.ndarray, width: int = WIDTH_PX) -> tuple[np.ndarray, np.ndarray]:
    """(k', v') to draw instead of the series (k, values), both (n,).

    The same arrays when n <= 2 width (nothing to gain). Otherwise the samples are cut into at most
    ``width`` runs of ceil(n / width) consecutive samples and each run gives two points, its
    argmin and its argmax, the earlier first: (2 runs,) each, in time order. NaN samples are kept
    (argmin/argmax pick them), so the line breaks where the full line would.
    """
    k = np.asarray(k)
    v = np.asarray(values)
    n = v.shape[0]
    if n <= 2 * width:
        return k, v
    blocks, c, runs = _runs(v.reshape(n, 1), width)
    lo, hi = blocks[:, :, 0].argmin(axis=1), blocks[:, :, 0].argmax(axis=1)
    base = np.arange(runs) * c
    idx = np.minimum(np.stack([np.minimum(lo, hi), np.maximum(lo, hi)], axis=1).reshape(-1) + np.repeat(base, 2),
                     n - 1)
    return k[idx], v[idx]


def negative_marks(k: np.ndarray, values: np.ndarray, width: int = WIDTH_PX) -> tuple[np.ndarray, np.ndarray]:
    """(k', v') of the negative-entry crosses for values (n,) or (n, r): every entry below
    -POSITIVITY_TOL when n <= 2 width, else one per run of :func:`envelope` (pixel column) and
    component that holds one, at its most negative sample."""
    k = np.asarray(k)
    v = np.asarray(values).reshape(len(k), -1)
    n = v.shape[0]
    if n <= 2 * width:
        kk, rr = np.nonzero(v < -POSITIVITY_TOL)
        return k[kk], v[kk, rr]
    blocks, c, runs = _runs(v, width)
    lo = np.minimum(blocks.argmin(axis=1) + (np.arange(runs) * c)[:, None], n - 1)  # (runs, r)
    vals = np.take_along_axis(v, lo, axis=0)
    sel = vals < -POSITIVITY_TOL
    return k[lo[sel]], vals[sel]


def _line(ax: "Axes", k: np.ndarray, values: np.ndarray, *args, **kw) -> None:
    kk, vv = envelope(k, values)
    ax.plot(kk, vv, *args, **kw)


def _mark_negative(ax: "Axes", k: np.ndarray, values: np.ndarray) -> int:
    """Shade y < 0 and cross the negative entries (see the module docstring); returns how many
    entries are negative."""
    ax.axhspan(min(ax.get_ylim()[0], -1e-9), 0, color="red", alpha=0.06, lw=0)
    ax.axhline(0, color="k", lw=0.6)
    v = values.reshape(len(values), -1)
    count = int(np.count_nonzero(v < -POSITIVITY_TOL))
    if count:
        mk, mv = negative_marks(k, v)
        ax.plot(mk, mv, "x", color="red", ms=4, label="negative entry")
    return count


def _components(ax: "Axes", k: np.ndarray, values: np.ndarray, name: str) -> int:
    """One line per component of a (T+1, n) signal, negative entries marked; returns how many."""
    for r in range(values.shape[1]):
        _line(ax, k, values[:, r], label=f"{name},{r + 1}")
    return _mark_negative(ax, k, values)


def _first(a: np.ndarray, n: int) -> np.ndarray:
    """The first component of a (possibly squeezed) (n, q) signal."""
    return a.reshape(n, -1)[:, 0]


_SUPERSCRIPT = str.maketrans("0123456789-", "\u2070\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079\u207b")


def _power_label(x: float) -> str:
    """10\u207b\u2075 for 1e-5, 2\u00d710\u207b\u2075 for 2e-5: plain text (no mathtext parser to build)."""
    e = math.floor(math.log10(x) + 1e-9)
    coeff = round(x / 10.0 ** e, 6)
    base = "10" + str(e).translate(_SUPERSCRIPT)
    return base if coeff == 1 else f"{coeff:g}\u00d7{base}"


def _log_y(ax: "Axes") -> None:
    """Log y axis with plain-text tick labels. The default labels are mathtext, whose parser alone
    costs more than drawing every figure; the labels and the choice of labelled ticks are the same."""
    from matplotlib.ticker import LogFormatter

    class PowerFormatter(LogFormatter):
        def _num_to_string(self, x, vmin, vmax):
            return _power_label(x)

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(PowerFormatter(10.0))
    ax.yaxis.set_minor_formatter(PowerFormatter(10.0, labelOnlyBase=False))


def blank_figure(name: str) -> tuple["Figure", "Axes"]:
    """The empty figure ``name`` on an Agg canvas: axes, scale, and the tick objects made."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if name not in NAMES:
        raise ValueError(f"unknown figure {name!r} (figures: {', '.join(NAMES)})")
    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(**_MARGINS)
    ax = fig.add_subplot()
    if name in _LOG_Y:
        _log_y(ax)
        ax.yaxis.get_minor_ticks(_TICKS)
    # the default locators give at most ~10 ticks here; making them now, not while drawing
    ax.xaxis.get_major_ticks(_TICKS)
    ax.yaxis.get_major_ticks(_TICKS)
    return fig, ax


def _focus(traj: Trajectory, focus: int | None) -> int:
    ids = sorted(traj.followers)
    return focus if focus in traj.followers else (2 if 2 in traj.followers else ids[0])


def _drawers(traj: Trajectory, title: str, fid: int) -> dict[str, Callable[["Axes"], None]]:
    k = traj.k
    n = len(k)
    ids = sorted(traj.followers)
    fol = traj.followers

    def observer_error(ax: "Axes") -> None:
        for i in ids:
            err = derived.observer_error(traj.x0, fol[i].w)
            _line(ax, k, np.maximum(err, 1e-300), label=f"follower {i}")
        ax.set(xlabel="step k", ylabel="||x0 - w_i||", title=f"{title} observer errors (Fig. 2a)")

    def observer_state(ax: "Axes") -> None:
        _components(ax, k, fol[fid].w, f"w_{fid}")
        ax.set(xlabel="step k", ylabel=f"w_{fid}(k)", title=f"{title} observer state of follower {fid} (Fig. 2b)")

    def tracking_error(ax: "Axes") -> None:
        for i in ids:
            _line(ax, k, _first(fol[i].e, n), label=f"e_{i}")
        ax.axhline(0, color="k", lw=0.6)
        ax.set(xlabel="step k", ylabel="e_i(k) = y_i - y0", title=f"{title} tracking errors (Fig. 3)")

    def plant_state(ax: "Axes") -> None:
        nneg = _components(ax, k, fol[fid].x, f"x_{fid}")
        ax.set(xlabel="step k", ylabel=f"x_{fid}(k)",
               title=f"{title} state of follower {fid} (Fig. 4)" + (f": {nneg} negative entries" if nneg else ""))

    def outputs(ax: "Axes") -> None:
        _line(ax, k, _first(traj.y0, n), "k--", lw=2, label="leader y0")
        for i in ids:
            _line(ax, k, _first(fol[i].y, n), label=f"y_{i}")
        ax.set(xlabel="step k", ylabel="output", title=f"{title} outputs")

    def min_state(ax: "Axes") -> None:
        min_x = {i: derived.min_entry(fol[i].x) for i in ids}
        for i in ids:
            _line(ax, k, min_x[i], label=f"follower {i}")
        _mark_negative(ax, k, np.stack([min_x[i] for i in ids], axis=1))
        ax.set(xlabel="step k", ylabel="min_r x_i,r(k)", title=f"{title} smallest state entry (positivity)")

    return {"observer_error": observer_error, "observer_state": observer_state, "tracking_error": tracking_error,
            "plant_state": plant_state, "outputs": outputs, "min_state": min_state}


def make_figures(traj: Trajectory, title: str = "", focus: int | None = None,
                 names: tuple[str, ...] = NAMES) -> dict[str, "Figure"]:
    """The figures by name (in ``names`` order), as matplotlib Figures. ``focus``: the follower whose
    w and x are plotted (default 2 as in the paper, else the first)."""
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        raise ValueError(f"unknown figure {unknown[0]!r} (figures: {', '.join(NAMES)})")
    draw = _drawers(traj, title, _focus(traj, focus))
    out = {}
    for name in names:
        fig, ax = blank_figure(name)
        draw[name](ax)
        ax.legend(fontsize=8)
        out[name] = fig
    return out


def save_figure(fig: "Figure", path: Path) -> None:
    """Write ``fig`` as a PNG atomically (a reader never sees half a figure)."""
    from poscon.shared.atomic import atomic_target

    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=DPI, pil_kwargs={"compress_level": _PNG_COMPRESSION})


def write_figures(traj: Trajectory, out_dir: str | Path, title: str = "", focus: int | None = None,
                  names: tuple[str, ...] = NAMES) -> list[Path]:
    """Write the figures ``names`` into ``out_dir`` (created) as ``<name>.png``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for name in names:
        fig = make_figures(traj, title, focus, names=(name,))[name]
        p = out / f"{name}.png"
        save_figure(fig, p)
        paths.append(p)
    return paths
