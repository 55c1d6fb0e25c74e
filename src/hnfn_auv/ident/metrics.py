"""Error metrics and the prediction modes they are reported for.

Every reported RMSE names its prediction mode (the paper's §3.4; docs/identification.md):

- ``one_step``  the fed-back output is always the measurement (serial-parallel model, N_s = 1);
- ``sspm``      a measurement every N_s samples (or whenever one arrived), the model's own
                prediction in between (Semi-Serial-Parallel Model);
- ``free_run``  only the initial state is measured, the model runs on its own outputs
                (parallel model, N_s = ∞).

For the AUV the velocity channels are u, v, w in m/s and p, q, r reported in deg/s.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np

from hnfn_auv.vehicle.sensors import NU_NAMES  # the one channel table

__all__ = [
    "MODES",
    "NU_NAMES",
    "NU_UNITS",
    "rmse",
    "rmse_per_channel",
    "nu_rmse",
    "feedback_mask",
    "stuck_fraction",
    "residual_correlations",
    "excursions",
    "stuck_predictions",
    "excitation_warnings",
    "input_range_excursions",
    "coverage_block",
    "CoverageBlocks",
    "INPUT_RANGE_MARGIN",
]

MODES = ("one_step", "sspm", "free_run")
NU_UNITS = {"u": "m/s", "v": "m/s", "w": "m/s", "p": "deg/s", "q": "deg/s", "r": "deg/s"}
_RAD2DEG = 180.0 / np.pi


def rmse(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Root-mean-square error over the samples where both are finite (NaN = no measurement)."""
    y_true = np.asarray(y_true, dtype=float)
    y_pred = np.asarray(y_pred, dtype=float)
    if y_true.shape != y_pred.shape:
        raise ValueError(f"rmse: shapes differ, {y_true.shape} vs {y_pred.shape}")
    ok = np.isfinite(y_true) & np.isfinite(y_pred)
    if not ok.any():
        return float("nan")
    d = y_true[ok] - y_pred[ok]
    return float(np.sqrt(np.mean(d * d)))


def rmse_per_channel(y_true: np.ndarray, y_pred: np.ndarray, names: Sequence[str], scale: Mapping[str, float] | None = None) -> dict[str, float]:
    """RMSE of each column; ``scale[name]`` multiplies that channel first (unit conversion)."""
    y_true = np.atleast_2d(np.asarray(y_true, dtype=float).T).T
    y_pred = np.atleast_2d(np.asarray(y_pred, dtype=float).T).T
    if y_true.shape != y_pred.shape or y_true.shape[1] != len(names):
        raise ValueError(f"rmse_per_channel: shapes {y_true.shape}, {y_pred.shape} and {len(names)} names do not match")
    scale = scale or {}
    return {n: rmse(y_true[:, i] * scale.get(n, 1.0), y_pred[:, i] * scale.get(n, 1.0)) for i, n in enumerate(names)}


def nu_rmse(nu_true: np.ndarray, nu_pred: np.ndarray) -> dict[str, float]:
    """RMSE of the six body velocities: u, v, w in m/s, p, q, r in deg/s."""
    return rmse_per_channel(nu_true, nu_pred, NU_NAMES, {"p": _RAD2DEG, "q": _RAD2DEG, "r": _RAD2DEG})


def feedback_mask(measured: np.ndarray, mode: str, n_s: int | Sequence[int] = 1, n_initial: int = 1) -> np.ndarray:
    """Which samples of the measured outputs the model may feed back in ``mode``.

    ``measured`` (n, n_out) holds NaN where there is no measurement. ``one_step`` uses every
    finite sample; ``sspm`` every finite sample on the N_s grid (k % N_s == 0; one N_s per
    channel allowed); ``free_run`` only the first ``n_initial`` samples (the initial state).
    """
    measured = np.asarray(measured, dtype=float)
    if measured.ndim != 2:
        raise ValueError(f"feedback_mask: expected a 2-D array (n, n_out), got shape {measured.shape}")
    fin = np.isfinite(measured)
    n, n_out = measured.shape
    if mode == "one_step":
        return fin
    if mode == "sspm":
        ns = np.broadcast_to(np.asarray(n_s, dtype=np.int64), (n_out,))
        if np.any(ns < 1):
            raise ValueError(f"feedback_mask: N_s must be >= 1, got {list(ns)}")
        k = np.arange(n)[:, None]
        return fin & (k % ns[None, :] == 0)
    if mode == "free_run":
        m = np.zeros_like(fin)
        m[:n_initial] = fin[:n_initial]
        return m
    raise ValueError(f"prediction mode: expected one of {MODES}, got {mode!r}")


def stuck_fraction(pred: np.ndarray, truth: np.ndarray) -> float:
    """How much more of the run a prediction sits exactly at its own extreme than the truth does.

    A model whose free-run prediction hits a clip bound and stays there (a broken model) shows a
    large fraction of samples exactly equal to the prediction's maximum or minimum; a working
    model, like the true signal, touches its extremes at a few samples only. Returns the fraction
    of samples at the prediction's most visited extreme minus the same fraction of the truth
    (0 for a constant truth and prediction); > 0.2 flags the model in the report.
    """
    def at_extreme(x: np.ndarray) -> float:
        x = np.asarray(x, dtype=float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            return 0.0
        lo, hi = float(x.min()), float(x.max())
        tol = 1e-9 * max(abs(lo), abs(hi), 1e-300)
        if hi - lo <= tol:
            return 1.0
        return max(float(np.mean(np.abs(x - hi) <= tol)), float(np.mean(np.abs(x - lo) <= tol)))

    return max(0.0, at_extreme(pred) - at_extreme(truth))
# ---------------------------------------------------------------- residual analysis and diagnostics
RESIDUAL_MAX_LAG = 25
EXCITATION_RATIO = 0.1  # an input whose validation std is below 10 % of its estimation std "barely moves"
STUCK_SAMPLES = 20      # a prediction constant for this many samples while the measurement moves is "stuck"


def _centred(a: np.ndarray) -> tuple[np.ndarray, int]:
    a = np.asarray(a, dtype=float)
    ok = np.isfinite(a)
    c = np.where(ok, a - (a[ok].mean() if ok.any() else 0.0), 0.0)
    return c, int(ok.sum())


def residual_correlations(e: np.ndarray, U: np.ndarray, input_names: Sequence[str], max_lag: int = RESIDUAL_MAX_LAG) -> dict:
    """Whiteness and independence tests of a residual sequence (as users of system identification expect).

    ``autocorrelation[τ]`` = Σ_t ẽ(t) ẽ(t+τ) / Σ_t ẽ(t)², τ = 0..max_lag; ``cross_correlation[name][i]`` for
    τ = −max_lag..max_lag = Σ_t ẽ(t+τ) ũ(t) / sqrt(Σ ẽ² Σ ũ²); ẽ, ũ = the series minus its mean, missing
    residuals (NaN) counted as 0 after centring. ``bound`` = 1.96 / sqrt(N) (95 % for white residuals),
    N = the number of finite residuals; ``outside`` counts the lags beyond it (τ ≥ 1 for the auto-
    correlation).
    """
    ec, N = _centred(e)
    n = ec.size
    M = int(min(max_lag, max(n - 1, 0)))
    den = float(ec @ ec)
    bound = 1.96 / np.sqrt(N) if N else float("nan")
    if den <= 0 or N < 2:
        return {"n": N, "bound": bound, "lags": list(range(M + 1)), "autocorrelation": [float("nan")] * (M + 1),
                "cross_lags": list(range(-M, M + 1)), "cross_correlation": {u: [float("nan")] * (2 * M + 1) for u in input_names},
                "outside": {"autocorrelation": 0, **{u: 0 for u in input_names}}}
    ac = [float(ec[: n - t] @ ec[t:] / den) for t in range(M + 1)]
    cc = {}
    U = np.asarray(U, dtype=float).reshape(n, -1)
    for j, name in enumerate(input_names):
        uc, _ = _centred(U[:, j])
        du = float(uc @ uc)
        vals = []
        for t in range(-M, M + 1):
            if du <= 0:
                vals.append(float("nan"))
            elif t >= 0:
                vals.append(float(ec[t:] @ uc[: n - t] / np.sqrt(den * du)))
            else:
                vals.append(float(ec[: n + t] @ uc[-t:] / np.sqrt(den * du)))
        cc[name] = vals
    outside = {"autocorrelation": int(sum(abs(v) > bound for v in ac[1:]))}
    outside.update({u: int(sum(abs(v) > bound for v in vals if np.isfinite(v))) for u, vals in cc.items()})
    return {"n": N, "bound": float(bound), "lags": list(range(M + 1)), "autocorrelation": ac, "cross_lags": list(range(-M, M + 1)),
            "cross_correlation": cc, "outside": outside}


def excursions(t: np.ndarray, P: np.ndarray, lo: np.ndarray, hi: np.ndarray, names: Sequence[str]) -> dict:
    """Predictions outside the training range [lo, hi] of each output: count and time of the first."""
    out = {}
    for i, n in enumerate(names):
        p = P[:, i]
        bad = np.isfinite(p) & ((p < lo[i]) | (p > hi[i]))
        k = np.flatnonzero(bad)
        out[n] = {"count": int(k.size), "first_time": float(t[k[0]]) if k.size else None,
                  "training_range": [float(lo[i]), float(hi[i])]}
    return out


def stuck_predictions(t: np.ndarray, Y: np.ndarray, P: np.ndarray, names: Sequence[str], clip_lo=None, clip_hi=None,
                      min_samples: int = STUCK_SAMPLES) -> dict:
    """Flag predictions that stick: at a clip bound (``clip_lo``/``clip_hi``, count and first time) or
    constant for ``min_samples`` consecutive samples while the measurement moves."""
    out = {}
    for i, n in enumerate(names):
        p, y = P[:, i], Y[:, i]
        span = np.nanmax(np.abs(y)) if np.isfinite(y).any() else 1.0
        tol = 1e-9 * max(span, 1e-300)
        info: dict = {"clipped": 0, "first_clipped_time": None, "stuck": False, "stuck_from": None, "stuck_samples": 0}
        if clip_lo is not None and clip_hi is not None:
            at = np.isfinite(p) & ((np.abs(p - clip_lo[i]) <= tol) | (np.abs(p - clip_hi[i]) <= tol))
            k = np.flatnonzero(at)
            info["clipped"] = int(k.size)
            info["first_clipped_time"] = float(t[k[0]]) if k.size else None
        same = np.isfinite(p[1:]) & (np.abs(np.diff(p)) <= tol)
        run, best, start, best_start = 0, 0, 0, 0
        for k, s in enumerate(same):
            if s:
                if run == 0:
                    start = k
                run += 1
                if run > best:
                    best, best_start = run, start
            else:
                run = 0
        if best + 1 >= min_samples:
            seg = y[best_start:best_start + best + 1]
            moves = np.isfinite(seg).sum() > 1 and np.nanstd(seg) > 1e-6 * max(span, 1e-300)
            if moves:
                info.update(stuck=True, stuck_from=float(t[best_start]), stuck_samples=int(best + 1))
        out[n] = info
    return out


def excitation_warnings(U_est: np.ndarray, U_val: np.ndarray, names: Sequence[str], ratio: float = EXCITATION_RATIO) -> list[str]:
    """Inputs that barely move in the validation part (std < ``ratio`` × their estimation std)."""
    msgs = []
    for j, n in enumerate(names):
        s_e = float(np.nanstd(U_est[:, j]))
        s_v = float(np.nanstd(U_val[:, j]))
        if s_v <= ratio * s_e or s_v == 0.0:
            msgs.append(f"input {n!r} barely moves in the validation part (std {s_v:.3g} against {s_e:.3g} in the "
                        f"estimation part): the validation RMSE says little about its effect")
    return msgs


# a validation input counts as outside the estimation range when beyond its edge by more than this
# fraction of the range's span [choice: a sample a hair past the edge (a test sinusoid of amplitude 1
# against an APRBS that reached 0.999) is no extrapolation worth a warning]
INPUT_RANGE_MARGIN = 0.01


def _estimation_range(U_est: np.ndarray, margin: float):
    """Per input: the estimation records' range (lo, hi) and the same widened by ``margin`` × its span."""
    lo, hi = np.nanmin(U_est, axis=0), np.nanmax(U_est, axis=0)
    pad = margin * (hi - lo)
    return lo, hi, lo - pad, hi + pad


def input_range_excursions(t: np.ndarray, U_val: np.ndarray, U_est: np.ndarray, names: Sequence[str],
                           margin: float = INPUT_RANGE_MARGIN) -> tuple[dict, list[str]]:
    """Validation inputs outside the range the estimation records span, widened by ``margin`` × its
    span on either side (per input: count, time of the first, the widened range; :func:`excursions`),
    and a warning for each input that leaves it: a model fitted on the estimation records
    extrapolates there, and the validation error there measures the extrapolation (e.g. the glider
    dive: 80 % of ARX's squared w error on its validation part lies in the 42 samples of a climb
    whose thruster command exceeds every estimation sample; docs/benchmarks.md)."""
    lo, hi, lo_w, hi_w = _estimation_range(U_est, margin)
    ex = excursions(t, U_val, lo_w, hi_w, names)
    msgs = [f"input {n!r} leaves its estimation range [{lo[j]:.4g}, {hi[j]:.4g}] (by more than {100 * margin:g} % of its span) "
            f"in {ex[n]['count']} of {len(t)} validation samples, first at t = {ex[n]['first_time']:.6g}: the validation error "
            "there measures extrapolation" for j, n in enumerate(names) if ex[n]["count"]]
    return ex, msgs


def first_input_excursion(U_val: np.ndarray, U_est: np.ndarray, margin: float = INPUT_RANGE_MARGIN) -> int:
    """Index of the first validation sample with an input outside the estimation records' range
    widened by ``margin`` × its span (the test of :func:`input_range_excursions`); ``len(U_val)`` if
    none leaves it. A free run scored before this sample is scored where the estimation data speaks:
    its every input so far lies within what the model was fitted on."""
    rows = np.flatnonzero(_outside_estimation_range(U_val, U_est, margin))
    return int(rows[0]) if rows.size else len(U_val)


def _outside_estimation_range(U_val: np.ndarray, U_est: np.ndarray, margin: float) -> np.ndarray:
    """Per validation sample: whether any input lies outside the estimation records' range widened
    by ``margin`` × its span (:func:`_estimation_range`)."""
    U_val = np.asarray(U_val, dtype=float)
    _, _, lo_w, hi_w = _estimation_range(U_est, margin)
    out = (U_val < lo_w) | (U_val > hi_w)  # NaN compares False: a missing sample is not an excursion
    return out.any(axis=1)


class CoverageBlocks(NamedTuple):
    """:func:`coverage_block`'s answer: the chosen block (0-based), each block's ``[start, stop)``
    sample range and each block's count of samples outside the other blocks' input range."""

    block: int
    edges: list[tuple[int, int]]
    excursions: list[int]


def coverage_block(U: np.ndarray, n_blocks: int = 5, margin: float = INPUT_RANGE_MARGIN) -> CoverageBlocks:
    """The contiguous block of a record whose inputs lie best inside the rest's: a validation
    block in the estimation data's excitation, chosen from the inputs alone (no output is read).

    The record's rows are cut into ``n_blocks`` contiguous blocks of ``len(U) // n_blocks`` samples
    (the last takes the rest); for each block, the samples with any input outside the range of the
    other blocks' inputs widened by ``margin`` × its span (the test of :func:`first_input_excursion`)
    are counted; the block with the fewest is chosen, ties to the latest block (the usual place of a
    validation part). [choice: counted, not the first excursion's time: a free run carries the error
    of every excursion on, wherever it lies in the block]"""
    U = np.asarray(U, dtype=float)
    if U.ndim == 1:
        U = U[:, None]
    if U.ndim != 2:
        raise ValueError(f"coverage_block: U must be samples x inputs, got shape {U.shape}")
    if int(n_blocks) != n_blocks or n_blocks < 2:
        raise ValueError(f"coverage_block: n_blocks must be an integer >= 2, got {n_blocks!r}")
    n_blocks = int(n_blocks)
    size = len(U) // n_blocks
    if size < 1:
        raise ValueError(f"coverage_block: {len(U)} samples cannot be cut into {n_blocks} blocks")
    edges = [(b * size, (b + 1) * size if b < n_blocks - 1 else len(U)) for b in range(n_blocks)]
    counts = []
    for a, z in edges:
        rest = np.vstack([U[:a], U[z:]])
        counts.append(int(_outside_estimation_range(U[a:z], rest, margin).sum()))
    best = min(counts)
    return CoverageBlocks(block=max(b for b, c in enumerate(counts) if c == best), edges=edges, excursions=counts)
