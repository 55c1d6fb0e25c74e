"""``HNFNRegressor``: the Hybrid Neuro-Fuzzy Network as a scikit-learn-style estimator.

The numerical work happens in :mod:`hnfn_auv.hnfn.kernels`; this module validates input,
scales data to about [-1, 1], runs the three training stages (entropy structure + BP,
Differential Evolution, on-line BP) and saves/loads models as JSON. scikit-learn is not
needed at run time: ``get_params``/``set_params``/``score`` are implemented here.
"""

from __future__ import annotations

import copy
import inspect
import json
import math
import threading
import warnings
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

import numpy as np

from hnfn_auv.hnfn import kernels as K
from hnfn_auv.hnfn.de import differential_evolution
from hnfn_auv.io import HnfnAuvError

__all__ = [
    "HNFNRegressor",
    "NotFittedError",
    "DataConversionWarning",
    "ModelFileError",
    "FORMAT_VERSION",
    "DEFAULT_DE",
    "check_array_2d",
    "check_target",
]

FORMAT_VERSION = 1
FORMAT_NAME = "hnfn-auv/HNFNRegressor"

#: Defaults of the Differential Evolution stage (docs/hnfn.md: DE/rand/1/bin, F = 0.5, CR = 0.9).
DEFAULT_DE: dict[str, Any] = {
    "variant": "efficient",  # "efficient": DE on (c, sigma), W by least squares; "full": DE on (c, sigma, W)
    "pop_size": 20,
    "generations": 30,
    "F": 0.5,
    "CR": 0.9,
    "init_spread": 0.005,  # std of the initial population around the BP solution, fraction of the box
    "center_margin": 0.5,  # centres may move within [-1 - margin, 1 + margin] (normalised)
    "sigma_bounds": (0.02, 2.0),
    "weight_margin": 1.0,  # full variant: W within W_bp +- max(margin, |W_bp|)
    "ridge": 1e-6,
    "workers": None,  # None/1: serial; int k > 1: process pool of k; or a map-like callable
}


class NotFittedError(ValueError, AttributeError):
    """Raised when a model is used before ``fit``."""


class DataConversionWarning(UserWarning):
    """A column-vector y was given where a 1-D array was expected."""


class ModelFileError(HnfnAuvError):
    """A model file is corrupt, of another kind, or of a newer format version."""


# --------------------------------------------------------------------------- validation


def _reject_unsupported(a: Any, name: str) -> None:
    if hasattr(a, "toarray") or hasattr(a, "tocsr"):
        raise TypeError(f"{name}: sparse data was passed, but dense data is required (use .toarray())")


def check_array_2d(X: Any, name: str = "X", *, allow_nan: bool = False, min_samples: int = 1) -> np.ndarray:
    """Return X as a C-contiguous float64 (n, N) array or raise a clear ValueError."""
    _reject_unsupported(X, name)
    if X is None:
        raise ValueError(f"{name}: expected a 2-D array-like (n_samples, n_features), got None")
    try:
        a = np.asarray(X)
    except Exception as exc:  # pragma: no cover - exotic containers
        raise ValueError(f"{name}: cannot be converted to an array ({exc})") from None
    if np.iscomplexobj(a):
        raise ValueError(f"{name}: Complex data not supported")
    if a.dtype == object or a.dtype.kind in "USV":
        try:
            a = a.astype(np.float64)
        except TypeError as exc:
            raise TypeError(f"{name}: must contain numbers ({exc})") from None
        except ValueError:
            raise ValueError(f"{name}: must contain numbers, got dtype {a.dtype}") from None
    if a.ndim != 2:
        raise ValueError(
            f"{name}: expected a 2-D array (n_samples, n_features), got {a.ndim}-D with shape {a.shape}. "
            "Reshape your data: a single feature with X.reshape(-1, 1) or a single sample with X.reshape(1, -1)"
        )
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.shape[0] < min_samples:
        raise ValueError(
            f"{name}: got {a.shape[0]} sample(s) (shape {a.shape}); at least {min_samples} are required"
        )
    if a.shape[1] < 1:
        raise ValueError(f"{name}: found array with 0 feature(s) (shape={a.shape}) while a minimum of 1 is required.")
    if not allow_nan:
        bad = ~np.isfinite(a)
        if bad.any():
            r, col = np.argwhere(bad)[0]
            what = "NaN" if np.isnan(a[r, col]) else "infinity"
            raise ValueError(f"{name}: contains {what} (first at row {r}, column {col}); finite values are required")
    return a


def check_target(y: Any, n: int, name: str = "y") -> np.ndarray:
    _reject_unsupported(y, name)
    if y is None:
        raise ValueError(f"{name}: this estimator requires y to be passed, but the target y is None")
    a = np.asarray(y)
    if np.iscomplexobj(a):
        raise ValueError(f"{name}: Complex data not supported")
    if a.ndim == 2 and a.shape[1] == 1:
        warnings.warn(
            "A column-vector y was passed when a 1d array was expected. Please change the shape of y to "
            "(n_samples,), for example using ravel().",
            DataConversionWarning,
            stacklevel=3,
        )
        a = a[:, 0]
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array (n_samples,), got shape {a.shape} (one output per model)")
    try:
        a = np.ascontiguousarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must contain numbers, got dtype {a.dtype}") from None
    if a.shape[0] != n:
        raise ValueError(f"{name}: has {a.shape[0]} samples but X has {n}; they must match")
    bad = ~np.isfinite(a)
    if bad.any():
        k = int(np.argmax(bad))
        what = "NaN" if np.isnan(a[k]) else "infinity"
        raise ValueError(f"Input {name} contains {what} (first at sample {k}); finite values are required")
    return a


# predict refuses inputs more than this many half-ranges of the training data from its centre
MAX_NORMALISED_INPUT = 1e6


def _feature_names(X: Any):
    """Column names of a table with string column names (as scikit-learn), else None."""
    cols = getattr(X, "columns", None)
    if cols is None:
        return None
    names = [c for c in cols]
    if names and all(isinstance(c, str) for c in names):
        return np.array(names, dtype=object)
    return None


def _scaling(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Offset and scale mapping the column range onto [-1, 1] (scale 1 for a constant column)."""
    lo, hi = a.min(axis=0), a.max(axis=0)
    off = 0.5 * (hi + lo)
    sc = 0.5 * (hi - lo)
    sc = np.where(sc > 1e-12 * np.maximum(1.0, np.abs(off)), sc, 1.0)
    return off, sc


def _resolve_rates(lr: Any) -> tuple[float, float, float]:
    if isinstance(lr, dict):
        unknown = set(lr) - {"w", "c", "sigma"}
        if unknown:
            raise ValueError(f"learning_rates: unknown keys {sorted(unknown)}; expected 'w', 'c', 'sigma'")
        out = (lr.get("w", 0.0), lr.get("c", 0.0), lr.get("sigma", 0.0))
    elif np.isscalar(lr):
        out = (lr, lr, lr)
    else:
        out = tuple(lr)
        if len(out) != 3:
            raise ValueError(f"learning_rates: expected (eta_w, eta_c, eta_sigma), got {lr!r}")
    vals = tuple(float(v) for v in out)
    if any(not math.isfinite(v) or v < 0 for v in vals):
        raise ValueError(f"learning_rates: must be finite and >= 0, got {vals}")
    return vals  # type: ignore[return-value]


def resolve_de(de: Any) -> dict[str, Any]:
    """DE settings: ``None`` -> defaults, a dict overrides some defaults."""
    cfg = dict(DEFAULT_DE)
    if de is None:
        return cfg
    if not isinstance(de, dict):
        raise ValueError(f"de: expected None or a dict of DE settings, got {type(de).__name__}")
    unknown = set(de) - set(DEFAULT_DE)
    if unknown:
        raise ValueError(f"de: unknown settings {sorted(unknown)}; known: {sorted(DEFAULT_DE)}")
    cfg.update(de)
    if cfg["variant"] not in ("efficient", "full"):
        raise ValueError(f"de.variant: expected 'efficient' or 'full', got {cfg['variant']!r}")
    return cfg


def map_for_workers(workers: Any) -> tuple[Callable, Any]:
    """A map-like callable for ``workers`` and the pool to shut down afterwards (or None)."""
    if workers is None or workers == 1:
        return map, None
    if callable(workers):
        return workers, None
    if isinstance(workers, int) and workers > 1:
        pool = ProcessPoolExecutor(max_workers=workers)
        return (lambda f, items: pool.map(f, items, chunksize=max(1, len(items) // (4 * workers)))), pool
    raise ValueError(f"de.workers: expected None, an int >= 1 or a map-like callable, got {workers!r}")


_BLAS_LIMITED = threading.local()  # inside a _one_blas_thread region of this thread


@contextmanager
def _one_blas_thread():
    """Limit BLAS to one thread if threadpoolctl is available (small solves, shared CPUs, process
    pools). Nested regions cost nothing (threadpoolctl's look-up of the libraries takes about a
    millisecond, more than the small solves inside the identifiers' selection loops)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - optional
        yield
        return
    if getattr(_BLAS_LIMITED, "on", False):
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        _BLAS_LIMITED.on = True
        try:
            yield
        finally:
            _BLAS_LIMITED.on = False


def ridge_solve(A: np.ndarray, b: np.ndarray, ridge: float, gram: tuple | None = None) -> np.ndarray:
    """argmin ||A w - b||^2 + ridge ||w||^2, in the primal or dual form (whichever is smaller);
    ``gram``: ``_gram(A, b)`` if already computed (the primal form's products, not changed)."""
    with _one_blas_thread():
        return _ridge_solve(A, b, ridge, gram)


def basis_ridge_scale(n_inputs: int, n_rules: int, nonlinear_factor: float) -> np.ndarray | None:
    """Column scale d of the consequent design (columns m * R + j) for a basis-dependent ridge.

    Solving ridge least squares on A / d and dividing the solution by d penalises w_m by
    ridge * d_m^2: d = 1 for the constant and the linear terms x_i of the expansion and
    sqrt(nonlinear_factor) for sin, cos and the products. ``None`` when the factor is 1
    (the plain, uniform ridge).
    """
    if float(nonlinear_factor) == 1.0:
        return None
    d = np.full(4 * n_inputs, math.sqrt(float(nonlinear_factor)))
    d[0] = 1.0
    d[1] = 1.0
    d[4 * np.arange(1, n_inputs)] = 1.0
    return np.repeat(d, n_rules)


def scaled_ridge_solve(A: np.ndarray, b: np.ndarray, ridge: float, scale: np.ndarray | None, gram: tuple | None = None) -> np.ndarray:
    """``ridge_solve`` with a per-column penalty ridge * scale^2 (``scale=None``: uniform; only then ``gram``)."""
    if scale is None:
        return ridge_solve(A, b, ridge, gram)
    return ridge_solve(A / scale, b, ridge) / scale


def _ridge_row_scale(A: np.ndarray) -> float:
    """The relative ridge's unit: the mean squared row norm of ``A`` (at least 1)."""
    return max(1.0, float(np.mean(np.einsum("ij,ij->i", A, A)))) if A.shape[0] else 1.0


def _ridge_primal(G: np.ndarray, Atb: np.ndarray, lam: float) -> np.ndarray:
    """The primal ridge solve (AᵀA + λI) w = Aᵀb from ``G`` = AᵀA (changed in place) and ``Atb`` = Aᵀb;
    raises ``np.linalg.LinAlgError`` where G + λI is singular."""
    G[np.diag_indices_from(G)] += lam
    return np.linalg.solve(G, Atb)


def _gram(A: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The primal ridge solve's products of ``A`` and ``b``: (the ridge's unit, AᵀA, Aᵀb)."""
    return _ridge_row_scale(A), A.T @ A, A.T @ b


def _ridge_solve(A: np.ndarray, b: np.ndarray, ridge: float, gram: tuple | None = None) -> np.ndarray:
    n, p = A.shape
    if p <= n:
        row, G, Atb = _gram(A, b) if gram is None else (gram[0], gram[1].copy(), gram[2])
        try:
            return _ridge_primal(G, Atb, ridge * row)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(A, b, rcond=None)[0]
    lam = ridge * _ridge_row_scale(A)
    G = A @ A.T
    G[np.diag_indices_from(G)] += lam
    try:
        return A.T @ np.linalg.solve(G, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]


# --------------------------------------------------------------------------- DE stage


class StaticEvaluator:
    """RMSE (normalised units) of a candidate on a static data set (one-step)."""

    def __init__(self, Xn: np.ndarray, yn: np.ndarray, eps: float, freq: float):
        self.Xn, self.yn, self.eps, self.freq = Xn, yn, eps, freq

    def lsq_data(self) -> tuple[np.ndarray, np.ndarray]:
        return self.Xn, self.yn

    def rmse(self, c: np.ndarray, s: np.ndarray, W: np.ndarray) -> float:
        out = np.empty(self.Xn.shape[0])
        K.predict_batch(self.Xn, c, s, W, self.eps, self.freq, out)
        return float(np.sqrt(np.mean((out - self.yn) ** 2)))


class DEObjective:
    """Picklable DE objective over a flat parameter vector (both variants)."""

    def __init__(self, evaluator: Any, R: int, N: int, W0: np.ndarray, variant: str, eps: float, freq: float,
                 ridge: float, lsq_extra: tuple[np.ndarray, np.ndarray] | None = None,
                 nonlinear_ridge_factor: float = 1.0):
        self.ev, self.R, self.N, self.W0 = evaluator, R, N, W0
        self.scale = basis_ridge_scale(N, R, nonlinear_ridge_factor)
        self.variant, self.eps, self.freq, self.ridge = variant, eps, freq, ridge
        Xl, yl = evaluator.lsq_data()
        if lsq_extra is not None:
            Xl = np.ascontiguousarray(np.concatenate([lsq_extra[0], Xl]))
            yl = np.ascontiguousarray(np.concatenate([lsq_extra[1], yl]))
        self.Xl, self.yl = Xl, yl

    def unpack(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R, N = self.R, self.N
        c = np.ascontiguousarray(v[: R * N].reshape(R, N))
        s = np.ascontiguousarray(v[R * N: 2 * R * N].reshape(R, N))
        if self.variant == "full":
            W = np.ascontiguousarray(v[2 * R * N:].reshape(self.W0.shape))
        else:
            A = np.empty((self.Xl.shape[0], self.W0.size))
            K.consequent_design(self.Xl, c, s, self.eps, self.freq, A)
            W = np.ascontiguousarray(scaled_ridge_solve(A, self.yl, self.ridge, self.scale).reshape(self.W0.shape))
        return c, s, W

    def __call__(self, v: np.ndarray) -> float:
        c, s, W = self.unpack(np.asarray(v, dtype=float))
        if not np.all(np.isfinite(W)):
            return math.inf
        r = self.ev.rmse(c, s, W)
        return r if math.isfinite(r) else math.inf


def run_de_stage(c: np.ndarray, s: np.ndarray, W: np.ndarray, evaluator: Any, cfg: dict[str, Any], eps: float,
                 freq: float, seed: int | None, progress: Callable | None = None,
                 lsq_extra: tuple[np.ndarray, np.ndarray] | None = None, nonlinear_ridge_factor: float = 1.0):
    """Refine (c, s, W) by DE; returns (c, s, W, DEResult).

    Efficient variant: for each candidate (c, sigma) the consequents are the ridge least-squares
    solution on the one-step data of the DE set plus ``lsq_extra`` (the stage-1 data), and the
    fitness is the evaluator's RMSE on the DE set (in its prediction mode).
    """
    R, N = c.shape
    variant = cfg["variant"]
    cm = float(cfg["center_margin"])
    smin, smax = (float(v) for v in cfg["sigma_bounds"])
    x0 = [c.ravel(), np.clip(np.abs(s.ravel()), smin, smax)]
    lo = [np.full(R * N, -1.0 - cm), np.full(R * N, smin)]
    hi = [np.full(R * N, 1.0 + cm), np.full(R * N, smax)]
    if variant == "full":
        d = np.maximum(float(cfg["weight_margin"]), np.abs(W.ravel()))
        x0.append(W.ravel())
        lo.append(W.ravel() - d)
        hi.append(W.ravel() + d)
    x0v, lov, hiv = np.concatenate(x0), np.concatenate(lo), np.concatenate(hi)
    x0v = np.clip(x0v, lov, hiv)
    obj = DEObjective(evaluator, R, N, W.copy(), variant, eps, freq, float(cfg["ridge"]), lsq_extra,
                      nonlinear_ridge_factor)
    map_fn, pool = map_for_workers(cfg["workers"])
    try:
        res = differential_evolution(obj, x0v, lov, hiv, pop_size=int(cfg["pop_size"]),
                                     generations=int(cfg["generations"]), F=float(cfg["F"]), CR=float(cfg["CR"]),
                                     init_spread=float(cfg["init_spread"]), seed=seed, map_fn=map_fn,
                                     progress=progress)
    finally:
        if pool is not None:
            pool.shutdown()
    if variant == "efficient":
        # keep the BP consequents if least squares never beat them at the start point
        start = obj.ev.rmse(c, s, W)
        if start <= res.fun:
            return c, s, W, res
    c2, s2, W2 = obj.unpack(res.x)
    return c2, s2, W2, res


# --------------------------------------------------------------------------- estimator


class HNFNRegressor:
    """Hybrid Neuro-Fuzzy Network regressor (one output).

    Parameters (docs/hnfn.md; all only stored by ``__init__``)
    ----------
    entropy_threshold : float in [0, 0.5]
        ENT-bar of the structure generation: a lower value gives fewer rules.
    sigma_init : float
        Width of a new rule, in normalised input units (inputs are scaled to [-1, 1]).
    max_rules : int or None
        Optional cap on the rule count.
    learning_rates : (eta_w, eta_c, eta_sigma), a dict with keys w, c, sigma, or one float
        BP rates for consequent weights, centres and widths (normalised units).
    epochs : int
        BP epochs over the training set after structure generation.
    de : dict or None
        Settings of the DE stage (see ``DEFAULT_DE``); the stage runs when ``fit`` gets
        ``X_de`` and ``y_de``.
    random_state : int or None
        Seed of the random parts (random consequent init, sample order, DE).
    eps : float
        The epsilon of sigma^2 + eps in the membership.
    frequency : float
        The frequency of the trigonometric expansion (pi by default).
    guard : bool
        Apply the convergence guard (eta < 2/||P||^2, capped at ``guard_margin`` times
        the bound) at every BP step.
    guard_margin : float in (0, 1)
    consequent_init : "lsq" | "random" | "target"
        "random": new rules get weights uniform in [-1, 1] (the paper's choice); "target":
        a constant equal to the sample's target; "lsq": "target", then all consequents
        solved by ridge least squares before BP (the default, [choice]).
    ridge : float
        Relative ridge of the least-squares consequent fit.
    nonlinear_ridge_factor : float > 0
        The ridge of the nonlinear basis terms (sin, cos, products) is this many times
        ``ridge`` (the constant and the linear terms keep ``ridge``), in every consequent
        least-squares solve (stage 1 and the efficient DE). Large values shrink each rule's
        consequent towards a local linear model. 1 (default) = one uniform ridge.
    shuffle : bool
        Shuffle the sample order in each BP epoch (a static regression; the dynamic helper
        trains in time order in its SSPM modes).
    online_structure : bool
        Let ``partial_fit`` add rules by the entropy criterion on a fitted model.
    """

    def __init__(
        self,
        entropy_threshold: float = 0.1,
        sigma_init: float = 0.4,
        max_rules: int | None = None,
        learning_rates: Any = (0.05, 0.01, 0.01),
        epochs: int = 50,
        de: dict | None = None,
        random_state: int | None = None,
        *,
        eps: float = 1e-6,
        frequency: float = math.pi,
        guard: bool = True,
        guard_margin: float = 0.5,
        consequent_init: str = "lsq",
        ridge: float = 1e-6,
        shuffle: bool = True,
        online_structure: bool = False,
        nonlinear_ridge_factor: float = 1.0,
    ):
        self.entropy_threshold = entropy_threshold
        self.sigma_init = sigma_init
        self.max_rules = max_rules
        self.learning_rates = learning_rates
        self.epochs = epochs
        self.de = de
        self.random_state = random_state
        self.eps = eps
        self.frequency = frequency
        self.guard = guard
        self.guard_margin = guard_margin
        self.consequent_init = consequent_init
        self.ridge = ridge
        self.shuffle = shuffle
        self.online_structure = online_structure
        self.nonlinear_ridge_factor = nonlinear_ridge_factor

    # ---------------------------------------------------------------- sklearn plumbing
    @classmethod
    def _get_param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return [p for p in sig.parameters if p != "self"]

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self._get_param_names()}

    def set_params(self, **params: Any) -> "HNFNRegressor":
        valid = set(self._get_param_names())
        for k, v in params.items():
            if k not in valid:
                raise ValueError(f"Invalid parameter {k!r} for estimator {type(self).__name__}; valid: {sorted(valid)}")
            setattr(self, k, v)
        return self

    def __repr__(self) -> str:
        defaults = {k: p.default for k, p in inspect.signature(type(self).__init__).parameters.items() if k != "self"}
        changed = []
        for k, v in self.get_params().items():
            d = defaults.get(k)
            try:
                same = bool(v == d) if not isinstance(v, np.ndarray) else False
            except Exception:
                same = False
            if not same:
                changed.append(f"{k}={v!r}")
        return f"{type(self).__name__}({', '.join(changed)})"

    def __sklearn_tags__(self):  # only called by scikit-learn itself
        from sklearn.utils import InputTags, RegressorTags, Tags, TargetTags

        return Tags(estimator_type="regressor", target_tags=TargetTags(required=True), transformer_tags=None,
                    classifier_tags=None, regressor_tags=RegressorTags(), input_tags=InputTags())

    def score(self, X: Any, y: Any) -> float:
        """Coefficient of determination R^2 of ``predict(X)``."""
        yp = self.predict(X)
        yt = check_target(y, yp.shape[0])
        ss_res = float(np.sum((yt - yp) ** 2))
        ss_tot = float(np.sum((yt - yt.mean()) ** 2))
        if ss_tot == 0.0:
            return 1.0 if ss_res == 0.0 else 0.0
        return 1.0 - ss_res / ss_tot

    # ---------------------------------------------------------------- helpers
    def _validate_params(self) -> None:
        t = self.entropy_threshold
        if not (isinstance(t, (int, float)) and 0.0 <= t <= 0.5):
            raise ValueError(f"entropy_threshold: must be in [0, 0.5], got {t!r}")
        if not (isinstance(self.sigma_init, (int, float)) and self.sigma_init > 0):
            raise ValueError(f"sigma_init: must be > 0, got {self.sigma_init!r}")
        if self.max_rules is not None and not (isinstance(self.max_rules, (int, np.integer)) and self.max_rules >= 1):
            raise ValueError(f"max_rules: must be None or an int >= 1, got {self.max_rules!r}")
        if not (isinstance(self.epochs, (int, np.integer)) and self.epochs >= 0):
            raise ValueError(f"epochs: must be an int >= 0, got {self.epochs!r}")
        if not (0.0 < float(self.guard_margin) < 1.0):
            raise ValueError(f"guard_margin: must be in (0, 1), got {self.guard_margin!r}")
        if not (float(self.eps) > 0):
            raise ValueError(f"eps: must be > 0, got {self.eps!r}")
        if self.consequent_init not in ("lsq", "random", "target"):
            raise ValueError(f"consequent_init: expected 'lsq', 'random' or 'target', got {self.consequent_init!r}")
        f = self.nonlinear_ridge_factor
        if isinstance(f, bool) or not (isinstance(f, (int, float, np.integer, np.floating)) and math.isfinite(f) and f > 0):
            raise ValueError(f"nonlinear_ridge_factor: must be a finite number > 0, got {f!r}")
        _resolve_rates(self.learning_rates)
        resolve_de(self.de)

    def _check_fitted(self) -> None:
        if not hasattr(self, "centers_"):
            raise NotFittedError(
                f"This {type(self).__name__} instance is not fitted yet; call 'fit' (or 'partial_fit') first, or load a model"
            )

    def _check_X(self, X: Any, name: str = "X") -> np.ndarray:
        a = check_array_2d(X, name)
        if a.shape[1] != self.n_features_in_:
            raise ValueError(
                f"X has {a.shape[1]} features, but {type(self).__name__} is expecting {self.n_features_in_} "
                f"features as input ({name})"
            )
        return a

    def _seed(self, offset: int) -> int:
        if self.random_state is None:
            return int(np.random.default_rng().integers(0, 2**31 - 1))
        return (int(self.random_state) * 7919 + offset) % (2**31 - 1)

    def _xn(self, X: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray((X - self.x_offset_) / self.x_scale_)

    def _yn(self, y: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray((y - self.y_offset_) / self.y_scale_)

    def _init_state(self, X: np.ndarray, y: np.ndarray) -> None:
        self.n_features_in_ = X.shape[1]
        self.x_offset_, self.x_scale_ = _scaling(X)
        yo, ys = _scaling(y[:, None])
        self.y_offset_, self.y_scale_ = float(yo[0]), float(ys[0])
        N = X.shape[1]
        self.centers_ = np.zeros((0, N))
        self.sigmas_ = np.zeros((0, N))
        self.weights_ = np.zeros((4 * N, 0))
        self.rule_history_ = np.zeros(0, dtype=np.int64)
        self.rule_entropy_ = np.zeros(0)
        self.guard_count_ = 0
        self.n_updates_ = 0
        self.n_samples_seen_ = 0
        self.train_mse_ = np.zeros(0)
        self.de_history_ = np.zeros(0)

    def _grow(self, Xn: np.ndarray, yn: np.ndarray, offset: int, online: bool = False, first_index: int = 0) -> None:
        """Entropy structure generation over Xn, appending to the current rules."""
        R0, N = self.centers_.shape
        cap = R0 + Xn.shape[0] if self.max_rules is None else max(int(self.max_rules), R0)
        c = np.zeros((cap, N))
        s = np.zeros((cap, N))
        W = np.zeros((4 * N, cap))
        c[:R0], s[:R0], W[:, :R0] = self.centers_, self.sigmas_, self.weights_
        idx = np.zeros(max(cap - R0, 1), dtype=np.int64)
        ent = np.zeros(max(cap - R0, 1))
        mode = K.INIT_RANDOM if self.consequent_init == "random" else K.INIT_TARGET
        kern = K.structure_online if online else K.structure_batch
        R = kern(Xn, yn, c, s, W, R0, cap, float(self.entropy_threshold), float(self.sigma_init), float(self.eps),
                 float(self.frequency), mode, self._seed(offset), idx, ent)
        self.centers_ = np.ascontiguousarray(c[:R])
        self.sigmas_ = np.ascontiguousarray(s[:R])
        self.weights_ = np.ascontiguousarray(W[:, :R])
        self.rule_history_ = np.concatenate([self.rule_history_, idx[: R - R0] + first_index])
        self.rule_entropy_ = np.concatenate([self.rule_entropy_, ent[: R - R0]])

    def _bp(self, Xn: np.ndarray, yn: np.ndarray, epochs: int, shuffle: bool, offset: int) -> np.ndarray:
        ew, ec, es = _resolve_rates(self.learning_rates)
        mse = np.empty(epochs)
        cnt = K.bp_epochs(Xn, yn, self.centers_, self.sigmas_, self.weights_, self.n_rules_, float(self.eps),
                          float(self.frequency), ew, ec, es, int(epochs), bool(self.guard), float(self.guard_margin),
                          bool(shuffle), self._seed(offset), mse)
        self.guard_count_ += int(cnt)
        self.n_updates_ += int(epochs) * Xn.shape[0]
        return mse

    def _mse(self, Xn: np.ndarray, yn: np.ndarray) -> float:
        out = np.empty(Xn.shape[0])
        K.predict_batch(Xn, self.centers_, self.sigmas_, self.weights_, float(self.eps), float(self.frequency), out)
        d = out - yn
        v = float(np.mean(d * d))
        return v if math.isfinite(v) else math.inf

    def _bp_keep_best(self, Xn: np.ndarray, yn: np.ndarray, epochs: int) -> np.ndarray:
        """``epochs`` BP epochs, one at a time; the parameters of the epoch with the lowest training
        MSE are kept, the starting (least-squares) model included, so BP never returns a model
        worse on its training data than the one it started from. Returns the MSE after each epoch."""
        best = self._mse(Xn, yn)
        keep = (self.centers_.copy(), self.sigmas_.copy(), self.weights_.copy())
        mse = np.empty(epochs)
        for e in range(epochs):
            self._bp(Xn, yn, 1, bool(self.shuffle), 2 + 1000 * e)
            mse[e] = self._mse(Xn, yn)
            if mse[e] < best:
                best = mse[e]
                keep = (self.centers_.copy(), self.sigmas_.copy(), self.weights_.copy())
        self.centers_, self.sigmas_, self.weights_ = (np.ascontiguousarray(a) for a in keep)
        self.best_train_mse_ = best
        return mse

    def _structure(self, X: Any, y: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stage 1's start (``fit``): the checked data, the scaling and the entropy structure on it;
        returns (X, Xn, yn), X checked and the normalised training pairs."""
        self._validate_params()
        names = _feature_names(X)
        X = check_array_2d(X, "X", min_samples=2)
        y = check_target(y, X.shape[0])
        self._init_state(X, y)
        if names is not None:
            self.feature_names_in_ = names
        Xn, yn = self._xn(X), self._yn(y)
        self._grow(Xn, yn, 1)
        return X, Xn, yn

    def _lsq_consequents(self, Xn: np.ndarray, yn: np.ndarray, share: bool = False) -> tuple | None:
        """The consequents by (ridge) least squares on the current rules. ``share``: returns the
        consequent design and, where the solve is the plain primal one, its products (``_gram``)
        for ``_ridge_path`` (else None)."""
        A = np.empty((Xn.shape[0], self.weights_.size))
        K.consequent_design(Xn, self.centers_, self.sigmas_, float(self.eps), float(self.frequency), A)
        scale = basis_ridge_scale(Xn.shape[1], self.weights_.shape[1], float(self.nonlinear_ridge_factor))
        gram = None
        if share and scale is None and A.shape[1] <= A.shape[0]:
            with _one_blas_thread():
                gram = _gram(A, yn)
        w = scaled_ridge_solve(A, yn, float(self.ridge), scale, gram)
        if np.all(np.isfinite(w)):
            self.weights_ = np.ascontiguousarray(w.reshape(self.weights_.shape))
        return (A, gram) if share else None

    def ridge_path(self, X: Any, y: Any, ridges) -> list["HNFNRegressor"]:
        """This model fitted on (X, y) at each ridge of ``ridges``: the same models as
        ``fit(X, y)`` with ``ridge`` set to each (the entropy structure does not depend on the
        ridge), with the consequent design and its Gram matrix computed once. Only for a model
        fitted on exactly (X, y) by least squares alone (``epochs`` 0, ``consequent_init`` "lsq",
        no DE); a case outside the shared primal solve (a basis-dependent ridge, more consequent
        terms than samples, a failed solve) is fitted from scratch."""
        return self._ridge_path(X, y, ridges)

    def _fit_lsq_path(self, X: Any, y: Any, ridges) -> list["HNFNRegressor"]:
        """``[fit(X, y)] + ridge_path(X, y, ridges)`` for a model fitted by least squares alone
        (``epochs`` 0, ``consequent_init`` "lsq", no DE): the same models to the last digit, but the
        consequent design is computed once for the fit and the path, and no model's training MSE
        (``best_train_mse_``, not set) is computed. For callers that fit many candidates and score
        them on other data (the identifiers' residual candidates, ``ident.identifier.fit_candidates``)
        [choice: speed, measured 2026-12-17 (docs/benchmarks.md, "identify faster, the same models"):
        the training MSE's predictions and the repeated design were a tenth of ``hnfn-auv identify``'s
        time on the speed log]."""
        if int(self.epochs) != 0 or self.consequent_init != "lsq" or self.de is not None:
            raise ValueError("_fit_lsq_path: only for a model fitted by least squares alone (epochs 0, consequent_init 'lsq', no DE)")
        X, Xn, yn = self._structure(X, y)
        A, gram = self._lsq_consequents(Xn, yn, share=True)
        self.train_mse_ = np.empty(0)  # (as ``fit``'s ``_bp_keep_best`` with no epochs, its MSE left out)
        self.n_samples_seen_ = X.shape[0]
        return [self] + (self._ridge_path(X, y, ridges, design=A, gram=gram, score=False) if len(ridges) else [])

    def _ridge_path(self, X: Any, y: Any, ridges, design: np.ndarray | None = None, gram: tuple | None = None,
                    score: bool = True) -> list["HNFNRegressor"]:
        """``ridge_path``; ``design``: this model's consequent design on (X, y) if already computed, ``gram``
        its products (``_gram``, on the normalised targets);
        ``score=False``: the models' training MSE not computed (``best_train_mse_`` not set)."""
        self._check_fitted()
        if int(self.epochs) != 0 or self.consequent_init != "lsq":
            raise ValueError("ridge_path: only for a model fitted by least squares alone (epochs 0, consequent_init 'lsq')")
        X = check_array_2d(X, "X", min_samples=2)
        y = check_target(y, X.shape[0])
        params = self.get_params()

        def fresh(r):
            m = HNFNRegressor(**{**params, "ridge": float(r)})
            return m.fit(X, y) if score else m._fit_lsq_path(X, y, [])[0]

        Xn, yn = self._xn(X), self._yn(y)
        if design is None:
            A = np.empty((Xn.shape[0], self.weights_.size))
            K.consequent_design(Xn, self.centers_, self.sigmas_, float(self.eps), float(self.frequency), A)
        else:
            A = design
        n, p = A.shape
        if basis_ridge_scale(Xn.shape[1], self.weights_.shape[1], float(self.nonlinear_ridge_factor)) is not None or p > n:
            return [fresh(r) for r in ridges]
        out = []
        with _one_blas_thread():  # _ridge_solve's primal form, the Gram matrix and Aᵀy once
            row, G0, Atb = _gram(A, yn) if gram is None else gram
            for r in ridges:
                try:
                    w = _ridge_primal(G0.copy(), Atb, float(r) * row)
                except np.linalg.LinAlgError:
                    w = None
                if w is None or not np.all(np.isfinite(w)):
                    out.append(fresh(r))
                    continue
                m = copy.deepcopy(self)
                m.ridge = float(r)
                m.weights_ = np.ascontiguousarray(w.reshape(self.weights_.shape))
                if score:
                    m.best_train_mse_ = m._mse(Xn, yn)
                m.train_mse_ = np.empty(0)
                out.append(m)
        return out

    @property
    def n_rules_(self) -> int:
        self._check_fitted()
        return int(self.centers_.shape[0])

    @property
    def n_basis_(self) -> int:
        self._check_fitted()
        return 4 * int(self.n_features_in_)

    # ---------------------------------------------------------------- public API
    def fit(self, X: Any, y: Any, X_de: Any = None, y_de: Any = None, progress: Callable | None = None
            ) -> "HNFNRegressor":
        """Stage 1 (entropy structure + BP) on (X, y); stage 2 (DE) on (X_de, y_de) if given.

        Like scikit-learn, a table with string column names (e.g. a pandas DataFrame) sets
        ``feature_names_in_``; ``predict`` then checks that it gets the same columns in the same order.
        """
        if (X_de is None) != (y_de is None):
            raise ValueError("X_de and y_de: give both (the DE data set) or neither")
        X, Xn, yn = self._structure(X, y)
        if self.consequent_init == "lsq":
            self._lsq_consequents(Xn, yn)
        self.train_mse_ = self._bp_keep_best(Xn, yn, int(self.epochs))
        self.n_samples_seen_ = X.shape[0]
        if X_de is not None:
            Xd = self._check_X(X_de, "X_de")
            yd = check_target(y_de, Xd.shape[0], "y_de")
            ev = StaticEvaluator(self._xn(Xd), self._yn(yd), float(self.eps), float(self.frequency))
            self.run_de(ev, progress=progress, lsq_extra=(Xn, yn))
        return self

    def run_de(self, evaluator: Any, progress: Callable | None = None,
               lsq_extra: tuple[np.ndarray, np.ndarray] | None = None):
        """Stage 2 with any evaluator exposing ``rmse(c, s, W)`` and ``lsq_data()`` (normalised units)."""
        cfg = resolve_de(self.de)
        c, s, W, res = run_de_stage(self.centers_, self.sigmas_, self.weights_, evaluator, cfg, float(self.eps),
                                    float(self.frequency), self._seed(3), progress, lsq_extra,
                                    float(self.nonlinear_ridge_factor))
        self.centers_, self.sigmas_, self.weights_ = c, s, W
        self.de_history_ = res.history
        self.de_evals_ = res.n_evals
        return res

    def partial_fit(self, X: Any, y: Any) -> "HNFNRegressor":
        """On-line stage: one guarded BP pass over the given samples, in order.

        On an unfitted model the scaling and the structure come from this batch first.
        With ``online_structure`` the entropy criterion may add rules sample by sample.
        """
        self._validate_params()
        X = check_array_2d(X, "X", min_samples=1)
        y = check_target(y, X.shape[0])
        if not hasattr(self, "centers_"):
            self._init_state(X, y)
            Xn, yn = self._xn(X), self._yn(y)
            self._grow(Xn, yn, 11)
            if self.consequent_init == "lsq" and X.shape[0] > 1:
                self._lsq_consequents(Xn, yn)
        else:
            X = self._check_X(X)
            Xn, yn = self._xn(X), self._yn(y)
            if self.online_structure:
                for k in range(Xn.shape[0]):
                    self._grow(Xn[k:k + 1], yn[k:k + 1], 12 + self.n_updates_, online=True,
                               first_index=self.n_samples_seen_)
                    self._bp(Xn[k:k + 1], yn[k:k + 1], 1, False, 13)
                    self.n_samples_seen_ += 1
                return self
        self._bp(Xn, yn, 1, False, 13)
        self.n_samples_seen_ += X.shape[0]
        return self

    def predict(self, X: Any) -> np.ndarray:
        self._check_fitted()
        self._check_feature_names(X)
        X = self._check_X(X)
        Xn = self._xn(X)
        big = np.abs(Xn) > MAX_NORMALISED_INPUT
        if big.any():
            r, c = np.argwhere(big)[0]
            name = self.feature_names_in_[c] if hasattr(self, "feature_names_in_") else f"column {c}"
            raise ValueError(f"X: {name} = {float(X[r, c]):.3g} at row {r} is {float(abs(Xn[r, c])):.3g} times the half-range "
                             f"of the training data; the model cannot predict that far outside it")
        out = np.empty(X.shape[0])
        K.predict_batch(Xn, self.centers_, self.sigmas_, self.weights_, float(self.eps), float(self.frequency), out)
        y = out * self.y_scale_ + self.y_offset_
        if not np.all(np.isfinite(y)):
            r = int(np.flatnonzero(~np.isfinite(y))[0])
            raise ValueError(f"X: the prediction at row {r} is not finite (inputs far outside the training range?)")
        return y

    def _check_feature_names(self, X: Any) -> None:
        names = _feature_names(X)
        fitted = getattr(self, "feature_names_in_", None)
        if fitted is None or names is None:
            return
        if list(names) != list(fitted):
            raise ValueError(f"X: columns {list(names)} do not match the columns the model was fitted on, in order: "
                             f"{list(fitted)}")

    def input_sensitivity(self, X: Any) -> np.ndarray:
        """dy/dx for every sample, (n, N), in original units (analytic)."""
        self._check_fitted()
        X = self._check_X(X)
        G = np.empty(X.shape)
        K.input_gradient_batch(self._xn(X), self.centers_, self.sigmas_, self.weights_, float(self.eps),
                               float(self.frequency), G)
        return G * (self.y_scale_ / self.x_scale_)

    # ---------------------------------------------------------------- persistence
    def to_dict(self) -> dict[str, Any]:
        self._check_fitted()
        params = self.get_params()
        de = params.get("de")
        if isinstance(de, dict) and callable(de.get("workers")):
            de = {**de, "workers": None}  # a map-like callable cannot be stored
            params["de"] = de
        if isinstance(params.get("learning_rates"), tuple):
            params["learning_rates"] = list(params["learning_rates"])
        return {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "params": params,
            "state": {
                "n_features_in": int(self.n_features_in_),
                "n_rules": self.n_rules_,
                "centers": self.centers_.tolist(),
                "sigmas": self.sigmas_.tolist(),
                "weights": self.weights_.tolist(),
                "x_offset": self.x_offset_.tolist(),
                "x_scale": self.x_scale_.tolist(),
                "y_offset": float(self.y_offset_),
                "y_scale": float(self.y_scale_),
                "guard_count": int(self.guard_count_),
                "n_updates": int(self.n_updates_),
                "n_samples_seen": int(self.n_samples_seen_),
                "rule_history": self.rule_history_.tolist(),
                "rule_entropy": self.rule_entropy_.tolist(),
                **({"feature_names_in": [str(n) for n in self.feature_names_in_]} if hasattr(self, "feature_names_in_") else {}),
            },
        }

    def save(self, path: str | Path) -> Path:
        from hnfn_auv.io import write_json

        return write_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: Any, source: str = "<dict>") -> "HNFNRegressor":
        def bad(msg: str) -> ModelFileError:
            return ModelFileError(f"{source}: {msg}")

        if not isinstance(d, dict):
            raise bad("not an HNFN model (top level is not a JSON object)")
        if d.get("format") != FORMAT_NAME:
            raise bad(f"field 'format': expected {FORMAT_NAME!r}, got {d.get('format')!r}")
        ver = d.get("format_version")
        if not isinstance(ver, int):
            raise bad(f"field 'format_version': expected an integer, got {ver!r}")
        if ver > FORMAT_VERSION:
            raise bad(f"format_version {ver} is newer than this program supports ({FORMAT_VERSION}); upgrade hnfn-auv")
        if ver < 1:
            raise bad(f"field 'format_version': invalid value {ver}")
        params, st = d.get("params"), d.get("state")
        if not isinstance(params, dict):
            raise bad("field 'params': missing or not an object")
        if not isinstance(st, dict):
            raise bad("field 'state': missing or not an object")
        valid = set(cls._get_param_names())
        unknown = set(params) - valid
        if unknown:
            raise bad(f"field 'params': unknown parameters {sorted(unknown)}")
        if isinstance(params.get("learning_rates"), list):
            params = {**params, "learning_rates": tuple(params["learning_rates"])}
        if isinstance(params.get("de"), dict) and isinstance(params["de"].get("sigma_bounds"), list):
            params["de"] = {**params["de"], "sigma_bounds": tuple(params["de"]["sigma_bounds"])}
        m = cls(**params)
        try:
            m._validate_params()
        except ValueError as exc:
            raise bad(f"field 'params': {exc}") from None

        def arr(key: str, shape: tuple[int, ...]) -> np.ndarray:
            if key not in st:
                raise bad(f"field 'state.{key}': missing")
            try:
                a = np.asarray(st[key], dtype=np.float64)
            except (TypeError, ValueError):
                raise bad(f"field 'state.{key}': expected numbers") from None
            if a.size == 0 and 0 in shape:
                a = a.reshape(shape)
            if a.shape != shape:
                raise bad(f"field 'state.{key}': expected shape {shape}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise bad(f"field 'state.{key}': contains non-finite values")
            return np.ascontiguousarray(a)

        N, R = st.get("n_features_in"), st.get("n_rules")
        if not isinstance(N, int) or N < 1:
            raise bad(f"field 'state.n_features_in': expected an integer >= 1, got {N!r}")
        if not isinstance(R, int) or R < 0:
            raise bad(f"field 'state.n_rules': expected an integer >= 0, got {R!r}")
        m.n_features_in_ = N
        m.centers_ = arr("centers", (R, N))
        m.sigmas_ = arr("sigmas", (R, N))
        if np.any(m.sigmas_ <= 0):
            r, c = np.argwhere(m.sigmas_ <= 0)[0]
            raise bad(f"field 'state.sigmas': widths must be > 0, got {float(m.sigmas_[r, c])} at rule {r}, input {c}")
        m.weights_ = arr("weights", (4 * N, R))
        m.x_offset_ = arr("x_offset", (N,))
        m.x_scale_ = arr("x_scale", (N,))
        if np.any(m.x_scale_ <= 0):
            raise bad("field 'state.x_scale': must be > 0")
        for key in ("y_offset", "y_scale"):
            v = st.get(key)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad(f"field 'state.{key}': expected a finite number, got {v!r}")
        m.y_offset_, m.y_scale_ = float(st["y_offset"]), float(st["y_scale"])
        if m.y_scale_ <= 0:
            raise bad("field 'state.y_scale': must be > 0")
        m.guard_count_ = int(st.get("guard_count", 0))
        m.n_updates_ = int(st.get("n_updates", 0))
        m.n_samples_seen_ = int(st.get("n_samples_seen", 0))
        m.rule_history_ = np.asarray(st.get("rule_history", []), dtype=np.int64)
        m.rule_entropy_ = np.asarray(st.get("rule_entropy", []), dtype=np.float64)
        m.train_mse_ = np.zeros(0)
        m.de_history_ = np.zeros(0)
        fn = st.get("feature_names_in")
        if fn is not None:
            if not (isinstance(fn, list) and len(fn) == N and all(isinstance(v, str) for v in fn)):
                raise bad(f"field 'state.feature_names_in': expected {N} column names")
            m.feature_names_in_ = np.array(fn, dtype=object)
        return m

    @classmethod
    def load(cls, path: str | Path) -> "HNFNRegressor":
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such model file") from None
        except UnicodeDecodeError:
            raise ModelFileError(f"{path}: not a text (JSON) file") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ModelFileError(f"{path}: corrupt model file, not valid JSON ({exc.msg} at line {exc.lineno})") from None
        return cls.from_dict(d, str(path))
