"""Linear ARX baseline, fitted by least squares, simulated in the three prediction modes.

    y(k+1) = Σ_{l<na} A_l y(k−l) + Σ_{l<nb} B_l u(k−l) + c

with full coupling between outputs (MIMO). The fit is ordinary least squares with a tiny ridge
(1e-10 of the regressors' mean square) for numerical safety on rows where every regressor and
target is measured. Prediction feeds back the measurement where the mode allows it and its own
prediction otherwise (SSPM, docs/identification.md), in one njit kernel. When a measurement arrives, the
predicted part of the output history is shifted by the same correction, as the HNFN identifier
does (``hnfn_auv.ident.kernels``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numba
import numpy as np

from hnfn_auv.ident.metrics import feedback_mask

__all__ = ["ARXModel", "arx_simulate_kernel", "lstsq_scaled"]


@numba.njit(cache=True)
def arx_simulate_kernel(theta, Y, U, mask, na, nb, y_out):
    """Simulate the ARX model over a record.

    theta (na*ny + nb*nu + 1, ny); Y (n, ny) measured (NaN allowed); U (n, nu);
    mask (n, ny) bool: measurement may be fed back; y_out (n, ny) receives ŷ(k) (NaN before the
    first predicted sample). Returns the number of samples where a non-finite prediction was
    replaced by holding the fed-back value.
    """
    n, ny = Y.shape
    nu = U.shape[1]
    k0 = max(na, nb) - 1
    yt = np.empty((n, ny))  # the fed-back output ỹ
    meas = np.zeros((n, ny))  # 1.0 where ỹ is a measurement
    for j in range(ny):
        first = 0.0
        for k in range(n):
            if np.isfinite(Y[k, j]):
                first = Y[k, j]
                break
        for k in range(k0 + 1):
            yt[k, j] = Y[k, j] if np.isfinite(Y[k, j]) else first
            meas[k, j] = 1.0
    for k in range(n):
        for j in range(ny):
            y_out[k, j] = np.nan
    phi = np.empty(theta.shape[0])
    n_held = 0
    for k in range(k0, n - 1):
        p = 0
        for lag in range(na):
            for j in range(ny):
                phi[p] = yt[k - lag, j]
                p += 1
        for lag in range(nb):
            for m in range(nu):
                phi[p] = U[k - lag, m]
                p += 1
        phi[p] = 1.0
        for j in range(ny):
            s = 0.0
            for q in range(theta.shape[0]):
                s += phi[q] * theta[q, j]
            y_out[k + 1, j] = s
            if mask[k + 1, j]:
                yt[k + 1, j] = Y[k + 1, j]
                meas[k + 1, j] = 1.0
                if np.isfinite(s):
                    # shift the predicted part of the history by the correction (see ident.kernels)
                    d = Y[k + 1, j] - s
                    for lag in range(1, na):
                        if meas[k + 1 - lag, j] == 0.0:
                            yt[k + 1 - lag, j] += d
            elif np.isfinite(s):
                yt[k + 1, j] = s
            else:
                yt[k + 1, j] = yt[k, j]
                n_held += 1
    return n_held


def lstsq_scaled(Phi: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Least squares ``Phi theta ≈ T`` with columns scaled to unit RMS and a tiny ridge (1e-10 per
    row) for numerical safety: the solver of the ARX baseline and of the HNFN identifier's linear
    backbone (one implementation, so the backbone of the same orders *is* the ARX model)."""
    sc = np.sqrt(np.mean(Phi**2, axis=0))
    sc[sc == 0] = 1.0
    P = Phi / sc
    lam = 1e-10 * P.shape[0]
    A = P.T @ P + lam * np.eye(P.shape[1])
    return np.linalg.solve(A, P.T @ T) / sc[:, None]


def _regressors(Y: np.ndarray, U: np.ndarray, na: int, nb: int) -> tuple[np.ndarray, np.ndarray]:
    n = Y.shape[0]
    k0 = max(na, nb) - 1
    ks = np.arange(k0, n - 1)
    cols = [Y[ks - lag] for lag in range(na)] + [U[ks - lag] for lag in range(nb)] + [np.ones((len(ks), 1))]
    return np.hstack(cols), Y[ks + 1]


@dataclass
class ARXModel:
    """MIMO ARX model ``y(k+1) = f_lin(y(k..k−na+1), u(k..k−nb+1))``."""

    na: int = 2
    nb: int = 2
    theta_: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if int(self.na) < 1 or int(self.nb) < 1:
            raise ValueError(f"ARX orders must be >= 1, got na={self.na}, nb={self.nb}")
        self.na, self.nb = int(self.na), int(self.nb)

    def fit(self, Y, U) -> "ARXModel":
        """Least squares on one record, or on several (lists of ``Y``, ``U``): the regressors of
        each record are built inside it, never across a boundary between records."""
        Ys, Us = _records(Y, U)
        rows = [_regressors(y, u, self.na, self.nb) for y, u in zip(Ys, Us)]
        Phi = np.vstack([r[0] for r in rows])
        T = np.vstack([r[1] for r in rows])
        Y, U = Ys[0], Us[0]
        ok = np.all(np.isfinite(Phi), axis=1) & np.all(np.isfinite(T), axis=1)
        if ok.sum() < Phi.shape[1] + 1:
            raise ValueError(f"ARX fit: only {int(ok.sum())} complete samples for {Phi.shape[1]} parameters")
        self.theta_ = lstsq_scaled(Phi[ok], T[ok])
        self.n_outputs_ = Y.shape[1]
        self.n_inputs_ = U.shape[1]
        return self

    def simulate(self, Y: np.ndarray, U: np.ndarray, mode: str = "free_run", n_s: int | Sequence[int] = 1,
                 n_initial: int | None = None) -> np.ndarray:
        """Predictions ŷ(k) (n, ny) in ``mode`` (NaN where not predicted: the first samples). In free
        run the first max(na, nb) samples are measured, or ``n_initial`` if more (a common start
        for models of different orders)."""
        if self.theta_ is None:
            raise RuntimeError("ARXModel: call fit() first")
        Y, U = _as2d(Y, "Y"), _as2d(U, "U")
        if Y.shape[1] != self.n_outputs_ or U.shape[1] != self.n_inputs_:
            raise ValueError(f"ARX simulate: expected {self.n_outputs_} outputs and {self.n_inputs_} inputs, got {Y.shape[1]} and {U.shape[1]}")
        mask = feedback_mask(Y, mode, n_s, n_initial=max(self.na, self.nb, int(n_initial or 0)))
        out = np.empty_like(Y)
        arx_simulate_kernel(self.theta_, Y, np.ascontiguousarray(U), mask, self.na, self.nb, out)
        return out

    @classmethod
    def select(cls, Y1, U1, Y2, U2, orders: Sequence[tuple[int, int]] = ((1, 1), (2, 2), (3, 3), (4, 4)), mode: str = "free_run") -> "ARXModel":
        """Fit each order on set 1, keep the one with the lowest normalised RMSE on set 2 in ``mode``."""
        best, best_err = None, np.inf
        Y2s, U2s = _records(Y2, U2)
        sd = np.nanstd(np.vstack(Y2s), axis=0)
        sd[~(sd > 0)] = 1.0
        for na, nb in orders:
            m = cls(na, nb).fit(Y1, U1)
            d = np.vstack([(m.simulate(y, u, mode) - y) / sd for y, u in zip(Y2s, U2s)])
            ok = np.isfinite(d)
            err = np.sqrt(np.mean(d[ok] ** 2)) if ok.any() else np.inf
            if err < best_err:
                best, best_err = m, err
        if best is None:
            raise ValueError("ARX select: no order gave a finite prediction")
        return best

    def to_dict(self) -> dict:
        return {"kind": "arx", "na": self.na, "nb": self.nb, "theta": None if self.theta_ is None else self.theta_.tolist()}


def _records(Y, U) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """One record or a list of records as two lists of 2-D arrays (checked)."""
    if isinstance(Y, (list, tuple)):
        if not isinstance(U, (list, tuple)) or len(U) != len(Y) or not Y:
            raise ValueError("ARX: give Y and U as two lists of the same (non-zero) length, one entry per record")
        Ys, Us = [_as2d(y, "Y") for y in Y], [_as2d(u, "U") for u in U]
    else:
        Ys, Us = [_as2d(Y, "Y")], [_as2d(U, "U")]
    for i, (y, u) in enumerate(zip(Ys, Us)):
        if y.shape[0] != u.shape[0]:
            raise ValueError(f"ARX: record {i}: Y has {y.shape[0]} samples, U has {u.shape[0]}")
    return Ys, Us


def _as2d(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a 1-D or 2-D array, got shape {a.shape}")
    return np.ascontiguousarray(a)
