"""Every linear program poscon solves goes through :func:`linprog`: scipy's HiGHS, called the way
``scipy.optimize.linprog`` calls it, without importing ``scipy.optimize``.

Importing ``scipy.optimize`` loads every optimizer it has, with scipy.sparse, scipy.linalg,
scipy.special and scipy.fft: it takes longer than all the LPs of a ``poscon check`` of a small
scenario. The HiGHS binding scipy ships, ``scipy.optimize._highspy._core``, is a
self-contained extension module: :func:`_core` loads it by file under its own name (registered in
``sys.modules``, so a later ``import scipy.optimize`` reuses that very module instead of loading
the extension a second time). :func:`_solve` then does what scipy 1.11-1.17's ``linprog(method=
"highs" | "highs-ds" | "highs-ipm")`` does for our inputs: the same model (CSC matrix, inf bounds),
the same HiGHS options (presolve on, dual simplex strategy, output off), the same status mapping
and the same feasibility re-check (status 4 when the answer misses its constraints by more than
sqrt(1e-9) * 10). So the answers are the ones ``scipy.optimize.linprog`` gives, bit for bit
(tests/test_lp.py compares them on the LPs of the paper's checks and on random ones).

If the binding cannot be loaded (another scipy layout), ``scipy.optimize.linprog`` itself is used.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

_CORE = "scipy.optimize._highspy._core"
_SOLVERS = {"highs": None, "highs-ds": "simplex", "highs-ipm": "ipm"}
_CHECK_TOL = np.sqrt(1e-9) * 10
"""scipy's ``_check_result`` tolerance (its default tol 1e-9)."""


@dataclass(frozen=True, eq=False)
class LPResult:
    """The fields of scipy's OptimizeResult that poscon reads."""

    status: int
    """scipy's codes: 0 optimal, 1 iteration/time limit, 2 infeasible, 3 unbounded, 4 other."""
    x: np.ndarray | None
    fun: float | None
    message: str


def _load_by_file() -> Any:
    import scipy

    folder = Path(scipy.__file__).parent / "optimize" / "_highspy"
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = folder / f"_core{suffix}"
        if path.is_file():
            loader = importlib.machinery.ExtensionFileLoader(_CORE, str(path))
            spec = importlib.util.spec_from_file_location(_CORE, path, loader=loader)
            if spec is None:
                return None
            mod = importlib.util.module_from_spec(spec)
            sys.modules[_CORE] = mod
            try:
                loader.exec_module(mod)
            except BaseException:
                del sys.modules[_CORE]
                raise
            return mod
    return None


_core_module: Any = None
_core_tried = False
_core_lock = threading.Lock()
_NEEDED = ("HighsLp", "_Highs", "HighsOptions", "HighsStatus", "HighsModelStatus", "MatrixFormat", "HighsDebugLevel",
           "simplex_constants", "kHighsInf")


def _core() -> Any:
    """scipy's HiGHS binding module, or None when it cannot be loaded this way."""
    global _core_module, _core_tried
    with _core_lock:
        if not _core_tried:
            mod = sys.modules.get(_CORE)
            if mod is None:
                try:
                    mod = _load_by_file()
                except (ImportError, OSError):
                    mod = None
            _core_module = mod if mod is not None and all(hasattr(mod, a) for a in _NEEDED) else None
            _core_tried = True
    return _core_module


def _bounds(bounds: Any, n: int) -> np.ndarray:
    """(n, 2) lower/upper, None -> -inf/inf (scipy's ``_clean_bounds`` for the forms we pass)."""
    if bounds is None:
        bounds = (0, np.inf)
    b = np.atleast_2d(np.array(bounds, dtype=float))
    if b.shape == (n, 2):
        out = b.copy()
    elif b.shape in ((1, 2), (2, 1)):
        out = np.empty((n, 2))
        out[:, 0], out[:, 1] = b.ravel()[0], b.ravel()[1]
    else:
        raise ValueError(f"bounds of shape {b.shape} for {n} variables")
    out[np.isnan(out[:, 0]), 0] = -np.inf
    out[np.isnan(out[:, 1]), 1] = np.inf
    return out


def _vector(b: Any) -> np.ndarray:
    if b is None:
        return np.array([], dtype=float)
    b = np.array(b, dtype=float, copy=True).squeeze()
    return b if b.size != 1 else b.reshape(-1)


def _csc(A_ub: Any, A_eq: Any, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indptr, indices, data) of [A_ub; A_eq] as scipy builds it (csc_array of the stack)."""
    sparse = any(a is not None and not isinstance(a, np.ndarray) and hasattr(a, "tocsc") for a in (A_ub, A_eq))
    if sparse:  # the caller has scipy.sparse loaded already
        import scipy.sparse as sps

        parts = [sps.coo_array((0, n) if a is None else a, dtype=float, copy=True) for a in (A_ub, A_eq)]
        A = sps.csc_array(sps.vstack(parts))
        return A.indptr, A.indices, A.data
    parts = [np.zeros((0, n)) if a is None else np.array(a, dtype=float, copy=True) for a in (A_ub, A_eq)]
    A = np.vstack(parts)
    cols, rows = np.nonzero(A.T)  # column-major: CSC order
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(cols, minlength=n), out=indptr[1:])
    return indptr, rows.astype(np.int32), A[rows, cols]


def _solve(h: Any, c: np.ndarray, A_ub: Any, b_ub: np.ndarray, A_eq: Any, b_eq: np.ndarray, bounds: np.ndarray,
           solver: str | None, options: dict[str, float]) -> LPResult:
    n = c.size
    indptr, indices, data = _csc(A_ub, A_eq, n)
    lhs = np.concatenate([np.full(b_ub.shape, -np.inf), b_eq])
    rhs = np.concatenate([b_ub, b_eq])
    lb, ub = bounds.T.copy()
    for a in (lhs, rhs, lb, ub):
        inf = np.isinf(a)
        a[inf] = np.sign(a[inf]) * h.kHighsInf

    lp = h.HighsLp()
    lp.num_col_ = n
    lp.num_row_ = rhs.size
    lp.a_matrix_.num_col_ = n
    lp.a_matrix_.num_row_ = rhs.size
    lp.a_matrix_.format_ = h.MatrixFormat.kColwise
    lp.col_cost_ = c
    lp.col_lower_ = lb
    lp.col_upper_ = ub
    lp.row_lower_ = lhs
    lp.row_upper_ = rhs
    lp.a_matrix_.start_ = indptr
    lp.a_matrix_.index_ = indices
    lp.a_matrix_.value_ = data

    highs = h._Highs()
    opts = h.HighsOptions()
    settings: dict[str, Any] = {"presolve": "on", "highs_debug_level": h.HighsDebugLevel.kHighsDebugLevelNone,
                                "log_to_console": False, "output_flag": False,
                                "simplex_strategy": h.simplex_constants.SimplexStrategy.kSimplexStrategyDual}
    if solver is not None:
        settings["solver"] = solver
    settings.update(options)
    for key, val in settings.items():
        setattr(opts, key, val)
    M = h.HighsModelStatus
    if highs.passOptions(opts) == h.HighsStatus.kError:
        return _failed(highs, M, highs.getModelStatus())
    if highs.passModel(lp) == h.HighsStatus.kError:
        return _failed(highs, M, M.kModelError)
    run = highs.run()
    ms = highs.getModelStatus()
    if run == h.HighsStatus.kError or ms != M.kOptimal:
        return _failed(highs, M, ms)
    info = highs.getInfo()
    sol = highs.getSolution()
    x = np.array(sol.col_value)
    fun = info.objective_function_value
    slack = rhs - sol.row_value
    slack_ub, con = np.array(slack[: b_ub.size]), np.array(slack[b_ub.size:])
    if np.isnan(x).any() or np.isnan(fun) or np.isnan(slack_ub).any() or np.isnan(con).any():
        feasible = False
    else:
        feasible = bool(np.all((x >= bounds[:, 0] - _CHECK_TOL) & (x <= bounds[:, 1] + _CHECK_TOL))
                        and not (slack_ub < -_CHECK_TOL).any() and not (np.abs(con) > _CHECK_TOL).any())
    if not feasible:
        return LPResult(status=4, x=x, fun=fun, message="the solution does not satisfy the constraints within "
                                                        f"{_CHECK_TOL:.2E} (HiGHS reported optimal)")
    return LPResult(status=0, x=x, fun=fun, message=_message(highs, ms))


def _failed(highs: Any, M: Any, ms: Any) -> LPResult:
    """No solution: scipy's code for the model status (and 4, not 0, for "optimal" without one)."""
    return LPResult(status=_status(M, ms) or 4, x=None, fun=None, message=_message(highs, ms))


def _status(M: Any, ms: Any) -> int:
    """scipy's ``_highs_to_scipy_status_message`` code for a HiGHS model status."""
    if ms == M.kOptimal:
        return 0
    if ms in (M.kTimeLimit, M.kIterationLimit):
        return 1
    if ms in (M.kInfeasible, M.kModelError):
        return 2
    if ms == M.kUnbounded:
        return 3
    return 4


def _message(highs: Any, ms: Any) -> str:
    return f"HiGHS model status {int(ms)}: {highs.modelStatusToString(ms)}"


def linprog(c: Sequence[float] | np.ndarray, A_ub: Any = None, b_ub: Any = None, A_eq: Any = None, b_eq: Any = None,
            bounds: Any = None, method: str = "highs", options: dict[str, float] | None = None) -> LPResult:
    """min c^T x s.t. A_ub x <= b_ub, A_eq x = b_eq, bounds; as ``scipy.optimize.linprog`` with a
    HiGHS ``method`` and tolerance ``options`` (e.g. primal_feasibility_tolerance). A_ub, A_eq:
    dense arrays or scipy.sparse matrices; bounds: None (x >= 0), one (lo, hi) pair or one per
    variable, None meaning unbounded."""
    if method not in _SOLVERS:
        raise ValueError(f"unknown LP method {method!r} (methods: {', '.join(_SOLVERS)})")
    options = dict(options or {})
    h = _core()
    if h is None:
        from scipy.optimize import linprog as scipy_linprog

        r = scipy_linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq, bounds=bounds, method=method,
                          options=options)
        return LPResult(status=int(r.status), x=r.x, fun=r.fun, message=str(r.message))
    cv = np.array(c, dtype=np.float64, copy=True).squeeze()
    if cv.size == 1:
        cv = cv.reshape(-1)
    return _solve(h, cv, A_ub, _vector(b_ub), A_eq, _vector(b_eq), _bounds(bounds, cv.size), _SOLVERS[method],
                  options)
