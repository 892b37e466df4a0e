"""Figures of long runs: the min/max envelope keeps every extreme, its band shows a single-step spike
in the pixels, negative entries stay marked, and the written PNGs are the figures' pixels."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from PIL import Image

from poscon.coordinator.viz.figures import (DPI, NAMES, WIDTH_PX, band, envelope, make_figures, negative_marks,
                                            png_bytes, save_figure, write_figures)
from poscon.shared.model.load import load_scenario
from poscon.shared.record.derived import POSITIVITY_TOL
from poscon.shared.record.trajectory import FollowerTrace, Trajectory
from poscon.shared.sim.simulator import simulate
from poscon.shared.theory.design import resolve_design

N = 10**5
SPIKE = 61_803


def positive_series(n: int = N, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return 1.0 + np.sin(np.arange(n) * 0.01) + 0.1 * rng.random(n)


def run_extremes(v: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per run of ceil(n / width) samples, the min and the max, by brute force."""
    c = -(-len(v) // width)
    starts = np.arange(0, len(v), c)
    return np.minimum.reduceat(v, starts), np.maximum.reduceat(v, starts)


def test_one_negative_step_among_1e5_survives_decimation():
    k = np.arange(N)
    v = positive_series()
    v[SPIKE] = -0.25
    kk, vv = envelope(k, v)
    assert len(vv) <= 2 * WIDTH_PX < N
    assert vv.min() == -0.25 and kk[np.argmin(vv)] == SPIKE  # the minimum, at its own step
    assert vv.max() == v.max() and kk[np.argmax(vv)] == np.argmax(v)
    assert np.all(np.diff(kk) >= 0)  # time order
    np.testing.assert_array_equal(vv, v[kk])  # only real samples, at their own steps
    lo, hi = run_extremes(v, WIDTH_PX)
    # every pixel column keeps its own min and max
    pairs = vv.reshape(-1, 2)
    np.testing.assert_array_equal(pairs.min(axis=1), lo)
    np.testing.assert_array_equal(pairs.max(axis=1), hi)


@pytest.mark.parametrize("n", [N, N + 1, 2 * WIDTH_PX + 1, 7 * WIDTH_PX - 3])
def test_every_column_keeps_its_min_and_max(n):
    v = positive_series(n, seed=n)
    v[n // 3] = 1e-300  # a dip to the log axis' floor (observer errors)
    v[n - 1] = 9.0  # the very last sample
    kk, vv = envelope(np.arange(n), v)
    lo, hi = run_extremes(v, WIDTH_PX)
    pairs = vv.reshape(-1, 2)
    np.testing.assert_array_equal(pairs.min(axis=1), lo)
    np.testing.assert_array_equal(pairs.max(axis=1), hi)
    assert 1e-300 in vv and vv[-1] == 9.0 and kk[-1] == n - 1
    # on a log axis the same samples are the extremes: log is monotone
    np.testing.assert_array_equal(np.log10(pairs).min(axis=1), np.log10(lo))


@pytest.mark.parametrize("n", [1, 5, WIDTH_PX - 1, WIDTH_PX, 2 * WIDTH_PX])
def test_decimation_is_the_identity_for_short_series(n):
    k = np.arange(n)
    v = positive_series(n)
    kk, vv = envelope(k, v)
    assert kk is k and vv is v


def test_negative_marks_one_per_column_holding_a_negative_entry():
    v = positive_series().reshape(-1, 1).repeat(2, axis=1)
    v[SPIKE, 1] = -0.25
    v[10:20, 0] = -1e-3  # ten negative steps inside one pixel column: one cross, at the lowest
    v[15, 0] = -2e-3
    v[30_000, 0] = -POSITIVITY_TOL / 2  # rounding, not a sign change
    mk, mv = negative_marks(np.arange(N), v)
    assert sorted(zip(mk.tolist(), mv.tolist())) == [(15, -2e-3), (SPIKE, -0.25)]
    # short series: every negative entry is crossed
    mk, mv = negative_marks(np.arange(100), v[:100])
    assert sorted(mk.tolist()) == list(range(10, 20))


def long_trajectory(n: int = N) -> Trajectory:
    """Two followers, n samples, follower 2's x_2 negative at the single step SPIKE (or n // 2)."""
    k = np.arange(n)
    base = positive_series(n)
    x0 = np.stack([base, base[::-1]], axis=1)
    fol = {}
    for i in (1, 2):
        x = np.stack([base, base * 0.5 + i, base[::-1]], axis=1)
        if i == 2:
            x[SPIKE if n > SPIKE else n // 2, 1] = -0.25
        w = x0 + 1e-3 * np.exp(-k / 1e4)[:, None] * i
        y = x[:, 0]
        fol[i] = FollowerTrace(x=x, w=w, y=y, e=y - x0[:, 0], u=np.zeros(n), eta=None)
    return Trajectory(k=k, sigma=np.zeros(n - 1, dtype=np.int64), x0=x0, y0=x0[:, 0], followers=fol,
                      graph_names=("G",), controller="state")


def test_figures_of_a_long_run_show_and_cross_the_single_negative_step():
    figs = make_figures(long_trajectory(), title="spike")
    ax = figs["plant_state"].axes[0]
    assert ax.get_title().endswith(": 1 negative entries")
    lines = {ln.get_label(): ln for ln in ax.lines}
    x22 = lines["x_2,2"]
    assert len(x22.get_ydata()) <= 2 * WIDTH_PX and min(x22.get_ydata()) == -0.25
    assert x22.get_xdata()[np.argmin(x22.get_ydata())] == SPIKE
    cross = lines["negative entry"]
    assert list(cross.get_xdata()) == [SPIKE] and list(cross.get_ydata()) == [-0.25]
    ax = figs["min_state"].axes[0]
    cross = [ln for ln in ax.lines if ln.get_label() == "negative entry"][0]
    assert list(cross.get_xdata()) == [SPIKE] and list(cross.get_ydata()) == [-0.25]
    assert ax.get_ylim()[0] < -0.25  # the spike is inside the view
    assert figs["observer_error"].axes[0].get_yscale() == "log"
    assert set(figs) == set(NAMES)


def test_a_short_run_crosses_every_negative_entry():
    sc = load_scenario("paper")
    traj = simulate(sc, resolve_design(sc), steps=60, seed=4)
    x = traj.followers[2].x
    n_neg = int(np.count_nonzero(x < -POSITIVITY_TOL))
    assert n_neg > 0  # the published gains drive x_2 negative
    ax = make_figures(traj, names=("plant_state",))["plant_state"].axes[0]
    cross = [ln for ln in ax.lines if ln.get_label() == "negative entry"][0]
    assert len(cross.get_xdata()) == n_neg and ax.get_title().endswith(f": {n_neg} negative entries")


def test_matplotlib_is_loaded_only_when_a_figure_is_made():
    code = ("import json, sys; import poscon.coordinator.viz.figures; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith(('matplotlib', 'scipy')))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == []


def test_the_band_runs_through_every_columns_extremes_and_breaks_at_nan():
    n = 20 * WIDTH_PX
    v = positive_series(n)
    v[SPIKE % n] = -0.25
    v[5 * 20 + 3] = np.nan  # column 5 holds a NaN
    kk, vv = envelope(np.arange(n), v)
    b = band(kk, vv)
    pairs_k, pairs_v = kk.reshape(-1, 2), vv.reshape(-1, 2)
    finite = np.isfinite(pairs_v).all(axis=1)
    safe = np.where(finite[:, None], pairs_v, 0.0)
    hi, lo = safe.argmax(axis=1), safe.argmin(axis=1)
    cols = np.arange(len(pairs_v))
    assert not finite[5] and finite.sum() == len(pairs_v) - 1
    verts = {tuple(p) for p in b.verts.tolist()}
    for c in cols[finite]:  # every finite column's max and min, at their own steps, are vertices
        assert (pairs_k[c, hi[c]], pairs_v[c, hi[c]]) in verts and (pairs_k[c, lo[c]], pairs_v[c, lo[c]]) in verts
    assert (SPIKE % n, -0.25) in verts
    assert list(b.codes).count(1) == 2 and list(b.codes).count(79) == 2  # two polygons: broken at column 5
    # the stroked edges: the maxima, a break, the minima, each in time order
    gap = int(np.flatnonzero(np.isnan(b.edge_k))[0])
    assert gap == len(pairs_v) and np.all(np.diff(b.edge_k[:gap]) > 0) and np.all(np.diff(b.edge_k[gap + 1:]) > 0)


def pixel(fig, ax, x: float, y: float) -> tuple[int, int]:
    """(row, column) in the figure's image of the data point (x, y)."""
    px, py = ax.transData.transform((x, y))
    return int(round(fig.bbox.height - py)), int(round(px))


def test_a_single_negative_step_among_1e5_shows_in_the_pixels(tmp_path):
    """The band of x_2,2 reaches down to its one negative sample: below zero (where no other
    component goes) the spike's column is the line's colour, the columns beside it are not."""
    figs = make_figures(long_trajectory(), title="spike", names=("plant_state",))
    fig = figs["plant_state"]
    ax = fig.axes[0]
    save_figure(fig, tmp_path / "p.png")
    img = np.asarray(Image.open(tmp_path / "p.png").convert("RGB")).astype(int)
    orange = np.array([0xFF, 0x7F, 0x0E])  # C1: x_2,2
    r, c = pixel(fig, ax, SPIKE, -0.1)  # between 0 and the spike (-0.25), clear of its red cross
    near = img[r - 1:r + 2, c - 1:c + 2].reshape(-1, 3)
    assert (np.abs(near - orange).sum(axis=1) < 60).any(), "the spike's column does not show it"
    for dc in (-12, 12):  # the columns beside it: the shading below zero, not the line
        assert np.abs(img[r, c + dc] - orange).sum() > 200


def test_written_figures_are_the_figures_pixels(tmp_path):
    """write_figures draws every figure into one reused canvas: each PNG holds exactly the pixels
    of the same figure made alone, in any order of the figures."""
    traj = long_trajectory(7 * WIDTH_PX)
    fresh = make_figures(traj, title="t")
    order = NAMES[::-1]  # from linear axes to the log one: the canvas changes scale both ways
    paths = write_figures(traj, tmp_path / "a", title="t") + write_figures(traj, tmp_path / "b", title="t", names=order)
    assert [p.name for p in paths] == [f"{n}.png" for n in NAMES + order]
    for name, path in zip(NAMES + order, paths):
        fig = fresh[name]
        fig.canvas.draw()
        want = np.asarray(fig.canvas.buffer_rgba())
        got = Image.open(path)
        assert got.mode == "RGBA" and got.info["dpi"] == pytest.approx((DPI, DPI), abs=0.01)
        np.testing.assert_array_equal(np.asarray(got), want, err_msg=name)


def test_png_bytes_is_a_png_of_the_image(tmp_path):
    rng = np.random.default_rng(0)
    rgba = rng.integers(0, 256, size=(7, 5, 4), dtype=np.uint8)
    (tmp_path / "x.png").write_bytes(png_bytes(rgba, 72.0, "poscon test"))
    im = Image.open(tmp_path / "x.png")
    assert im.size == (5, 7) and im.info["Software"] == "poscon test"
    np.testing.assert_array_equal(np.asarray(im), rgba)


def test_the_file_writers_import_keeps_matplotlib_working(tmp_path):
    """``import_for_files`` (the commands' import) leaves every Artist's set() working, restores
    matplotlib's class hook, and draws the same pixels as a plain import."""
    code = ("import json, sys, numpy as np\n"
            "from poscon.coordinator.viz.figures import import_for_files, make_figures\n"
            "import_for_files()\n"
            "import matplotlib.artist as artist, matplotlib.lines as lines\n"
            "hook = artist.Artist.__dict__['_update_set_signature_and_docstring']\n"
            "ln = lines.Line2D([0, 1], [0, 1]); ln.set(color='r', lw=2.5)\n"
            "from tests.test_figures import long_trajectory\n"
            "fig = make_figures(long_trajectory(3000), title='t', names=('plant_state',))['plant_state']\n"
            "fig.canvas.draw()\n"
            "np.save(sys.argv[1], np.asarray(fig.canvas.buffer_rgba()))\n"
            "print(json.dumps([ln.get_linewidth(), ln.get_color(), isinstance(hook, classmethod)]))\n")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "a.npy")], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == [2.5, "r", True]
    fig = make_figures(long_trajectory(3000), title="t", names=("plant_state",))["plant_state"]
    fig.canvas.draw()
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), np.asarray(fig.canvas.buffer_rgba()))
