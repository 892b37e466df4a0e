"""The trajectory of one run: every recorded signal, step by step, and ``trajectory.npz``.

``trajectory.npz`` keys (T = steps; step 0 holds the initial conditions):

    k (T+1,)  sigma (T,) graph index used at step k  graph_names (P,)  x0 (T+1, n0)  y0 (T+1,)
    per follower i: x_i (T+1, n_i)  w_i (T+1, n0)  y_i (T+1,)  e_i (T+1,)  u_i (T,)  eta_i (T+1, n_i)

    under a fault plan: fault_drops (D, 3)  fault_delays (E, 4)  fault_absent (A, 3)  (int64, the
    realization's record form: ``model.fault_realization``)

Scalar signals (q = 1 outputs, m = 1 inputs) are 1-D; with q > 1 or m > 1 they gain a last axis.
``eta_i`` is present under output feedback only. While follower i is absent (a crash, steps
[start, stop)) its rows repeat its state at ``start`` (x, eta, w, and y = C x) and u_i is NaN: it
applied no input. Size: 8 bytes x (T+1) x (n0 + q + sum_i (2 n_i + n0 + 2q + m) + 2) -- the paper
example at T = 10^4 is 4.65 MB; large runs use ``simulator.run_stats``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from poscon.shared import atomic
from poscon.shared.errors import ScenarioError
from poscon.shared.model.fault_realization import RECORD_KEYS, complete_record, cut_record
from poscon.shared.record import derived
from poscon.shared.record.rows import Shapes


@dataclass(frozen=True, eq=False)
class FollowerTrace:
    x: np.ndarray
    w: np.ndarray
    y: np.ndarray
    e: np.ndarray
    u: np.ndarray
    eta: np.ndarray | None


@dataclass(frozen=True, eq=False)
class Trajectory:
    k: np.ndarray
    sigma: np.ndarray
    x0: np.ndarray
    y0: np.ndarray
    followers: dict[int, FollowerTrace]
    graph_names: tuple[str, ...]
    controller: str
    faults: dict[str, np.ndarray] | None = None
    """The fault realization's record form (``RECORD_KEYS``), or None: the run had no plan.
    ``fault_realization.realization_from_arrays(traj.faults, sc, traj.sigma)`` gives it back."""

    @property
    def steps(self) -> int:
        return len(self.k) - 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The npz content, key by key."""
        out: dict[str, np.ndarray] = {
            "k": self.k, "sigma": self.sigma, "x0": self.x0, "y0": self.y0,
            "graph_names": np.array(self.graph_names, dtype=str),
            "controller": np.array(self.controller),
        }
        for fid, f in sorted(self.followers.items()):
            out[f"x_{fid}"] = f.x
            out[f"w_{fid}"] = f.w
            out[f"y_{fid}"] = f.y
            out[f"e_{fid}"] = f.e
            out[f"u_{fid}"] = f.u
            if f.eta is not None:
                out[f"eta_{fid}"] = f.eta
        if self.faults is not None:
            out.update(complete_record(self.faults))
        return out


def squeeze1(a: np.ndarray) -> np.ndarray:
    """(T, 1) -> (T,): scalar signals are stored 1-D."""
    return a[..., 0] if a.shape[-1] == 1 else a


def save_trajectory(traj: Trajectory, path: str | Path) -> None:
    """Write ``trajectory.npz`` atomically."""
    with atomic.atomic_target(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **traj.arrays())  # to a file object: savez adds no ".npz" to the name


def _open(path: str | Path) -> tuple[Path, Mapping[str, np.ndarray] | "np.lib.npyio.NpzFile"]:
    """The arrays of ``trajectory.npz``, or of the streamed record of a run directory whose clock
    has not written it (a run still going, or killed: ``record.stream``)."""
    from poscon.shared.record import stream  # stream imports this module

    p = Path(path)
    if p.is_dir():
        p = p / "trajectory.npz"
    if not p.exists() and stream.stream_path(p.parent).exists():
        return stream.stream_path(p.parent), stream.StreamRecord(stream.stream_path(p.parent))
    try:
        return p, np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise ScenarioError(str(p), "no such trajectory file") from None
    except (OSError, ValueError) as e:
        raise ScenarioError(str(p), f"not a readable trajectory.npz: {e}") from None


def _faults(z: Mapping[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """The fault record arrays, or None when the run had no plan (none of the keys)."""
    if not any(k in z for k in RECORD_KEYS):
        return None
    return complete_record({k: z[k] for k in RECORD_KEYS if k in z})


def load_fault_record(path: str | Path) -> tuple[Path, np.ndarray, dict[str, np.ndarray] | None]:
    """(file, sigma, fault record or None) of ``trajectory.npz`` or a run directory holding it,
    without reading the signals."""
    p, z = _open(path)
    with z:
        if "sigma" not in z:
            raise ScenarioError(str(p), "missing array 'sigma'")
        return p, z["sigma"], _faults(z)


def load_trajectory(path: str | Path) -> Trajectory:
    """From ``trajectory.npz`` or a run directory holding it (or, before the run wrote it, its
    streamed record: the steps flushed so far)."""
    p, z = _open(path)
    with z:
        return trajectory_from_arrays(z, str(p))


def trajectory_from_arrays(z: Mapping[str, np.ndarray], source: str) -> Trajectory:
    """The Trajectory of the ``trajectory.npz`` keys in ``z`` (``ScenarioError`` naming ``source``
    for a missing key)."""
    for key in ("k", "sigma", "x0", "y0"):
        if key not in z:
            raise ScenarioError(source, f"missing array {key!r}")
    ids = sorted(int(key[2:]) for key in z.keys() if key.startswith("x_") and key[2:].isdigit())
    followers = {
        i: FollowerTrace(x=z[f"x_{i}"], w=z[f"w_{i}"], y=z[f"y_{i}"], e=z[f"e_{i}"], u=z[f"u_{i}"],
                         eta=z[f"eta_{i}"] if f"eta_{i}" in z else None)
        for i in ids
    }
    names = tuple(str(s) for s in z["graph_names"]) if "graph_names" in z else ()
    controller = str(z["controller"]) if "controller" in z else ("output" if any(
        f.eta is not None for f in followers.values()) else "state")
    return Trajectory(k=z["k"], sigma=z["sigma"], x0=z["x0"], y0=z["y0"], followers=followers,
                      graph_names=names, controller=controller, faults=_faults(z))


def chunk_arrays(shapes: Shapes, C0: np.ndarray, sigma: np.ndarray, x0: np.ndarray,
                 rows: Mapping[int, np.ndarray], n_in: int) -> dict[str, np.ndarray]:
    """The ``trajectory.npz`` signals of consecutive steps a .. a+S-1 cut out of recorded rows
    (``record.rows`` layout): x0 (S, n0), rows[fid] (S, width) give the state signals (S rows),
    sigma and the first ``n_in`` u rows the step signals (a step k < T has an input, the final
    step T none). Arrays are copied; ``k``, ``graph_names`` and ``controller`` are not included."""
    y0 = derived.leader_output(np.asarray(C0, dtype=float), x0)
    out = {"sigma": np.array(sigma[:n_in], dtype=np.int64), "x0": np.array(x0), "y0": squeeze1(y0)}
    for fid in sorted(rows):
        p = shapes.split(fid, rows[fid])
        out[f"x_{fid}"], out[f"w_{fid}"] = p.x.copy(), p.w.copy()
        out[f"y_{fid}"], out[f"e_{fid}"] = squeeze1(p.y.copy()), squeeze1(derived.tracking_error(p.y, y0))
        out[f"u_{fid}"] = squeeze1(p.u[:n_in].copy())
        if p.eta is not None:
            out[f"eta_{fid}"] = p.eta.copy()
    return out


def trajectory_from_rows(shapes: Shapes, C0: np.ndarray, sigma: np.ndarray, x0: np.ndarray,
                         rows: dict[int, np.ndarray], graph_names: tuple[str, ...],
                         faults: dict[str, np.ndarray] | None = None) -> Trajectory:
    """A Trajectory of steps 0..K cut out of recorded rows (``record.rows`` layout).

    sigma (K,), x0 (K+1, n0), rows[fid] (K+1, width): row k of follower fid is its step k; the u
    entries of row K are not used (step K has no input in this record). ``faults``: the run's fault
    record (``RECORD_KEYS``; it may extend beyond K: cut to steps < K). Arrays are copied."""
    K = len(x0) - 1
    z = chunk_arrays(shapes, C0, sigma, x0, rows, K)
    z.update(k=np.arange(K + 1), graph_names=np.array(graph_names, dtype=str),
             controller=np.array("output" if shapes.output_feedback else "state"))
    if faults is not None:
        z.update(cut_record(faults, K))
    return trajectory_from_arrays(z, "record rows")
