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
is monotone: the extremes are the same samples). Such a line is drawn as its band (:func:`band`,
``_band_line``): filled between the columns' extremes and edged in the line's style, the pixels
of the zig-zag without its cost. Negative-entry crosses are drawn one per pixel column and
component that holds a negative entry, at that column's most negative sample: every column with a
negative entry is marked; the count in the title is over all entries.

``write_figures`` draws into one reused canvas per kind of y axis and writes the canvas' pixels
with :func:`png_bytes`: the same pixels as a fresh figure saved by ``savefig``.

matplotlib is imported only when a figure is made (``make_figures``), without pyplot: figures are
plain ``matplotlib.figure.Figure`` objects on an Agg canvas, never registered with a GUI.
"""

from __future__ import annotations

import functools
import math
import struct
import zlib
from dataclasses import dataclass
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
"""zlib level of the PNGs: the default (6) compresses much slower for files only a little smaller."""
_LOG_Y = {"observer_error"}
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


@dataclass(frozen=True, eq=False)
class Band:
    """The band of an :func:`envelope` series: per pixel column, its maximum and its minimum sample,
    each at its own step."""

    verts: np.ndarray
    """(P, 2) closed polygons through the maxima forward and the minima back; a column holding a
    non-finite sample breaks the band, as it breaks the line."""
    codes: np.ndarray
    """(P,) their ``matplotlib.path.Path`` codes."""
    edge_k: np.ndarray
    """(2 C + 1,) the steps of the maxima, a NaN break, the steps of the minima: both in time order."""
    edge_v: np.ndarray
    """(2 C + 1,) their values."""


_MOVETO, _LINETO, _CLOSEPOLY = 1, 2, 79


def band(k: np.ndarray, v: np.ndarray) -> Band | None:
    """The :class:`Band` of the envelope (k, v) (consecutive pairs: a pixel column's two samples),
    or None when there is no column."""
    if len(v) < 2 or len(v) % 2:
        return None
    kp, vp = np.asarray(k, dtype=float).reshape(-1, 2), np.asarray(v, dtype=float).reshape(-1, 2)
    hi = np.argmax(vp, axis=1)
    cols = np.arange(len(vp))
    k_hi, v_hi = kp[cols, hi], vp[cols, hi]
    k_lo, v_lo = kp[cols, 1 - hi], vp[cols, 1 - hi]
    finite = np.isfinite(vp[:, 0]) & np.isfinite(vp[:, 1])  # not .all(axis=1): slow over pairs
    runs = np.flatnonzero(np.diff(np.concatenate(([0], finite.view(np.int8), [0]))))
    verts, codes = [], []
    for a, b in zip(runs[::2], runs[1::2]):  # runs of finite columns
        ring = np.concatenate((np.stack((k_hi[a:b], v_hi[a:b]), axis=1),
                               np.stack((k_lo[a:b][::-1], v_lo[a:b][::-1]), axis=1), [[0.0, 0.0]]))
        c = np.full(len(ring), _LINETO, dtype=np.uint8)
        c[0], c[-1] = _MOVETO, _CLOSEPOLY
        verts.append(ring)
        codes.append(c)
    gap = [np.nan]
    return Band(verts=np.concatenate(verts) if verts else np.zeros((0, 2)),
                codes=np.concatenate(codes) if codes else np.zeros(0, dtype=np.uint8),
                edge_k=np.concatenate((k_hi, gap, k_lo)), edge_v=np.concatenate((v_hi, gap, v_lo)))


@functools.cache
def _band_line() -> type:
    """A ``Line2D`` of decimated samples that draws as the band of its envelope: the band filled,
    its upper and lower edges stroked in the line's own style (width, dashes; both in time order,
    so the dashes of a thin band coincide). The same pixels as the zig-zag through each column's
    extremes, which Agg strokes at a cost per pixel of every segment (a column's vertical run is
    as tall as its range). Its data, label and legend entry are the ``Line2D``'s."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    class BandLine(Line2D):
        def set(self, **kw):  # its own set(): matplotlib then makes no signature and docstring for
            return super().set(**kw)  # this class, which costs more than the figures drawn with it

        def __init__(self, k: np.ndarray, v: np.ndarray, b: Band, **kw) -> None:
            super().__init__(k, v, **kw)
            self._fill = MplPath(b.verts, b.codes) if len(b.verts) else None
            self._edges = Line2D(b.edge_k, b.edge_v)

        def draw(self, renderer) -> None:
            if not self.get_visible():
                return
            if self._fill is not None:
                fill = PathPatch(self._fill, facecolor=self.get_color(), edgecolor="none", lw=0,
                                 alpha=self.get_alpha(), antialiased=self.get_antialiased())
                fill.set_transform(self.get_transform())
                fill.set_clip_on(self.get_clip_on())
                fill.set_clip_box(self.get_clip_box())
                fill.set_clip_path(self.get_clip_path())
                fill.draw(renderer)
            self._edges.update_from(self)  # style, transform and clipping: what draw uses
            self._edges.draw(renderer)
            self.stale = False

    return BandLine


def _line(ax: "Axes", k: np.ndarray, values: np.ndarray, **kw) -> None:
    """Draw (k, values) decimated by :func:`envelope`; a decimated series as its band (``_band_line``)."""
    kk, vv = envelope(k, values)
    b = band(kk, vv) if len(kk) < len(np.asarray(k)) else None
    if b is None:
        ax.plot(kk, vv, **kw)
        return
    ax.add_line(_band_line()(kk, vv, b, **kw))  # the view is rescaled once, by ``_draw``


def _zero_line_view(ax: "Axes") -> None:
    """Scale the view to the lines drawn so far (``add_line`` does not ask for it) before a line or
    span across the axes is added: matplotlib takes such an artist's data limits through the current
    view, so a view left from an earlier figure on the same canvas would move them by a rounding."""
    ax.autoscale_view()


def _mark_negative(ax: "Axes", k: np.ndarray, values: np.ndarray) -> int:
    """Shade y < 0 and cross the negative entries (see the module docstring); returns how many
    entries are negative."""
    _zero_line_view(ax)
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
        _line(ax, k, values[:, r], color=f"C{r}", label=f"{name},{r + 1}")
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
    """The empty figure ``name`` on an Agg canvas: axes and scale."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if name not in NAMES:
        raise ValueError(f"unknown figure {name!r} (figures: {', '.join(NAMES)})")
    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(**_MARGINS)
    ax = fig.add_subplot()
    if name in _LOG_Y:
        _scale(ax, name)
    return fig, ax


def _scale(ax: "Axes", name: str) -> None:
    """The y scale of figure ``name``: log with plain-text labels (``_log_y``) or linear."""
    if name in _LOG_Y:
        _log_y(ax)
    elif ax.get_yscale() != "linear":
        ax.set_yscale("linear")


def _label(ax: "Axes", ylabel: str, title: str) -> None:
    """Axis labels and the title, placed at the top of the axes (``y=1``): left to matplotlib, the
    title's place is searched for around the tick labels at every draw, which costs more than
    drawing it."""
    ax.set(xlabel="step k", ylabel=ylabel)
    ax.set_title(title, y=1.0)


def _focus(traj: Trajectory, focus: int | None) -> int:
    ids = sorted(traj.followers)
    return focus if focus in traj.followers else (2 if 2 in traj.followers else ids[0])


def _drawers(traj: Trajectory, title: str, fid: int) -> dict[str, Callable[["Axes"], None]]:
    k = traj.k
    n = len(k)
    ids = sorted(traj.followers)
    fol = traj.followers

    def observer_error(ax: "Axes") -> None:
        for c, i in enumerate(ids):
            err = derived.observer_error(traj.x0, fol[i].w)
            _line(ax, k, np.maximum(err, 1e-300), color=f"C{c}", label=f"follower {i}")
        _label(ax, "||x0 - w_i||", f"{title} observer errors (Fig. 2a)")

    def observer_state(ax: "Axes") -> None:
        _components(ax, k, fol[fid].w, f"w_{fid}")
        _label(ax, f"w_{fid}(k)", f"{title} observer state of follower {fid} (Fig. 2b)")

    def tracking_error(ax: "Axes") -> None:
        for c, i in enumerate(ids):
            _line(ax, k, _first(fol[i].e, n), color=f"C{c}", label=f"e_{i}")
        _zero_line_view(ax)
        ax.axhline(0, color="k", lw=0.6)
        _label(ax, "e_i(k) = y_i - y0", f"{title} tracking errors (Fig. 3)")

    def plant_state(ax: "Axes") -> None:
        nneg = _components(ax, k, fol[fid].x, f"x_{fid}")
        _label(ax, f"x_{fid}(k)",
               f"{title} state of follower {fid} (Fig. 4)" + (f": {nneg} negative entries" if nneg else ""))

    def outputs(ax: "Axes") -> None:
        _line(ax, k, _first(traj.y0, n), color="k", ls="--", lw=2, label="leader y0")
        for c, i in enumerate(ids):
            _line(ax, k, _first(fol[i].y, n), color=f"C{c}", label=f"y_{i}")
        _label(ax, "output", f"{title} outputs")

    def min_state(ax: "Axes") -> None:
        min_x = {i: derived.min_entry(fol[i].x) for i in ids}
        for c, i in enumerate(ids):
            _line(ax, k, min_x[i], color=f"C{c}", label=f"follower {i}")
        _mark_negative(ax, k, np.stack([min_x[i] for i in ids], axis=1))
        _label(ax, "min_r x_i,r(k)", f"{title} smallest state entry (positivity)")

    return {"observer_error": observer_error, "observer_state": observer_state, "tracking_error": tracking_error,
            "plant_state": plant_state, "outputs": outputs, "min_state": min_state}


def import_for_files() -> None:
    """Import what the figures need, for a process that only writes files (a ``poscon`` command):
    without the signature and docstring matplotlib makes for the ``set()`` of each of its ~100
    Artist classes as it defines them, for ``help()``, which takes about a third of its import.
    Their ``set()`` work as before; only their ``help()`` is the generic one, in this process. No
    effect where matplotlib is already imported; a plain import where the hook is not there."""
    import sys

    if "matplotlib.figure" in sys.modules:
        return
    import matplotlib.artist as artist

    hook = artist.Artist.__dict__.get("_update_set_signature_and_docstring")
    if hook is None:
        hook_free = False
    else:
        artist.Artist._update_set_signature_and_docstring = classmethod(lambda cls: None)
        hook_free = True
    try:
        import matplotlib.backends.backend_agg  # noqa: F401
        import matplotlib.figure  # noqa: F401
    finally:
        if hook_free:
            artist.Artist._update_set_signature_and_docstring = hook


def _check_names(names: tuple[str, ...]) -> None:
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        raise ValueError(f"unknown figure {unknown[0]!r} (figures: {', '.join(NAMES)})")


def make_figures(traj: Trajectory, title: str = "", focus: int | None = None,
                 names: tuple[str, ...] = NAMES) -> dict[str, "Figure"]:
    """The figures by name (in ``names`` order), as matplotlib Figures. ``focus``: the follower whose
    w and x are plotted (default 2 as in the paper, else the first)."""
    _check_names(names)
    draw = _drawers(traj, title, _focus(traj, focus))
    out = {}
    for name in names:
        fig, ax = blank_figure(name)
        _draw(draw[name], ax)
        out[name] = fig
    return out


def _draw(drawer: Callable[["Axes"], None], ax: "Axes") -> None:
    drawer(ax)
    ax.autoscale_view()
    ax.legend(fontsize=8)


def _clear(ax: "Axes") -> None:
    """Remove what a drawer added (lines, spans, legend) and forget the data limits: the axes, its
    ticks and its texts stay, to be drawn into again (``write_figures``)."""
    for a in (*ax.lines, *ax.patches, *ax.collections):
        a.remove()
    legend = ax.get_legend()
    if legend is not None:
        legend.remove()
    ax.relim()


def png_bytes(rgba: np.ndarray, dpi: float, software: str) -> bytes:
    """A PNG file of an (h, w, 4) uint8 image: rows unfiltered, zlib level ``_PNG_COMPRESSION``,
    with its physical size (pHYs, from ``dpi``) and ``software`` (tEXt), as matplotlib writes them.
    Pillow's encoder, which ``savefig`` uses, first tries a filter per row, which takes about as
    long as drawing a figure; a figure's flat colours compress about as well unfiltered."""
    h, w, _ = rgba.shape
    rows = np.empty((h, 1 + 4 * w), dtype=np.uint8)
    rows[:, 0] = 0  # filter type 0: none
    rows[:, 1:] = rgba.reshape(h, 4 * w)
    ppm = round(dpi / 0.0254)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return b"".join((b"\x89PNG\r\n\x1a\n", chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0)),
                     chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1)),
                     chunk(b"tEXt", b"Software\0" + software.encode("latin-1", "replace")),
                     chunk(b"IDAT", zlib.compress(rows.tobytes(), _PNG_COMPRESSION)), chunk(b"IEND", b"")))


def save_figure(fig: "Figure", path: Path) -> None:
    """Write ``fig`` as a PNG atomically (a reader never sees half a figure): drawn on its Agg
    canvas at its dpi, the pixels ``savefig`` would write, encoded by :func:`png_bytes`."""
    import matplotlib

    from poscon.shared.atomic import atomic_target

    fig.canvas.draw()
    data = png_bytes(np.asarray(fig.canvas.buffer_rgba()), fig.dpi,
                     f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")
    with atomic_target(path) as tmp:
        Path(tmp).write_bytes(data)


def write_figures(traj: Trajectory, out_dir: str | Path, title: str = "", focus: int | None = None,
                  names: tuple[str, ...] = NAMES, canvas: tuple["Figure", "Axes"] | None = None) -> list[Path]:
    """Write the figures ``names`` into ``out_dir`` (created) as ``<name>.png``; returns the paths.

    One figure is drawn, saved and cleared for the next (``_clear``, ``_scale``): an axes, its tick
    objects and its first drawing cost more than the lines drawn into it. ``canvas``: a figure from
    :func:`blank_figure` to draw into (made ready beforehand, ``figure_worker``), else a new one."""
    _check_names(names)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    draw = _drawers(traj, title, _focus(traj, focus))
    paths: list[Path] = []
    for name in names:
        if canvas is None:
            canvas = blank_figure(name)
        else:
            _clear(canvas[1])
            _scale(canvas[1], name)
        fig, ax = canvas
        _draw(draw[name], ax)
        p = out / f"{name}.png"
        save_figure(fig, p)
        paths.append(p)
        _keep_x_label(ax)
    return paths


def _keep_x_label(ax: "Axes") -> None:
    """Pin the x-axis label where the draw just placed it. Every figure of a run has the same x
    axis (steps 0..T: the same ticks and tick labels), so the next figures on this canvas would
    place it there again, after measuring every tick label (a good part of drawing the axis)."""
    label = ax.xaxis.get_label()
    ax.xaxis.set_label_coords(*label.get_position(), transform=label.get_transform())
