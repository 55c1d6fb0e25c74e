"""The coupled multi-sub-model HNFN identifier (the paper's §3.3, Fig. 6).

One MISO :class:`~hnfn_auv.hnfn.HNFNRegressor` per predicted output. Regressors are named:

- an input name (``"X"``): the input at step k; ``"X@1"`` the input at k−1;
- an output name (``"u"``): the SSPM-fed output ũ(k) (measured when available, else predicted by
  its own sub-model); ``"u@1"`` at k−1;
- an auxiliary state (``"theta"``) declared in ``aux`` as the integral of an output
  (θ̃(k+1) = θ̃(k) + dt q̃(k) unless θ is measured) [choice; the extended pitch set]; with
  ``kinematics="euler"`` the roll and pitch angles are propagated instead by the Euler-angle
  kinematics from the model's own p̃, q̃, r̃ (``kernels.propagate_euler``);
- a bounded function of aux states: ``"sin(theta)"``, ``"cos(phi)"``, ``"sin(phi)cos(theta)"``,
  ``"cos(phi)cos(theta)"`` (the restoring terms of Fossen's g(η)), at lag 0.

Training (``fit``): every sub-model is trained series-parallel (one-step, regressors from the
measurements) by the HNFN's own three-stage procedure: entropy structure + BP on data set 1, DE
on data set 2. Prediction (``predict``) runs all sub-models together in one compiled loop in the
chosen mode (``one_step``, ``sspm`` with N_s, ``free_run``), each feeding the others. On-line
adaptation (``run_online`` / :class:`OnlineIdentifier`) takes one guarded BP step per sub-model
whenever its output is measured.
"""

from __future__ import annotations

import copy
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from hnfn_auv.ident import kernels as K
from hnfn_auv.ident.metrics import MODES, feedback_mask
from hnfn_auv.io import check_json_document, json_document

__all__ = ["SubModelSpec", "CoupledIdentifier", "OnlineIdentifier", "FORMAT_VERSION", "select_lags", "lagged_regressors",
           "LAG_RANGE", "physics_terms"]

# version 1 files without 'linear' / 'backbone' fields load as the HNFN-only family; version 2 adds
# the sub-models' 'premises' (written only by models that have them); version 3 the aux states'
# 'kinematics' (written only by models that propagate them by the Euler kinematics); version 4
# 'u_hold' (written only by models whose inputs are held at their training range: a reader that
# ignored it would extrapolate those inputs linearly, a silently different model); models whose residual
# is continued beyond its range ('x_extrap') are written as version 4 too, for the same reason (a reader
# from before the continuation would clip the residual)
FORMAT_VERSION = 4
KINEMATICS = (None, "euler")
_AUX_FUNC = re.compile(r"^(sin|cos)\((\w+)\)(?:cos\((\w+)\))?$")


def _backbone_only(name: str) -> bool:
    """Product terms and functions of aux states: they enter the linear backbone only."""
    return "*" in name or bool(_AUX_FUNC.match(name))


@dataclass
class SubModelSpec:
    """One sub-model: the output it predicts, its regressors and its on-line learning rates."""

    output: str
    regressors: tuple[str, ...]
    increment: bool = True
    eta_w: float = 0.009
    eta_c: float = 0.1
    eta_s: float = 0.0
    # the regressors the residual HNFN reads (its fuzzy premises and consequent inputs); None =
    # every regressor but the product terms. The others enter the linear backbone only. They are
    # moved to the front of ``regressors`` (the kernels' HNFN reads the first ones).
    premises: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        self.regressors = tuple(self.regressors)
        if not self.regressors:
            raise ValueError(f"sub-model {self.output!r}: needs at least one regressor")
        if len(set(self.regressors)) != len(self.regressors):
            raise ValueError(f"sub-model {self.output!r}: a regressor is listed twice in {self.regressors}")
        if self.premises is not None:
            self.premises = tuple(self.premises)
            bad = [p for p in self.premises if p not in self.regressors or _backbone_only(p)]
            if bad or not self.premises or len(set(self.premises)) != len(self.premises):
                raise ValueError(f"sub-model {self.output!r}: premises {self.premises} must be distinct, non-empty, among "
                                 f"its regressors and not product terms or aux functions (unknown or products: {bad})")
            rest = [r for r in self.regressors if r not in self.premises]
            self.regressors = (self.premises + tuple(r for r in rest if not _backbone_only(r))
                               + tuple(r for r in rest if _backbone_only(r)))
        for name in ("eta_w", "eta_c", "eta_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"sub-model {self.output!r}: {name} must be >= 0, got {getattr(self, name)}")


def aux_function(A: np.ndarray, idx: int, code: int) -> np.ndarray:
    """The regressor (KIND_AUX_FUNCTION, idx, code) of aux samples ``A`` (n, n_aux): the function
    of ``kernels.sub_regressors`` (the same formulas, vectorised)."""
    a = A[:, idx]
    if code == K.AUX_SIN:
        return np.sin(a)
    if code == K.AUX_COS:
        return np.cos(a)
    if code >= K.AUX_COS_COS:
        return np.cos(a) * np.cos(A[:, code - K.AUX_COS_COS])
    return np.sin(a) * np.cos(A[:, code - K.AUX_SIN_COS])


def _parse_regressor(name: str) -> tuple[str, int]:
    if "@" in name:
        base, lag = name.split("@", 1)
        try:
            lag_i = int(lag)
        except ValueError:
            raise ValueError(f"regressor {name!r}: lag after '@' must be an integer") from None
        if lag_i < 0:
            raise ValueError(f"regressor {name!r}: lag must be >= 0")
        return base, lag_i
    return name, 0


class CoupledIdentifier:
    """Several MISO HNFN sub-models predicting ``outputs`` (k+1) from ``inputs`` and each other.

    Parameters
    ----------
    input_names, output_names : names of the exogenous inputs and of the predicted outputs.
    submodels : one :class:`SubModelSpec` per output (any order; each output exactly once).
    dt : sample time (s), used by auxiliary integrals.
    aux : ``{aux name: output it integrates}``; values are angles/positions measured by the
        sensors and propagated by the model between measurements.
    hnfn : keyword arguments for every :class:`~hnfn_auv.hnfn.HNFNRegressor` (per-output
        overrides in ``hnfn_per_output``).
    """

    def __init__(self, input_names: Sequence[str], output_names: Sequence[str], submodels: Sequence[SubModelSpec], dt: float,
                 aux: Mapping[str, str] | None = None, hnfn: Mapping | None = None, hnfn_per_output: Mapping[str, Mapping] | None = None,
                 guarded: bool = True, margin: float = 0.5, pairs_only: bool = True, x_clip: float = 1.5, hnfn_candidates: Sequence[Mapping] | None = None,
                 backbone: bool = False, y_clip: float | None = None, x_extrap: bool = False, kinematics: str | None = None,
                 u_hold: bool = False):
        self.input_names = tuple(input_names)
        self.output_names = tuple(output_names)
        self.aux = dict(aux or {})
        self.dt = float(dt)
        self.hnfn = dict(hnfn or {})
        self.hnfn_per_output = {k: dict(v) for k, v in (hnfn_per_output or {}).items()}
        self.guarded = bool(guarded)
        self.margin = float(margin)
        self.x_clip = float(x_clip)
        # beyond the clip range the residual HNFN is flat (False) or continued to first order
        # (True: its tangent plane at the edge, ``kernels.edge_distance``)
        self.x_extrap = bool(x_extrap)
        # beyond its training range an input (among the HNFN's regressors) continues linearly in the
        # backbone (False, ARX's extrapolation) or is held at the edge (True: the whole model flat in it)
        self.u_hold = bool(u_hold)
        self.pairs_only = bool(pairs_only)
        self.hnfn_candidates = [dict(c) for c in (hnfn_candidates or [])]
        self.backbone = bool(backbone)
        self.y_clip = float(self.x_clip if y_clip is None else y_clip)
        names = list(self.input_names) + list(self.output_names) + list(self.aux)
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"identifier: names used twice among inputs, outputs and aux: {dup}")
        for a, src in self.aux.items():
            if src not in self.output_names:
                raise ValueError(f"identifier: aux {a!r} integrates {src!r}, which is not an output ({self.output_names})")
        if kinematics not in KINEMATICS:
            raise ValueError(f"identifier: kinematics must be one of {KINEMATICS}, got {kinematics!r}")
        self.kinematics = kinematics
        if kinematics == "euler":
            srcs = list(self.aux.values())
            if sorted(srcs) != ["p", "q"] or "r" not in self.output_names:
                raise ValueError("identifier: kinematics='euler' needs two aux states (roll and pitch) integrating the "
                                 f"outputs 'p' and 'q', and an output 'r'; got aux {self.aux}, outputs {self.output_names}")
        by_out = {s.output: s for s in submodels}
        if len(by_out) != len(submodels):
            raise ValueError("identifier: an output has more than one sub-model")
        if set(by_out) != set(self.output_names):
            raise ValueError(f"identifier: sub-models cover {sorted(by_out)}, outputs are {list(self.output_names)}")
        self.submodels = [by_out[o] for o in self.output_names]
        self._regs: list[list[tuple[int, int, int]]] = []
        for sm in self.submodels:
            table = []
            for r in sm.regressors:
                if "*" in r:
                    table.append(self._product(sm.output, r))
                    continue
                fm = _AUX_FUNC.match(r)
                if fm:
                    table.append(self._aux_function(sm.output, r, fm))
                    continue
                base, lag = _parse_regressor(r)
                if base in self.input_names:
                    table.append((K.KIND_INPUT, self.input_names.index(base), lag))
                elif base in self.output_names:
                    table.append((K.KIND_OUTPUT, self.output_names.index(base), lag))
                elif base in self.aux:
                    if lag:
                        raise ValueError(f"sub-model {sm.output!r}: auxiliary regressor {r!r} cannot have a lag")
                    table.append((K.KIND_AUX, list(self.aux).index(base), 0))
                else:
                    raise ValueError(f"sub-model {sm.output!r}: regressor {base!r} is not an input {self.input_names}, "
                                     f"an output {self.output_names} or an aux state {tuple(self.aux)}")
            self._regs.append(table)
        for sm, t in zip(self.submodels, self._regs):
            kinds = [k >= K.KIND_PRODUCT for k, _, _ in t]
            if any(kinds) and kinds != sorted(kinds):
                raise ValueError(f"sub-model {sm.output!r}: product regressors and aux functions must come after all others "
                                 f"in {sm.regressors}")
            if any(kinds) and not backbone:
                raise ValueError(f"sub-model {sm.output!r}: product regressors and aux functions need the backbone family "
                                 "(backbone=True)")
        # the HNFN of sub-model j reads its first n_hnfn_[j] regressors (its premises); the others
        # (products, regressors outside the premises) enter the backbone only
        self.n_hnfn_ = [len(sm.premises) if sm.premises is not None else sum(k < K.KIND_PRODUCT for k, _, _ in t)
                        for sm, t in zip(self.submodels, self._regs)]
        if not backbone and any(sm.premises is not None for sm in self.submodels):
            raise ValueError("identifier: premises (regressors the HNFN does not read) need the backbone family (backbone=True)")
        self.prod_range_: list[np.ndarray] = [np.zeros((sum(k >= K.KIND_PRODUCT for k, _, _ in t), 2)) for t in self._regs]
        # products keep their second factor in the lag slot, aux states their function; they are at lag 0
        self.max_lag = max((l for t in self._regs for k, _, l in t if k < K.KIND_PRODUCT), default=0)
        if kinematics == "euler":  # the kinematics read ỹ(k−1): the history holds at least two samples
            self.max_lag = max(self.max_lag, 1)
        self.models_: list | None = None
        self.lin_: list[np.ndarray] | None = None  # per sub-model [lin0, coef of each regressor] (raw units)
        self.guard_count_ = 0

    def _aux_function(self, output: str, name: str, fm) -> tuple[int, int, int]:
        """``"sin(a)"``, ``"cos(a)"``, ``"sin(a)cos(b)"``, ``"cos(a)cos(b)"`` of aux states a, b at
        lag 0, as (KIND_AUX_FUNCTION, index of a, function code); like a product term it enters the
        backbone only (within its training range) and comes after the other regressors."""
        fn, a, b = fm.group(1), fm.group(2), fm.group(3)
        names = list(self.aux)
        bad = [x for x in (a, b) if x is not None and x not in names]
        if bad:
            raise ValueError(f"sub-model {output!r}: regressor {name!r}: {bad[0]!r} is not an aux state {tuple(names)}")
        if b is None:
            return (K.KIND_AUX_FUNCTION, names.index(a), K.AUX_SIN if fn == "sin" else K.AUX_COS)
        return (K.KIND_AUX_FUNCTION, names.index(a), (K.AUX_SIN_COS if fn == "sin" else K.AUX_COS_COS) + names.index(b))

    def _product(self, output: str, name: str) -> tuple[int, int, int]:
        """``"a*b"`` (a(k) b(k)) or ``"|a|*b"`` (|a(k)| b(k)) at lag 0, as (kind, index of a, index
        of b): a product of two fed-back outputs (:func:`physics_terms`), of two inputs, or
        ``"y*u"`` of an output and an input (``frols.product_pool``); ``"a*b*c"`` of three outputs
        (degree 3, ``"y*y*y"`` the cube) as (KIND_TRIPLE, index of a, index of b · n_outputs + index of c)."""
        ys = self.output_names
        if name.count("*") == 2:
            f = name.split("*")
            if all(x in ys for x in f):
                return (K.KIND_TRIPLE, ys.index(f[0]), ys.index(f[1]) * len(ys) + ys.index(f[2]))
            raise ValueError(f"sub-model {output!r}: product regressor {name!r}: a degree-3 term 'a*b*c' must have three "
                             f"outputs {ys} as factors (all at lag 0)")
        left, right = name.split("*", 1)
        absolute = len(left) > 2 and left[0] == "|" and left[-1] == "|"
        a = left[1:-1] if absolute else left
        ys, us = self.output_names, self.input_names
        if a in ys and right in ys:
            return (K.KIND_ABS_PRODUCT if absolute else K.KIND_PRODUCT, ys.index(a), ys.index(right))
        if a in us and right in us:
            return (K.KIND_ABS_UU_PRODUCT if absolute else K.KIND_UU_PRODUCT, us.index(a), us.index(right))
        if a in ys and right in us and not absolute:
            return (K.KIND_YU_PRODUCT, ys.index(a), us.index(right))
        bad = [f for f in (a, right) if f not in ys + us]
        what = f"{bad[0]!r} is not an output {ys} or an input {us}" if bad else "the factors do not fit"
        raise ValueError(f"sub-model {output!r}: product regressor {name!r}: {what}; expected 'a*b' or '|a|*b' of two "
                         f"outputs or of two inputs, or 'y*u' of an output and an input (all at lag 0)")

    # ------------------------------------------------------------------ data preparation
    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @property
    def n_outputs(self) -> int:
        return len(self.output_names)

    @property
    def n_aux(self) -> int:
        return len(self.aux)

    def _check(self, U, Y, A):
        U = np.ascontiguousarray(np.asarray(U, dtype=float))
        Y = np.ascontiguousarray(np.asarray(Y, dtype=float))
        if U.ndim != 2 or U.shape[1] != self.n_inputs:
            raise ValueError(f"identifier: U must be (n, {self.n_inputs}) for inputs {self.input_names}, got {U.shape}")
        if Y.ndim != 2 or Y.shape != (U.shape[0], self.n_outputs):
            raise ValueError(f"identifier: Y must be ({U.shape[0]}, {self.n_outputs}) for outputs {self.output_names}, got {Y.shape}")
        if self.n_aux:
            if A is None:
                raise ValueError(f"identifier: aux states {tuple(self.aux)} need their measurements A (n, {self.n_aux})")
            A = np.ascontiguousarray(np.asarray(A, dtype=float))
            if A.shape != (U.shape[0], self.n_aux):
                raise ValueError(f"identifier: A must be ({U.shape[0]}, {self.n_aux}), got {A.shape}")
        else:
            A = np.zeros((U.shape[0], 0))
        if not np.all(np.isfinite(U)):
            raise ValueError("identifier: the inputs U contain NaN or infinite values (inputs must be known at every sample)")
        return U, Y, A

    def regression_data(self, j: int, U, Y, A, Y_reg=None) -> tuple[np.ndarray, np.ndarray]:
        """Series-parallel training pairs of sub-model ``j``: regressors from measurements at k,
        target at k+1 (an increment if the sub-model predicts increments); rows with a missing
        value are dropped. ``Y_reg`` (default ``Y``): the outputs the regressors (and the base of
        an increment) are taken from, e.g. the fed-back values of a simulation."""
        Yr = Y if Y_reg is None else Y_reg
        n = U.shape[0]
        L = self.max_lag
        ks = np.arange(L, n - 1)
        cols = []
        for kind, idx, lag in self._regs[j]:
            if kind == K.KIND_PRODUCT:
                cols.append(Yr[ks, idx] * Yr[ks, lag])
                continue
            if kind == K.KIND_ABS_PRODUCT:
                cols.append(np.abs(Yr[ks, idx]) * Yr[ks, lag])
                continue
            if kind == K.KIND_TRIPLE:
                ny = self.n_outputs
                cols.append(Yr[ks, idx] * Yr[ks, lag // ny] * Yr[ks, lag % ny])
                continue
            if kind in (K.KIND_UU_PRODUCT, K.KIND_ABS_UU_PRODUCT, K.KIND_YU_PRODUCT):
                first = Yr[ks, idx] if kind == K.KIND_YU_PRODUCT else U[ks, idx]
                cols.append((np.abs(first) if kind == K.KIND_ABS_UU_PRODUCT else first) * U[ks, lag])
                continue
            if kind == K.KIND_AUX_FUNCTION:
                cols.append(aux_function(A[ks], idx, lag))
                continue
            src = U if kind == K.KIND_INPUT else Yr if kind == K.KIND_OUTPUT else A
            cols.append(src[ks - lag, idx])
        X = np.column_stack(cols) if cols else np.zeros((ks.size, 0))
        o = self.output_names.index(self.submodels[j].output)
        y = Y[ks + 1, o] - (Yr[ks, o] if self.submodels[j].increment else 0.0)
        ok = np.all(np.isfinite(X), axis=1) & np.isfinite(y)
        return X[ok], y[ok]

    def _records(self, U, Y, A) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """One record or lists of records (multi-experiment) as a list of checked (U, Y, A)."""
        if isinstance(U, (list, tuple)):
            As = A if isinstance(A, (list, tuple)) else [A] * len(U)
            if not isinstance(Y, (list, tuple)) or len(Y) != len(U) or len(As) != len(U) or not U:
                raise ValueError("identifier: give U, Y (and A) as lists of the same non-zero length, one entry per record")
            return [self._check(u, y, a) for u, y, a in zip(U, Y, As)]
        return [self._check(U, Y, A)]

    def _pairs(self, j: int, recs, Y_regs=None) -> tuple[np.ndarray, np.ndarray]:
        """Training pairs of sub-model ``j`` from every record, each built inside its record."""
        rows = [self.regression_data(j, U, Y, A, None if Y_regs is None else Y_regs[i]) for i, (U, Y, A) in enumerate(recs)]
        return np.vstack([r[0] for r in rows]), np.concatenate([r[1] for r in rows])

    def holdout_errors(self, U, Y, A=None, mode: str = "free_run", n_s=1, scale=None, n_initial: int | None = None) -> np.ndarray:
        """Normalised RMSE per output (RMSE / std of the measured output, or / ``scale``) over one
        record or a list of records in ``mode``; +inf where the prediction is not finite. The
        selection score.

        It scores every prediction from sample 1, also the first ``max_lag`` ones, made from an
        incomplete history (the outputs held at their first value, the inputs at 0), which the
        ARX reference (``ARXModel.simulate``, NaN there) does not have. Scoring from sample
        ``max_lag + 1`` instead was measured on 2026-12-16: it is the fairer comparison, but on
        the glider dive with the single hold-out of the AUV identifier it let residual HNFNs
        through that lost to ARX by 3.1x (w) and 12.4x (pitch) in the validation free run
        (docs/benchmarks.md, "Identification, third session"). The blocked cross-validation of
        the log identifier scores with ``n_initial`` (below) and guards against such candidates
        by its every-fold admissibility ("Identification, fourth session").

        ``n_initial`` (the blocked cross-validation's common start): in free run the first
        ``n_initial`` samples of every record are measured and fed back (at least the model's
        own ``max_lag + 1``) and only the predictions from sample ``n_initial`` on are scored, so
        models of different lags are scored on the same samples from the same information."""
        recs = U if isinstance(U, list) and U and isinstance(U[0], tuple) else self._records(U, Y, A)
        Ps = [self.predict(u, y, a, mode, n_s, n_initial=n_initial) for u, y, a in recs]
        return self.prediction_errors(recs, Ps, scale, n_initial)

    def prediction_errors(self, recs, Ps, scale=None, n_initial: int | None = None) -> np.ndarray:
        """:meth:`holdout_errors` of the predictions ``Ps`` (one per record of ``recs``, e.g. made
        by :meth:`predict` with that ``n_initial``)."""
        D, Ys = [], []
        k0 = int(n_initial) if n_initial else 0
        for (u, y, a), P in zip(recs, Ps):
            D.append(P[k0:] - y[k0:])
            Ys.append(y[k0:])
        Yall = np.vstack(Ys)
        sd = np.nanstd(Yall, axis=0) if scale is None else np.array(scale, dtype=float)
        sd[~(sd > 0)] = 1.0
        Dn = np.vstack(D) / sd
        out = np.empty(self.n_outputs)
        for i in range(self.n_outputs):
            meas = np.isfinite(Yall[:, i])
            d = Dn[meas, i]
            d_ok = d[np.isfinite(d)]
            # a prediction that is missing where a measurement exists (diverged) counts as +inf
            out[i] = np.inf if d_ok.size < max(1, int(0.9 * d.size)) else float(np.sqrt(np.mean(d_ok ** 2)))
        return out

    # ------------------------------------------------------------------ training
    def fit(self, U1, Y1, A1=None, U2=None, Y2=None, A2=None, progress=None) -> "CoupledIdentifier":
        """Fit on data set 1, select (and, for the HNFN-only family, run DE) on data set 2.

        Each of ``U1, Y1, A1, U2, Y2, A2`` may be one record or a list of records (several
        experiments); regressors are built inside each record, never across a boundary, and every
        record keeps its own initial conditions. The validation set is never seen.

        With ``backbone`` (the default of the AUV and log identifiers) see :meth:`_fit_backbone`.
        Without it (the paper's HNFN alone): with ``hnfn_candidates`` and a set 2, each sub-model
        first tries every candidate setting (merged over ``hnfn``) by structure + BP on set 1 and
        keeps the one with the lowest one-step RMSE on set 2. DE then searches the antecedents
        (c, σ) with the fitness = RMSE on set 2 while the consequents of each candidate are solved
        by least squares on set 1 (a hold-out search [choice]: solving them on set 2 itself
        over-fits a short set 2). The HNFN keeps the BP solution when DE finds nothing better.
        ``hnfn={"de": None}`` skips DE.
        """
        from hnfn_auv.hnfn import HNFNRegressor

        recs1 = self._records(U1, Y1, A1)
        recs2 = self._records(U2, Y2, A2) if U2 is not None else None
        if self.backbone:
            return self._fit_backbone(recs1, recs2, progress)
        models = []
        self.selected_ = {}
        for j, sm in enumerate(self.submodels):
            X, y = self._pairs(j, recs1)
            if X.shape[0] < 10:
                raise ValueError(f"sub-model {sm.output!r}: only {X.shape[0]} complete training samples")
            kw = {**self.hnfn, **self.hnfn_per_output.get(sm.output, {})}
            if recs2 is not None:
                X2, y2 = self._pairs(j, recs2)
                if X2.shape[0] < 10:
                    raise ValueError(f"sub-model {sm.output!r}: only {X2.shape[0]} complete samples in data set 2")
                if self.hnfn_candidates:
                    best, best_err = None, np.inf
                    for i, cand in enumerate(self.hnfn_candidates):
                        trial = HNFNRegressor(**{**kw, **cand}).fit(X, y)
                        err = float(np.sqrt(np.mean((trial.predict(X2) - y2) ** 2)))
                        if err < best_err:
                            best, best_err = i, err
                    kw = {**kw, **self.hnfn_candidates[best]}
                    self.selected_[sm.output] = best
                m = HNFNRegressor(**kw).fit(X, y)
                if kw.get("de", "unset") is not None:
                    m.run_de(_HoldoutEvaluator(m, X, y, X2, y2))
            else:
                m = HNFNRegressor(**kw).fit(X, y)
            models.append(m)
            if progress is not None:
                progress(sm.output)
        self.models_ = models
        self.lin_ = [np.zeros(len(sm.regressors) + 1) for sm in self.submodels]
        self._pack()
        return self

    # ------------------------------------------------------------------ linear backbone + HNFN residual
    def _fit_backbone(self, recs1, recs2, progress) -> "CoupledIdentifier":
        """The model family that contains the linear model (issue: "beat the linear baseline").

        1. **Backbone**: every sub-model's regressors enter a linear model fitted by least squares
           on data set 1 (``arx.lstsq_scaled``, the ARX solver). With the ARX regressors (all
           outputs and inputs at lags 0..n−1) the backbone *is* ARX(n, n). Product regressors
           (``physics_terms``, opt-in; they come last) are left out of it (coefficients 0) and form
           the alternative backbones: linear + products at each ridge of ``PRODUCT_RIDGES``.
        2. **Backbone choice** on data set 2 only, in free run (``SELECTION_MODE``): sub-model by
           sub-model, an alternative backbone is kept if it lowers the pooled normalised free-run
           RMSE on set 2 and no output's normalised error exceeds the ARX reference's (or, without
           one, the pure backbone's) by more than ``SELECTION_TOLERANCE`` (1 %) (``_admissible_step``).
           Then each HNFN candidate (``hnfn_candidates`` merged over ``hnfn``, DE off) is fitted by
           structure + least squares (+ BP) to the residual of the chosen backbone on set 1, three
           times (``RESIDUAL_FEEDS``): on the one-step regressors, on the regressors the backbone
           feeds itself in SSPM windows of ``RESIDUAL_WINDOW`` samples and on its free-run
           (output-error, NOE) regressors; the HNFN reads every regressor but the products. The
           zero HNFN (pure backbone) is candidate −1.
        3. **Selection** of the residual on set 2 by the rule of step 2, sub-model by sub-model.
           Without aux states and products, the pure backbone and the candidates fitted on the
           one-step regressors (best as fitted first, within ``SELECTION_BUDGET``) also compete
           after Levenberg–Marquardt on the simulation error of windows of ``SELECTION_WINDOWS``
           samples on set 1 (:mod:`hnfn_auv.ident.simerror`; gradients through the recursion).
        4. **Simulation-error training** (``SIM_WINDOWS``): the backbone and the consequents of
           the chosen residual HNFNs are re-solved jointly by least squares from the regressors
           fed back in SSPM runs on set 1 (windows of 10, then 40 samples, then free run, two
           iterations each: pseudo-linear regression for the output error). Each iterate is kept
           only if it lowers the set-2 free-run score within the per-output bound, so the model
           never ends worse on set 2 than the one-step fit it started from.
        5. **Gradient training** (:meth:`train_gradient`, ``GRADIENT_WINDOWS``; by
           :func:`select_lags` on the chosen structure only): Levenberg–Marquardt on windows of 40
           samples and on the free run of set 1, every stage kept under the rule of step 4 and
           the stability guard.
        Without a set 2, steps 2–5 are skipped and the linear backbone is returned.
        """

        say = progress or (lambda msg: None)
        n_sub = len(self.submodels)
        self.lin_, pairs, backbones = [], [], []
        for j, sm in enumerate(self.submodels):
            X, y = self._pairs(j, recs1)
            if X.shape[0] < X.shape[1] + 10:
                raise ValueError(f"sub-model {sm.output!r}: only {X.shape[0]} complete training samples for "
                                 f"{X.shape[1]} regressors")
            prod = self._product_mask(j)
            # option 0: the linear backbone (product coefficients 0; with the ARX regressors it is ARX);
            # then the backbone with the product terms at each ridge of PRODUCT_RIDGES
            opts = [_backbone_lsq(X, y, prod, None)] + ([_backbone_lsq(X, y, prod, lam) for lam in PRODUCT_RIDGES] if prod.any() else [])
            backbones.append(opts)
            self.lin_.append(opts[0])
            pairs.append((X, y))
            self.prod_range_[j] = _range_of(X[:, prod])
        self.models_ = [_zero_hnfn(X[:, :n], {**self.hnfn}) for (X, _), n in zip(pairs, self.n_hnfn_)]
        self._pack()
        self.product_ridge_ = [None] * n_sub
        self.candidate_labels_ = ["none"] + [f"{i}:{how}" for i in range(len(self.hnfn_candidates))
                                             for how in RESIDUAL_FEEDS]
        choice = [0] * n_sub
        self.selected_ = {}
        self.selection_ = {"mode": SELECTION_MODE, "tolerance": SELECTION_TOLERANCE}
        if recs2 is None:
            return self
        err = self.holdout_errors(recs2, None, None, SELECTION_MODE)
        score = _pooled(err)
        self.selection_["set2_nrmse_backbone"] = dict(zip(self.output_names, err.tolist()))
        # the per-output bound a change must respect: the ARX reference if select_lags gave one
        ref = getattr(self, "reference_errors_", None)
        ref = err if ref is None else np.maximum(np.asarray(ref, dtype=float), 0.0)

        # 2a. the backbone of each sub-model: linear, or with the product terms (one ridge); a
        # greedy step keeps the last option that passes the rule
        for j, sm in enumerate(self.submodels):
            keep = 0
            for i in range(1, len(backbones[j])):
                self.lin_[j] = backbones[j][i]
                self._pack()
                e = self.holdout_errors(recs2, None, None, SELECTION_MODE)
                if _admissible_step(e, score, err, ref):
                    keep, score, err = i, _pooled(e), e
            self.lin_[j] = backbones[j][keep]
            self._pack()
            self.product_ridge_[j] = PRODUCT_RIDGES[keep - 1] if keep else None
            self.selection_.setdefault("backbone", {})[sm.output] = (
                f"linear + products (ridge {PRODUCT_RIDGES[keep - 1]:g})" if keep else "linear")
        self.selection_["set2_nrmse_after_backbone"] = dict(zip(self.output_names, err.tolist()))

        # 2b. residual candidates on the chosen backbone, fitted on three feeds
        options = self.residual_options(recs1, pairs, say)

        # 3. selection of the residual, sub-model by sub-model
        from hnfn_auv.ident.simerror import supports

        trainable = supports(self) and bool(SELECTION_WINDOWS)
        err_best = err
        for j, sm in enumerate(self.submodels):
            base_lin = self.lin_[j].copy()
            best = None

            def consider(i, how, h, lin):
                nonlocal best, score, err_best
                self.models_[j] = h
                self.lin_[j] = lin.copy()
                self._pack()
                e = self.holdout_errors(recs2, None, None, SELECTION_MODE)
                sc = _pooled(e)
                if _admissible_step(e, score, err_best, ref):
                    best, score, err_best = (i, how, h, lin.copy()), sc, e
                return sc

            as_fitted = {i: consider(i, "", options[j][i], base_lin) for i in range(1, len(options[j]))}
            if trainable:
                # the pure backbone and the candidates fitted on measured regressors (best set-2
                # score as fitted first) also compete after a short simulation-error training of
                # this sub-model (windows on set 1), within a fixed budget of simulated steps
                from hnfn_auv.ident.simerror import train_simulation_error

                n_rows = sum(max(u.shape[0] - self.max_lag - 1, 0) for u, _, _ in recs1)
                cost = min(n_rows, SELECTION_ROWS) * n_sub * len(SELECTION_WINDOWS)
                n_train = max(1, int(SELECTION_BUDGET / n_sub // max(cost, 1)))
                ranked = sorted((i for i in as_fitted if (i - 1) % len(RESIDUAL_FEEDS) == 0), key=lambda i: as_fitted[i])
                for i in ([0] + ranked)[:n_train]:
                    self.models_[j] = copy.deepcopy(options[j][i])
                    self.lin_[j] = base_lin.copy()
                    self._pack()
                    for w in SELECTION_WINDOWS:
                        train_simulation_error(self, recs1, w, SELECTION_LM_ITERATIONS, subs=[j], max_rows=SELECTION_ROWS)
                    consider(i, " +simulation-error", self.models_[j], self.lin_[j])
            if best is None:
                self.models_[j] = options[j][0]
                self.lin_[j] = base_lin
                label = "none"
            else:
                choice[j] = best[0]
                self.models_[j] = best[2]
                self.lin_[j] = best[3]
                err = err_best
                label = self.candidate_labels_[best[0]] + best[1]
            self._pack()
            # −1 = no residual HNFN (pure backbone); else the index into hnfn_candidates
            self.selected_[sm.output] = (choice[j] - 1) // len(RESIDUAL_FEEDS) if choice[j] else -1
            self.selection_.setdefault("residual", {})[sm.output] = label
        self.selection_["set2_nrmse_after_residual"] = dict(zip(self.output_names, err.tolist()))
        say("simulation-error training of the backbone (SSPM windows on set 1)")
        self.sim_training_ = self._train_simulation(recs1, recs2, score, ref, err)
        self._ref = ref
        if not getattr(self, "defer_gradient_", False):
            self.train_gradient(recs1, recs2)
        self.selection_["set2_nrmse_final"] = dict(zip(self.output_names, self.holdout_errors(recs2, None, None, SELECTION_MODE).tolist()))
        return self

    def residual_options(self, recs1, pairs=None, say=None) -> list[list]:
        """Step 2b of :meth:`_fit_backbone`: per sub-model, the zero HNFN (the current model's, the
        pure backbone) followed by every HNFN candidate fitted on the backbone's residual on data
        set 1, each on the three feeds of ``RESIDUAL_FEEDS`` (labels ``candidate_labels_``)."""
        say = say or (lambda msg: None)
        if pairs is None:
            pairs = [self._pairs(j, recs1) for j in range(len(self.submodels))]
        options = [[m] for m in self.models_]
        if self.hnfn_candidates:
            # the regressors the backbone feeds itself in SSPM windows of RESIDUAL_WINDOW samples
            # and in free run (output-error / NOE regressors: what the model sees in simulation)
            Yregs = self._fed_back(recs1, "sspm", RESIDUAL_WINDOW)
            Yfree = self._fed_back(recs1, "free_run", 1)
            for j, sm in enumerate(self.submodels):
                X, y = pairs[j]
                Xs, ys = self._pairs(j, recs1, Yregs)
                Xf, yf = self._pairs(j, recs1, Yfree)
                Xs, Xf = self._clip_products(j, Xs), self._clip_products(j, Xf)
                lin, nh = self.lin_[j], self.n_hnfn_[j]
                kw = {**self.hnfn, **self.hnfn_per_output.get(sm.output, {}), "de": None}
                per_feed = [fit_candidates(kw, self.hnfn_candidates, XX[:, :nh], yy - XX @ lin[1:] - lin[0])
                            for XX, yy in ((X, y), (Xs, ys), (Xf, yf)) if XX.shape[0] >= nh + 10]
                for i in range(len(self.hnfn_candidates)):  # candidate by candidate, each on its feeds in turn
                    options[j] += [f[i] for f in per_feed]
                say(f"{sm.output}: linear backbone + {len(options[j]) - 1} residual HNFN candidates fitted on set 1")
        return options

    def _fed_back(self, recs, mode: str, n_s: int) -> list[np.ndarray]:
        """Per record, the outputs the model feeds back to itself in ``mode`` (measured where the
        mode uses a measurement, its own prediction elsewhere)."""
        out = []
        for U, Y, A in recs:
            P = self.predict(U, Y, A, mode, n_s)
            fb = feedback_mask(Y, mode, n_s, n_initial=self.max_lag + 1)
            Yr = np.where(fb, Y, P)
            out.append(np.where(np.isfinite(Yr), Yr, Y))
        return out

    def _train_simulation(self, recs1, recs2, score: float, ref: np.ndarray, err: np.ndarray) -> dict:
        """Step 4 of :meth:`_fit_backbone`; returns what it kept."""

        from hnfn_auv.hnfn.kernels import consequent_design

        kept = []
        for w in SIM_WINDOWS:
            for it in range(SIM_ITERATIONS):
                mode, n_s = ("free_run", 1) if w is None else ("sspm", w)
                Yregs = self._fed_back(recs1, mode, n_s)
                old_lin = [l.copy() for l in self.lin_]
                old_W = [m.weights_.copy() for m in self.models_]
                for j, m in enumerate(self.models_):
                    X, y = self._pairs(j, recs1, Yregs)
                    X = self._clip_products(j, X)
                    R = m.centers_.shape[0]
                    pure = not np.any(m.weights_)
                    n_par = X.shape[1] + 1 + (0 if pure else m.weights_.size)
                    if X.shape[0] < n_par + 10:
                        continue
                    nh = self.n_hnfn_[j]
                    xn = np.ascontiguousarray(np.clip((X[:, :nh] - m.x_offset_) / m.x_scale_, -self.x_clip, self.x_clip))
                    cols = [X, np.ones((X.shape[0], 1))]
                    if not pure:
                        Ad = np.empty((X.shape[0], m.weights_.size))
                        consequent_design(xn, m.centers_, m.sigmas_, float(m.eps), float(m.frequency), Ad)
                        cols.append(Ad * m.y_scale_)
                    n_lin = X.shape[1] + 1
                    lam = np.full(sum(c.shape[1] for c in cols), float(getattr(m, "ridge", 1e-6)))
                    lam[:n_lin] = LINEAR_RIDGE
                    prod = np.concatenate([self._product_mask(j), [False]])
                    pr = self.product_ridge_[j] if hasattr(self, "product_ridge_") else None
                    lam[:n_lin][prod] = np.inf if pr is None else pr  # inf: the products stay out (coefficients 0)
                    theta = _ridge_solve(np.hstack(cols), y - (0.0 if pure else m.y_offset_), lam)
                    if np.all(np.isfinite(theta)):
                        self.lin_[j] = np.concatenate([[theta[n_lin - 1]], theta[:n_lin - 1]])
                        if not pure:
                            m.weights_ = np.ascontiguousarray(theta[n_lin:].reshape(m.weights_.shape))
                self._pack()
                e = self.holdout_errors(recs2, None, None, SELECTION_MODE)
                sc = _pooled(e)
                if _admissible_step(e, score, err, ref):
                    score, err = sc, e
                    kept.append({"window": "free_run" if w is None else w, "iteration": it, "set2_score": sc})
                else:
                    self.lin_ = old_lin
                    for m, W in zip(self.models_, old_W):
                        m.weights_ = W
                    self._pack()
                    break  # the next iteration would start from the same state: it would repeat this one
        return {"kept": kept, "set2_score": score}
    def _product_mask(self, j: int) -> np.ndarray:
        """Which regressors of sub-model ``j`` are product terms."""
        return np.array([kind >= K.KIND_PRODUCT for kind, _, _ in self._regs[j]], dtype=bool)

    def _clip_products(self, j: int, X: np.ndarray) -> np.ndarray:
        """The product columns of sub-model ``j``'s regressors clipped to the range the kernel lets
        them enter the backbone with (their range in the set-1 pairs, ``prod_range_``, ± ``x_clip``;
        the degree-3 terms are not clipped, ``kernels.KIND_TRIPLE``)."""
        prod = self._product_mask(j)
        if not prod.any() or self.x_clip <= 0:
            return X
        X = X.copy()
        pr = self.prod_range_[j]
        lo, hi = pr[:, 0] - self.x_clip * pr[:, 1], pr[:, 0] + self.x_clip * pr[:, 1]
        triple = np.array([kind == K.KIND_TRIPLE for kind, _, _ in self._regs[j]], dtype=bool)[prod]
        lo[triple], hi[triple] = -np.inf, np.inf
        X[:, prod] = np.clip(X[:, prod], lo, hi)
        return X

    def train_gradient(self, recs1, recs2) -> None:
        """Step 5 of :meth:`_fit_backbone` (run by :func:`select_lags` on the chosen structure
        only): Levenberg–Marquardt on the simulation error of windows
        of ``GRADIENT_WINDOWS`` samples on set 1, gradients through the recursion
        (:mod:`hnfn_auv.ident.simerror`). Each stage starts from the model kept so far and is kept
        only under the rule of step 3 and if its free run on sets 1 and 2 is held by the
        prediction guard no more often than before (the stability guard: a model whose free run
        sticks at the clip or diverges is never accepted)."""
        from hnfn_auv.ident.simerror import NORMAL_ROWS, free_run_clip_count, supports, train_simulation_error

        if not supports(self) or not getattr(self, "sim_training_", None) or "set2_score" not in self.sim_training_:
            return
        recs1 = recs1 if isinstance(recs1, list) and recs1 and isinstance(recs1[0], tuple) else self._records(*recs1)
        recs2 = recs2 if isinstance(recs2, list) and recs2 and isinstance(recs2[0], tuple) else self._records(*recs2)
        ref = self._ref
        info = self.sim_training_
        score = info["set2_score"]
        both = list(recs1) + list(recs2)
        for w in GRADIENT_WINDOWS:
            old_lin = [l.copy() for l in self.lin_]
            old_W = [m.weights_.copy() for m in self.models_]
            clip0 = free_run_clip_count(self, both)
            costs = train_simulation_error(self, recs1, w, GRADIENT_LM_ITERATIONS, max_rows=NORMAL_ROWS)
            self._pack()
            e = self.holdout_errors(recs2, None, None, SELECTION_MODE)
            sc = _pooled(e)
            clip1 = free_run_clip_count(self, both)
            ok = sc < score and np.all(e <= ref * (1.0 + SELECTION_TOLERANCE) + 1e-15) and clip1 <= clip0
            info.setdefault("gradient", []).append({"window": "free_run" if w is None else w, "set2_score": sc,
                                                    "kept": bool(ok), "guard_free_run": clip1, "cost": costs})
            if ok:
                score = sc
                info["kept"].append({"window": "free_run" if w is None else w, "method": "gradient", "set2_score": sc})
            else:
                self.lin_ = old_lin
                for m, W in zip(self.models_, old_W):
                    m.weights_ = W
                self._pack()
        info["set2_score"] = score

    def _pack(self) -> None:
        """Flatten the sub-models into the arrays the kernels read."""
        n_sub = len(self.submodels)
        SI = np.zeros((n_sub, K.SI_COLUMNS), dtype=np.int64)
        SF = np.zeros((n_sub, K.SF_COLUMNS))
        lins = self.lin_ if self.lin_ is not None else [np.zeros(len(sm.regressors) + 1) for sm in self.submodels]
        RI, RF, cs, ss, ws = [], [], [], [], []
        ro = co = wo = 0
        for j, (sm, m) in enumerate(zip(self.submodels, self.models_)):
            N = len(sm.regressors)
            nh = self.n_hnfn_[j]
            c = np.asarray(m.centers_, dtype=float).reshape(-1, nh)
            R = c.shape[0]
            s = np.asarray(m.sigmas_, dtype=float).reshape(R, nh)
            W = np.asarray(m.weights_, dtype=float).reshape(4 * nh, R)
            SI[j] = [self.output_names.index(sm.output), N, R, int(sm.increment), ro, co, wo, nh]
            lin = np.asarray(lins[j], dtype=float).ravel()
            SF[j] = [float(m.eps), float(m.frequency), float(m.y_offset_), float(m.y_scale_), sm.eta_w, sm.eta_c, sm.eta_s, self.x_clip,
                     lin[0], self.y_clip, float(self.x_extrap), float(self.u_hold)]
            # the HNFN's scaling, then the product terms' ranges (they enter the backbone only)
            # (regressors outside the premises that enter the backbone only are not normalised: 0, 1)
            n_lin_only = N - nh - self.prod_range_[j].shape[0]
            xo = np.concatenate([np.asarray(m.x_offset_, dtype=float).ravel(), np.zeros(n_lin_only), self.prod_range_[j][:, 0]])
            xs = np.concatenate([np.asarray(m.x_scale_, dtype=float).ravel(), np.ones(n_lin_only), self.prod_range_[j][:, 1]])
            RI.append(np.asarray(self._regs[j], dtype=np.int64).reshape(-1, 3))  # (one array per sub-model, not a tuple per regressor: the selection packs thousands of candidates)
            RF.append(np.column_stack([xo, xs, lin[1:1 + N]]))
            cs.append(c.ravel())
            ss.append(s.ravel())
            ws.append(W.ravel())
            ro += N
            co += R * nh
            wo += 4 * nh * R
        self._SI = SI
        self._SF = SF
        self._RI = np.ascontiguousarray(np.concatenate(RI).astype(np.int64).reshape(-1, 3))
        self._RF = np.ascontiguousarray(np.concatenate(RF).astype(float).reshape(-1, 3))
        self._cf = np.ascontiguousarray(np.concatenate(cs))
        self._sf = np.ascontiguousarray(np.concatenate(ss))
        self._wf = np.ascontiguousarray(np.concatenate(ws))
        src = [self.output_names.index(s) for s in self.aux.values()]
        if self.kinematics == "euler":
            srcs = list(self.aux.values())
            src += [K.KIN_EULER, srcs.index("p"), srcs.index("q")] + [self.output_names.index(n) for n in ("p", "q", "r")]
        self._aux_src = np.array(src, dtype=np.int64)

    def _unpack(self) -> None:
        """Write the (adapted) flat arrays back into the sub-model objects."""
        for j, m in enumerate(self.models_):
            R, co, wo = self._SI[j, 2], self._SI[j, 5], self._SI[j, 6]
            N = self.n_hnfn_[j]
            m.centers_ = self._cf[co:co + R * N].reshape(R, N).copy()
            m.sigmas_ = self._sf[co:co + R * N].reshape(R, N).copy()
            m.weights_ = self._wf[wo:wo + 4 * N * R].reshape(4 * N, R).copy()

    @property
    def n_rules(self) -> dict[str, int]:
        self._require()
        return {sm.output: int(self._SI[j, 2]) for j, sm in enumerate(self.submodels)}

    def _require(self) -> None:
        if self.models_ is None:
            raise RuntimeError("identifier: call fit() (or load a fitted model) first")

    # ------------------------------------------------------------------ state
    def _new_state(self, y0, a0):
        L = self.max_lag + 1
        n_sub = len(self.submodels)
        st = {
            "hy": np.tile(np.asarray(y0, dtype=float), (L, 1)),
            "hm": np.ones((L, self.n_outputs)),
            "hu": np.zeros((L, self.n_inputs)),
            "aux": np.array(a0 if (a0 is not None and self.n_aux) else np.zeros(self.n_aux), dtype=float).reshape(self.n_aux),
            "xprev": np.zeros((n_sub, max(len(s.regressors) for s in self.submodels))),
            "base": np.zeros(n_sub),
            "bmeas": np.zeros(n_sub),
            "pred": np.array(y0, dtype=float).copy(),
            "sens": np.zeros((self.n_outputs, self.n_inputs)),
        }
        return st

    def _masks(self, Y, A, mode, n_s, learn_from_all, n_s_aux=1, n_initial=None):
        n_init = max(self.max_lag + 1, int(n_initial or 0))
        fb = feedback_mask(Y, mode, n_s, n_initial=n_init)
        Yfb = np.where(fb, Y, np.nan)
        if self.n_aux:
            fa = feedback_mask(A, mode, n_s_aux, n_initial=n_init)
            Afb = np.where(fa, A, np.nan)
        else:
            Afb = np.zeros((Y.shape[0], 0))
        Ylearn = np.where(np.isfinite(Y), Y, np.nan) if learn_from_all else Yfb
        return np.ascontiguousarray(Yfb), np.ascontiguousarray(Ylearn), np.ascontiguousarray(Afb)

    def _initial(self, Y, A):
        y0 = np.array([_first_finite(Y[:, i]) for i in range(Y.shape[1])])
        a0 = np.array([_first_finite(A[:, i]) for i in range(A.shape[1])]) if A.shape[1] else np.zeros(0)
        return y0, a0

    # ------------------------------------------------------------------ prediction
    def predict(self, U, Y, A=None, mode: str = "free_run", n_s: int | Sequence[int] = 1, n_s_aux: int = 1,
                n_initial: int | None = None) -> np.ndarray:
        """Predictions ŷ(k) (n, ny) of the frozen model in ``mode`` (NaN in the first row(s)).

        ``Y``/``A`` are the measurements (NaN = none); which of them are fed back follows the
        mode: every one (``one_step``), those on the N_s grid (``sspm``), the first (``free_run``:
        ``max_lag + 1`` samples, or ``n_initial`` if more, so that models of different lags can
        start from the same measured history).
        """
        return self._run(U, Y, A, mode, n_s, adapt=False, n_s_aux=n_s_aux, n_initial=n_initial)[0]

    def run_online(self, U, Y, A=None, mode: str = "one_step", n_s: int | Sequence[int] = 1, adapt: bool = True,
                   learn_from_all: bool = False, n_s_aux: int = 1) -> tuple[np.ndarray, "CoupledIdentifier"]:
        """On-line identification along a record: predict, then learn from each measurement.

        Returns the predictions and an adapted copy of the identifier (``self`` is unchanged).
        The model learns from the measurements the mode feeds back (with ``pairs_only``, only
        from one-step pairs); with ``learn_from_all`` from every measured sample, even where
        the mode does not feed it back.
        """
        other = self.copy()
        Yhat, _ = other._run(U, Y, A, mode, n_s, adapt=adapt, learn_from_all=learn_from_all, inplace=True, n_s_aux=n_s_aux)
        other._unpack()
        return Yhat, other

    def _run(self, U, Y, A, mode, n_s, adapt, learn_from_all=True, inplace=False, n_s_aux=1, n_initial=None):
        self._require()
        if mode not in MODES:
            raise ValueError(f"prediction mode: expected one of {MODES}, got {mode!r}")
        U, Y, A = self._check(U, Y, A)
        Yfb, Ylearn, Afb = self._masks(Y, A, mode, n_s, learn_from_all, n_s_aux, n_initial)
        y0, a0 = self._initial(Y, A)
        st = self._new_state(y0, a0)
        Yhat = np.empty_like(Y)
        count = self._kernel_run(st, U, Yfb, Ylearn, Afb, Yhat, adapt=adapt, inplace=inplace)
        if inplace:
            self.guard_count_ += int(count)
        return Yhat, count

    def _kernel_run(self, st: dict, U, Yfb, Ylearn, Afb, Yhat, adapt: bool = False, inplace: bool = False, k_start: int = 0,
                    layout: tuple | None = None) -> int:
        """``kernels.coupled_run`` of this model from state ``st`` (``_new_state``, advanced in place)
        over steps ``k_start`` .. len(U) − 1 into ``Yhat``, on its prediction layout (or ``layout``,
        the same); its parameters changed in place only with ``inplace``. Returns the guard count."""
        SI, RI, RF = layout if layout is not None else self._prediction_layout()
        cf, sf, wf = (self._cf, self._sf, self._wf) if inplace else (self._cf.copy(), self._sf.copy(), self._wf.copy())
        return K.coupled_run(SI, self._SF, RI, RF, cf, sf, wf, self._aux_src, self.dt,
                             st["hy"], st["hm"], st["hu"], st["aux"], st["xprev"], st["base"], st["bmeas"], st["pred"], st["sens"],
                             U, Yfb, Ylearn, Afb, bool(adapt), self.guarded, self.margin, Yhat, int(k_start), self.pairs_only)

    def _own_row(self, j: int) -> int:
        """The packed row (of ``_RI`` / ``_RF``) of sub-model j's own output at lag 0, ỹ_o(k): the
        regressor whose normalisation the prediction guard and the adaptation's scales refer to; −1 if
        the sub-model does not feed back its own output."""
        ro, N, o = int(self._SI[j, 4]), int(self._SI[j, 1]), int(self._SI[j, 0])
        RI = self._RI[ro:ro + N]
        hit = np.flatnonzero((RI[:, K.RI_KIND] == K.KIND_OUTPUT) & (RI[:, K.RI_IDX] == o) & (RI[:, K.RI_LAG] == 0))
        return int(ro + hit[0]) if hit.size else -1

    def _prediction_layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(SI, RI, RF)`` for a prediction run (``_run``): the packed layout without the
        backbone-only terms (products, functions of aux states) whose coefficient is 0 and that
        the HNFN does not read [choice: speed, measured 2026-12-16 (docs/benchmarks.md): the
        product family's candidates carry the whole product pool (up to 122 regressors per
        sub-model) with a few coefficients taken, and their free runs are most of the
        selection's time]. The same predictions bit for bit: the kernel adds the terms in the
        same order and a skipped term added exactly 0.0 × (a finite value: the prediction guard
        ``y_clip`` bounds the fed-back outputs; without it nothing is pruned). Built from the
        current arrays at every run (they are changed in place by the simulation-error training
        and ``OnlineIdentifier``), never cached. ``PRUNE_PREDICTION = False`` turns it off."""
        SI, RI, RF = self._SI, self._RI, self._RF
        if not (PRUNE_PREDICTION and self.y_clip and self.y_clip > 0):
            return SI, RI, RF
        n_all = SI[:, 1]  # (the sub-models' regressors lie one after the other, as _pack lays them out)
        sub = np.repeat(np.arange(SI.shape[0]), n_all)
        q = np.arange(RI.shape[0]) - np.repeat(SI[:, 4], n_all)
        drop = (q >= SI[sub, 7]) & (RI[:, K.RI_KIND] >= K.KIND_PRODUCT) & (RF[:, K.RF_LIN] == 0.0)
        if not drop.any():
            return SI, RI, RF
        keep = ~drop
        SI = SI.copy()
        SI[:, 1] = np.bincount(sub[keep], minlength=SI.shape[0])
        SI[:, 4] = np.concatenate([[0], np.cumsum(SI[:-1, 1])])
        return SI, np.ascontiguousarray(RI[keep]), np.ascontiguousarray(RF[keep])

    # ------------------------------------------------------------------ utilities
    def copy(self) -> "CoupledIdentifier":
        return copy.deepcopy(self)

    def _one_step(self, u_k, y_k, a_k, u_prev, want_sens):
        self._require()
        u_k = np.ascontiguousarray(u_k, dtype=float).reshape(self.n_inputs)
        y_k = np.ascontiguousarray(y_k, dtype=float).reshape(self.n_outputs)
        st = self._new_state(y_k, a_k)
        st["hu"][:] = u_k if u_prev is None else np.asarray(u_prev, dtype=float).reshape(self.n_inputs)
        a_fb = np.full(self.n_aux, np.nan) if (a_k is None or not self.n_aux) else np.ascontiguousarray(a_k, dtype=float).reshape(self.n_aux)
        K.coupled_step(self._SI, self._SF, self._RI, self._RF, self._cf.copy(), self._sf.copy(), self._wf.copy(), self._aux_src,
                       self.dt, st["hy"], st["hm"], st["hu"], st["aux"], st["xprev"], st["base"], st["bmeas"], st["pred"], st["sens"],
                       u_k, y_k, np.full(self.n_outputs, np.nan), a_fb, False, False, self.guarded, self.margin, want_sens,
                       self.pairs_only, np.empty(K.workspace_size(self._SI, st["xprev"].shape[1])))
        return st

    def predict_one(self, u_k, y_k, a_k=None, u_prev=None) -> np.ndarray:
        """ŷ(k+1) at one operating point: outputs ``y_k`` (held over all lags), inputs ``u_k`` at k
        and ``u_prev`` (default ``u_k``) at every earlier lag."""
        return self._one_step(u_k, y_k, a_k, u_prev, False)["pred"].copy()

    def sensitivity_at(self, u_k, y_k, a_k=None, u_prev=None) -> np.ndarray:
        """dŷ(k+1)/du(k) (ny, nu) at the operating point of :meth:`predict_one` (raw units)."""
        return self._one_step(u_k, y_k, a_k, u_prev, True)["sens"].copy()

    def online(self) -> "OnlineIdentifier":
        """An :class:`OnlineIdentifier` working on a copy of this model."""
        return OnlineIdentifier(self.copy())

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        self._require()
        self._unpack()
        return {
            # version 2 only where it is needed (premises), so that older readers keep reading the rest
            **json_document("CoupledIdentifier", FORMAT_VERSION if (self.u_hold or self.x_extrap) else 3 if self.kinematics
                            else 2 if any(sm.premises is not None for sm in self.submodels) else 1, {}),
            "input_names": list(self.input_names),
            "output_names": list(self.output_names),
            "aux": dict(self.aux),
            **({"kinematics": self.kinematics} if self.kinematics else {}),
            "dt": self.dt,
            "guarded": self.guarded,
            "margin": self.margin,
            "x_clip": self.x_clip,
            "y_clip": self.y_clip,
            **({"x_extrap": True} if self.x_extrap else {}),
            **({"u_hold": True} if self.u_hold else {}),
            "backbone": self.backbone,
            "pairs_only": self.pairs_only,
            "hnfn_candidates": [_jsonable_kwargs(c) for c in self.hnfn_candidates],
            "hnfn": _jsonable_kwargs(self.hnfn),
            "hnfn_per_output": {k: _jsonable_kwargs(v) for k, v in self.hnfn_per_output.items()},
            "submodels": [
                {"output": sm.output, "regressors": list(sm.regressors), "increment": sm.increment,
                 **({"premises": list(sm.premises)} if sm.premises is not None else {}),
                 "eta_w": sm.eta_w, "eta_c": sm.eta_c, "eta_s": sm.eta_s, "model": m.to_dict(),
                 "linear": {"intercept": float(lin[0]), "coefficients": [float(v) for v in lin[1:]]},
                 **({"product_range": {"offset": pr[:, 0].tolist(), "half_range": pr[:, 1].tolist()}} if pr.size else {})}
                for sm, m, lin, pr in zip(self.submodels, self.models_, self.lin_ if self.lin_ is not None else
                                          [np.zeros(len(sm.regressors) + 1) for sm in self.submodels], self.prod_range_)
            ],
        }

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "identifier") -> "CoupledIdentifier":
        from hnfn_auv.hnfn import HNFNRegressor

        check_json_document(d, source, "CoupledIdentifier", FORMAT_VERSION, aliases=("hnfn-auv coupled identifier",))
        try:
            try:  # the structure's own checks (regressor names, aux states, kinematics) name the file too
                subs = [SubModelSpec(s["output"], tuple(s["regressors"]), bool(s["increment"]), float(s["eta_w"]), float(s["eta_c"]),
                                     float(s["eta_s"]), tuple(s["premises"]) if s.get("premises") is not None else None)
                        for s in d["submodels"]]
                obj = cls(d["input_names"], d["output_names"], subs, d["dt"], aux=d.get("aux"), hnfn=d.get("hnfn"),
                          hnfn_per_output=d.get("hnfn_per_output"), guarded=d.get("guarded", True), margin=d.get("margin", 0.5),
                          pairs_only=d.get("pairs_only", True), x_clip=d.get("x_clip", 1.5), hnfn_candidates=d.get("hnfn_candidates"),
                          backbone=d.get("backbone", False), y_clip=d.get("y_clip"), x_extrap=bool(d.get("x_extrap", False)),
                          kinematics=d.get("kinematics"), u_hold=bool(d.get("u_hold", False)))
            except ValueError as exc:
                msg = str(exc)
                raise ValueError(f"{source}: {msg[len('identifier: '):] if msg.startswith('identifier: ') else msg}") from None
            obj.models_ = [HNFNRegressor.from_dict(s["model"], source=f"{source}: sub-model {s['output']!r}") for s in d["submodels"]]
            obj.lin_ = []
            for s, sm in zip(d["submodels"], subs):
                lin = s.get("linear") or {"intercept": 0.0, "coefficients": [0.0] * len(sm.regressors)}
                v = np.array([lin["intercept"], *lin["coefficients"]], dtype=float)
                if v.shape != (len(sm.regressors) + 1,) or not np.all(np.isfinite(v)):
                    raise ValueError(f"{source}: sub-model {sm.output!r}: field 'linear' must hold a finite intercept and "
                                     f"{len(sm.regressors)} finite coefficients")
                obj.lin_.append(v)
            for j, s in enumerate(d["submodels"]):
                n_prod = obj.prod_range_[j].shape[0]
                if n_prod:
                    pr = s.get("product_range")
                    if not isinstance(pr, Mapping):
                        raise ValueError(f"{source}: sub-model {s['output']!r}: field 'product_range' is missing (it has "
                                         f"{n_prod} product regressors)")
                    off, half = np.asarray(pr["offset"], dtype=float).ravel(), np.asarray(pr["half_range"], dtype=float).ravel()
                    arr = np.column_stack([off, half]) if off.shape == half.shape else np.zeros((0, 2))
                    if arr.shape != (n_prod, 2) or not np.all(np.isfinite(arr)) or np.any(arr[:, 1] <= 0):
                        raise ValueError(f"{source}: sub-model {s['output']!r}: field 'product_range' must hold {n_prod} "
                                         "finite offsets and positive half-ranges")
                    obj.prod_range_[j] = arr
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{source}: malformed identifier file ({type(exc).__name__}: {exc})") from None
        obj._pack()
        return obj

    def save(self, path) -> Path:
        from hnfn_auv.io import write_json

        return write_json(path, self.to_dict())

    @classmethod
    def load(cls, path) -> "CoupledIdentifier":
        from hnfn_auv.io import read_json

        return cls.from_dict(read_json(path), source=str(path))


class _HoldoutEvaluator:
    """DE evaluator for :meth:`HNFNRegressor.run_de`: consequents by least squares on data set 1,
    fitness = RMSE on data set 2 (normalised units)."""

    def __init__(self, m, X1, y1, X2, y2):
        self.X1 = np.ascontiguousarray((X1 - m.x_offset_) / m.x_scale_)
        self.y1 = np.ascontiguousarray((y1 - m.y_offset_) / m.y_scale_)
        self.X2 = np.ascontiguousarray((X2 - m.x_offset_) / m.x_scale_)
        self.y2 = np.ascontiguousarray((y2 - m.y_offset_) / m.y_scale_)
        self.eps, self.freq = float(m.eps), float(m.frequency)

    def lsq_data(self):
        return self.X1, self.y1

    def rmse(self, c, s, W) -> float:
        from hnfn_auv.hnfn.kernels import predict_batch

        out = np.empty(self.X2.shape[0])
        predict_batch(self.X2, c, s, W, self.eps, self.freq, out)
        return float(np.sqrt(np.mean((out - self.y2) ** 2)))


# The selection rule of the backbone family, fixed in code for every data set [choice]:
SELECTION_MODE = "free_run"      # score: normalised free-run RMSE on data set 2
SELECTION_TOLERANCE = 0.01       # a change may raise no output's set-2 error by more than 1 %
SIM_WINDOWS: tuple = (10, 40, None)  # simulation-error training: SSPM windows (samples); None = free run
SIM_ITERATIONS = 2
GRADIENT_WINDOWS: tuple = (40, None)  # then Levenberg–Marquardt on windows of these lengths (None = free run)
# the pure backbone and the residual candidates fitted on measured regressors (by their set-2
# score as fitted) also compete after Levenberg–Marquardt on windows of these lengths, thinned
# to SELECTION_ROWS rows; a structure spends at most SELECTION_BUDGET simulated
# sub-model-steps on it (rows × sub-models × windows per training, shared equally by the
# sub-models; at least the pure backbone of each is trained) [choice: a compute budget, the
# same for every data set, that keeps `hnfn-auv identify` on a 10 000-sample 3-output log
# inside its time limit]
SELECTION_WINDOWS: tuple = (10, 40)
GRADIENT_LM_ITERATIONS = 4
SELECTION_LM_ITERATIONS = 4
SELECTION_ROWS = 1500
SELECTION_BUDGET = 30_000


LAG_RANGE = (1, 2, 3, 4)  # lags searched by select_lags: the range of the ARX orders (ARXModel.select)


def lagged_regressors(base: Sequence[str], n: int, unlagged: Sequence[str] = ()) -> tuple[str, ...]:
    """``base`` at lags 0..n−1 (``"u"``, ``"u@1"``, …); names in ``unlagged`` (aux states) at lag 0 only."""
    out = []
    for lag in range(n):
        for b in base:
            if b in unlagged:
                if lag == 0:
                    out.append(b)
            else:
                out.append(f"{b}@{lag}" if lag else b)
    return tuple(out)


def physics_terms(outputs: Sequence[str]) -> tuple[str, ...]:
    """The nonlinear regressors the rigid-body and hydrodynamic equations suggest (Fossen's
    C(ν)ν and D(ν)ν), of fed-back outputs at lag 0: the product of every pair of different
    outputs (``"u*r"``, Coriolis / centripetal terms) and |y|y of each (``"|u|*u"``, quadratic
    damping). The same rule for every data set: the outputs are whatever the sub-model feeds
    back (velocities on a vehicle, any signal elsewhere)."""
    outs = list(outputs)
    return tuple(f"{a}*{b}" for i, a in enumerate(outs) for b in outs[i + 1:]) + tuple(f"|{a}|*{a}" for a in outs)


def select_lags(factory, U1, Y1, A1, U2, Y2, A2, lags: Sequence = LAG_RANGE, progress=None, key_of_order=None):
    """Fit ``factory(key)`` (an unfitted backbone-family identifier) for every key in ``lags``
    (the lag n, or any structure key) on data set 1 and choose on data set 2 by ONE rule:

    * the reference is the linear ARX baseline chosen on the same data (``ARXModel.select``,
      orders 1..4 by the set-2 free-run score) and its normalised set-2 free-run errors e_ARX;
    * a candidate is admissible if none of its outputs' normalised set-2 free-run errors exceeds
      e_ARX by more than ``SELECTION_TOLERANCE`` (1 %); among the admissible candidates the one
      with the lowest pooled score wins;
    * if none is admissible, the pure backbone of the ARX order (``factory(key_of_order(n_ARX))``
      with its residual candidates removed), i.e. the ARX model itself, is returned.

    Returns ``(model, {key: score})``; ``A1``/``A2`` may be callables ``model -> A``.
    """
    from hnfn_auv.ident.arx import ARXModel

    say = progress or (lambda msg: None)
    arx = ARXModel.select(Y1, U1, Y2, U2)
    Y2l = list(Y2) if isinstance(Y2, (list, tuple)) else [Y2]
    U2l = list(U2) if isinstance(U2, (list, tuple)) else [U2]
    Yall = np.vstack(Y2l)
    sd = np.nanstd(Yall, axis=0)
    sd[~(sd > 0)] = 1.0
    D = np.vstack([(arx.simulate(y, u, SELECTION_MODE) - y) / sd for y, u in zip(Y2l, U2l)])
    e_arx = np.array([float(np.sqrt(np.nanmean(D[:, i] ** 2))) for i in range(D.shape[1])])
    best, best_sc, tried = None, np.inf, {}
    for key in lags:
        model = factory(key)
        model.reference_errors_ = e_arx
        model.defer_gradient_ = True  # the long-window training runs on the chosen structure only
        a1 = A1(model) if callable(A1) else A1
        a2 = A2(model) if callable(A2) else A2
        say(f"structure {key}: backbone + residual HNFN on set 1, selection on set 2")
        try:
            model.fit(U1, Y1, a1, U2, Y2, a2)
        except ValueError as exc:  # too few samples for this many regressors
            tried[str(key)] = f"not fitted: {exc}"
            continue
        e = model.holdout_errors(U2, Y2, a2, SELECTION_MODE)
        sc = _pooled(e)
        ok = bool(np.all(e <= e_arx * (1.0 + SELECTION_TOLERANCE) + 1e-15))
        tried[str(key)] = {"score": sc, "admissible": ok, "nrmse": e.tolist()}
        if ok and sc < best_sc:
            best, best_sc = model, sc
    if best is None:
        key = (key_of_order or (lambda n: n))(arx.na)
        best = factory(key)
        best.hnfn_candidates = []
        a1 = A1(best) if callable(A1) else A1
        # data set 1 only: the least-squares backbone, with no residual and no training that
        # set 2 would have to judge (none of the structures passed its rule), i.e. ARX itself
        best.fit(U1, Y1, a1, None, None, None)
        best.sim_training_ = {"kept": [], "fallback": True}
        tried["fallback"] = f"no admissible candidate: the pure backbone of ARX order {arx.na} ({key})"
    else:
        a1 = A1(best) if callable(A1) else A1
        a2 = A2(best) if callable(A2) else A2
        say("simulation-error training of the chosen structure (windows of 10, 40 samples and free run on set 1)")
        best.train_gradient((U1, Y1, a1), (U2, Y2, a2))
    best.defer_gradient_ = False
    best.lags_tried_ = tried
    best.arx_reference_ = {"na": arx.na, "nb": arx.nb, "set2_nrmse": e_arx.tolist()}
    return best, tried


def fit_candidates(kw: Mapping, candidates: Sequence[Mapping], X: np.ndarray, r: np.ndarray) -> list:
    """The HNFN candidates ``candidates`` (each merged over ``kw``, DE off) fitted on (X, r), in
    order: the same models as fitting each on its own, but candidates that differ only in their
    ridge and are fitted by least squares alone share one structure and one Gram matrix
    (``HNFNRegressor.ridge_path``); those fitted by least squares alone are fitted without their
    training MSE (``best_train_mse_`` is not set: the candidates are scored on other data) and with
    one consequent design for the fit and its ridge path (``HNFNRegressor._fit_lsq_path``)."""
    from hnfn_auv.hnfn import HNFNRegressor

    params = [{**kw, **c, "de": None} for c in candidates]
    models = [HNFNRegressor(**p) for p in params]
    out: list = [None] * len(models)
    groups: dict = {}
    for i, m in enumerate(models):
        shared = m.epochs == 0 and m.consequent_init == "lsq"
        key = repr(sorted((k, repr(v)) for k, v in m.get_params().items() if k != "ridge")) if shared else (i,)
        groups.setdefault(key, []).append(i)
    for key, idx in groups.items():
        if isinstance(key, tuple):  # (fitted by BP or DE: on its own)
            out[idx[0]] = models[idx[0]].fit(X, r)
            continue
        for i, m in zip(idx, models[idx[0]]._fit_lsq_path(X, r, [models[i].ridge for i in idx[1:]])):
            out[i] = m
    return out


# Residual HNFN candidates of the backbone family [choice, fixed for every data set]: two
# structures (entropy threshold / σ_init) × three relative ridges of the consequents; no BP, no DE
# (least squares only, so the fit is deterministic and fast). Stronger ridges shrink the residual
# towards zero, i.e. towards the linear model the family starts from.
RESIDUAL_CANDIDATES: tuple[dict, ...] = tuple(
    {"entropy_threshold": ent, "sigma_init": sig, "epochs": 0, "ridge": rid}
    for ent, sig in ((0.1, 0.4), (0.2, 0.8)) for rid in (1e-3, 1e-2, 1e-1))


RESIDUAL_WINDOW = 20  # residual candidates are also fitted on the backbone's SSPM-fed regressors (windows of 20)
# the regressors each residual candidate is fitted on: measured (one-step), the backbone's own
# SSPM-fed ones, and its free-run ones (output error, NOE: what the model sees in simulation)
RESIDUAL_FEEDS = ("one-step", f"sspm{RESIDUAL_WINDOW}", "free-run")


PRUNE_PREDICTION = True  # prediction runs skip the zero-coefficient backbone-only terms (CoupledIdentifier._prediction_layout)
LINEAR_RIDGE = 1e-10  # relative ridge of the linear backbone's columns: numerical safety only (as arx.lstsq_scaled)
# Ridges tried for the product terms of a sub-model's backbone (``physics_terms``), each scored on
# data set 2 like every other choice [choice, fixed for every data set]: a one-step least-squares
# fit of quadratic terms is often unstable in free run, shrinking them trades one-step fit for it.
PRODUCT_RIDGES = (1e-4, 1e-2, 1.0)


def _ridge_solve(A: np.ndarray, b: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Least squares with columns scaled to unit RMS and ridge ``lam[q]`` per row on column q;
    ``lam = inf`` leaves a column out (its coefficient 0)."""
    lam = np.asarray(lam, dtype=float)
    use = np.isfinite(lam)
    out = np.zeros(A.shape[1])
    Au = A[:, use]
    sc = np.sqrt(np.mean(Au**2, axis=0))
    sc[~(sc > 0)] = 1.0
    P = Au / sc
    G = P.T @ P
    G[np.diag_indices_from(G)] += lam[use] * P.shape[0]
    try:
        out[use] = np.linalg.solve(G, P.T @ b) / sc
    except np.linalg.LinAlgError:
        return np.full(A.shape[1], np.nan)
    return out


def _backbone_lsq(X: np.ndarray, y: np.ndarray, prod: np.ndarray, product_ridge: float | None) -> np.ndarray:
    """[intercept, coefficients] of a backbone fitted by least squares; the product columns
    (``prod``) left out (``product_ridge`` None: the linear model, ``arx.lstsq_scaled`` exactly)
    or ridged by ``product_ridge``."""
    from hnfn_auv.ident.arx import lstsq_scaled

    theta = np.zeros(X.shape[1] + 1)
    if product_ridge is None:
        keep = np.concatenate([~prod, [True]])
        theta[keep] = lstsq_scaled(np.column_stack([X[:, ~prod], np.ones(X.shape[0])]), y[:, None])[:, 0]
    else:
        lam = np.full(X.shape[1] + 1, LINEAR_RIDGE)
        lam[:-1][prod] = product_ridge
        theta = _ridge_solve(np.column_stack([X, np.ones(X.shape[0])]), y, lam)
    return np.concatenate([[theta[-1]], theta[:-1]])


def _admissible_step(e: np.ndarray, score: float, err: np.ndarray, ref: np.ndarray) -> bool:
    """The rule every step of the backbone family's fit must pass on data set 2: it lowers the
    pooled score and no output's normalised error exceeds the ARX reference's by more than
    ``SELECTION_TOLERANCE``. (A step from a point that is already above the reference in some
    output is therefore never taken. Bounding by max(reference, current error) instead was
    measured on 2026-12-16: it let lag-1 models with residual HNFNs through on the glider dive,
    whose validation regime leaves the estimation range, and they lost to ARX by 1.5-2.4x in free
    run; docs/benchmarks.md.) ``err``, the current errors, is kept in the signature for the record."""
    bound = ref * (1.0 + SELECTION_TOLERANCE) + 1e-15
    return _pooled(e) < score and bool(np.all(e <= bound))


def _pooled(err: np.ndarray) -> float:
    """One score from the per-output normalised errors: their root mean square (inf if any is)."""
    return float(np.sqrt(np.mean(np.asarray(err) ** 2))) if np.all(np.isfinite(err)) else np.inf


def _zero_hnfn(X: np.ndarray, kw: Mapping):
    """A fitted HNFN whose output is exactly 0 (one rule, zero consequents): the "no residual"
    candidate, so that a sub-model of the backbone family is the pure linear model."""
    from hnfn_auv.hnfn import HNFNRegressor

    base = {k: v for k, v in kw.items() if k in ("eps", "frequency", "random_state")}
    m = HNFNRegressor(**base, max_rules=1, epochs=0, de=None).fit(X[: min(len(X), 50)], np.zeros(min(len(X), 50)))
    m.weights_[:] = 0.0
    m.y_offset_, m.y_scale_ = 0.0, 1.0
    # the scaling of all of X: the kernel's clips (x_clip, y_clip) are relative to it
    lo, hi = X.min(axis=0), X.max(axis=0)
    m.x_offset_ = 0.5 * (hi + lo)
    sc = 0.5 * (hi - lo)
    m.x_scale_ = np.where(sc > 1e-12 * np.maximum(1.0, np.abs(m.x_offset_)), sc, 1.0)
    return m


def _y_clipped(m: "CoupledIdentifier", j: int, p: float) -> bool:
    """Whether the prediction guard (y_clip) holds sub-model j's prediction ``p`` at a bound."""
    lim = float(m._SF[j, K.SF_Y_CLIP])
    r = m._own_row(j)
    if not (lim > 0 and r >= 0):
        return False
    off, sc = m._RF[r, K.RF_OFFSET], m._RF[r, K.RF_SCALE]
    return bool(p >= off + lim * sc or p <= off - lim * sc)


def _range_of(X: np.ndarray) -> np.ndarray:
    """(offset, half-range) of each column of X, (n_columns, 2); a constant column gets half-range 1."""
    if X.shape[1] == 0:
        return np.zeros((0, 2))
    lo, hi = X.min(axis=0), X.max(axis=0)
    off = 0.5 * (hi + lo)
    sc = 0.5 * (hi - lo)
    return np.column_stack([off, np.where(sc > 1e-12 * np.maximum(1.0, np.abs(off)), sc, 1.0)])


def _first_finite(col: np.ndarray) -> float:
    fin = np.flatnonzero(np.isfinite(col))
    return float(col[fin[0]]) if fin.size else 0.0


def _jsonable_kwargs(kw: Mapping) -> dict:
    from hnfn_auv.io import to_jsonable

    return to_jsonable(dict(kw))


class OnlineIdentifier:
    """Sample-by-sample identifier for a running vehicle (used by the adaptive controller).

    ::

        oid = identifier.online()
        oid.reset(nu0)                                  # ỹ(0) = nu0
        nu_hat_next = oid.step(tau_k, nu_meas_k)        # NaN (or fresh=False) = not measured
        J = oid.sensitivity()                           # dŷ(k+1)/dτ(k), (n_outputs, n_inputs), SI

    ``step`` first learns from the new measurement (one guarded BP step per sub-model whose
    output was measured, if ``adapt``), then feeds back measured-or-predicted values (SSPM) and
    returns the prediction of the next sample. Everything happens in one compiled call.
    """

    def __init__(self, model: CoupledIdentifier):
        model._require()
        self.model = model
        self._pack()
        self._has_prev = False
        self._nan_a = np.full(model.n_aux, np.nan)
        self.guard_count = 0
        self.steps = 0

    def _pack(self) -> None:
        """Move the model's arrays and the run state into three flat buffers (see
        ``kernels.packed_step``); the model keeps views into them, so what the on-line steps
        adapt is what ``save`` writes."""
        m = self.model
        n_sub, n_reg, n_aux = len(m.submodels), m._RI.shape[0], m.n_aux
        L, ny, nu = m.max_lag + 1, m.n_outputs, m.n_inputs
        Nmax = max(len(sm.regressors) for sm in m.submodels)
        len_cf = m._cf.size
        off_SI = 16
        off_RI = off_SI + K.SI_COLUMNS * n_sub
        off_aux = off_RI + 3 * n_reg
        off_SF, off_RF = 0, K.SF_COLUMNS * n_sub
        off_cf = off_RF + 3 * n_reg
        off_sf = off_cf + len_cf
        off_wf = off_sf + len_cf
        head = [n_sub, n_reg, n_aux, L, ny, nu, Nmax, off_SI, off_RI, off_aux, off_SF, off_RF, off_cf, off_sf, off_wf, len_cf]
        self._IB = np.ascontiguousarray(np.concatenate([np.array(head), m._SI.ravel(), m._RI.ravel(), m._aux_src]).astype(np.int64))
        PB = np.ascontiguousarray(np.concatenate([m._SF.ravel(), m._RF.ravel(), m._cf, m._sf, m._wf]))
        self._PB = PB
        self._SB = np.zeros(sum(int(np.prod(sh)) for _, sh in self._state_layout()))
        self._bind_views()
        self._flags = np.array([0, 1, int(m.guarded), 1, int(m.pairs_only)], dtype=np.int64)
        self._set_state(m._new_state(np.zeros(ny), np.zeros(n_aux)))

    def _state_layout(self) -> list[tuple[str, tuple[int, ...]]]:
        """Names and shapes of the run state packed in ``_SB``, read from the packed header."""
        n_sub, _, n_aux, L, ny, nu, Nmax = (int(v) for v in self._IB[:7])
        return [("hy", (L, ny)), ("hm", (L, ny)), ("hu", (L, nu)), ("aux", (n_aux,)), ("xprev", (n_sub, Nmax)),
                ("base", (n_sub,)), ("bmeas", (n_sub,)), ("pred", (ny,)), ("sens", (ny, nu))]

    def _bind_views(self) -> None:
        """Point the model's arrays and the named run state at the packed buffers (``_PB``, ``_SB``)."""
        m, PB = self.model, self._PB
        n_sub, n_reg = int(self._IB[0]), int(self._IB[1])
        off_SF, off_RF, off_cf, off_sf, off_wf = (int(v) for v in self._IB[10:15])
        m._SF = PB[off_SF:off_RF].reshape(n_sub, K.SF_COLUMNS)
        m._RF = PB[off_RF:off_cf].reshape(n_reg, 3)
        m._cf = PB[off_cf:off_sf]
        m._sf = PB[off_sf:off_wf]
        m._wf = PB[off_wf:]
        self._st = {}
        self._off = {}
        o = 0
        for name, sh in self._state_layout():
            k = int(np.prod(sh))
            self._st[name] = self._SB[o:o + k].reshape(sh)
            self._off[name] = o
            o += k
        self._SBw = np.empty_like(self._SB)  # work copy of the state for the prediction API

    def __setstate__(self, state) -> None:
        """Unpickled (e.g. shipped to a worker process): pickling copies every view, so the model's
        arrays and the run state are pointed at the packed buffers again; otherwise the compiled
        step would adapt and read buffers the object no longer looks at."""
        self.__dict__.update(state)
        self._bind_views()

    def _set_state(self, st) -> None:
        for k, v in st.items():
            self._st[k][...] = v

    @property
    def output_names(self) -> tuple[str, ...]:
        return self.model.output_names

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.model.input_names

    @property
    def aux_names(self) -> tuple[str, ...]:
        """Measured auxiliary states ``step(a_meas=...)`` takes (e.g. ("phi", "theta")); empty for
        the paper's input set."""
        return tuple(self.model.aux)

    def reset(self, y0, a0=None, u0=None) -> None:
        """Start a new run from the measured outputs ``y0`` (and aux states ``a0``)."""
        m = self.model
        y0 = np.asarray(y0, dtype=float).reshape(m.n_outputs)
        if not np.all(np.isfinite(y0)):
            raise ValueError("OnlineIdentifier.reset: the initial outputs must be finite")
        self._set_state(m._new_state(y0, None if a0 is None else np.asarray(a0, dtype=float).reshape(m.n_aux)))
        if u0 is not None:
            self._st["hu"][:] = np.asarray(u0, dtype=float)
        self._has_prev = False

    def step(self, u_k, y_meas, fresh=None, a_meas=None, adapt: bool = True, sensitivity: bool = True) -> np.ndarray:
        """One sample: returns ŷ(k+1) (n_outputs,); with ``sensitivity`` (default) also computes
        dŷ(k+1)/du(k) for :meth:`sensitivity` (skip it when nobody reads it: it costs more than the step).

        ``y_meas``: the measured outputs at k (NaN where not measured); ``fresh`` (bool mask)
        marks which entries are new measurements (others are treated as not measured).
        ``a_meas``: measured aux states (e.g. θ), NaN where not measured.
        """
        m = self.model
        u = np.ascontiguousarray(u_k, dtype=np.float64)
        y = np.array(y_meas, dtype=np.float64)
        if u.shape != (m.n_inputs,) or y.shape != (m.n_outputs,):
            raise ValueError(f"OnlineIdentifier.step: expected u ({m.n_inputs},) {m.input_names} and y ({m.n_outputs},) "
                             f"{m.output_names}, got {u.shape} and {y.shape}")
        if fresh is not None:
            y[~np.asarray(fresh, dtype=bool)] = np.nan
        a = self._nan_a if a_meas is None else np.ascontiguousarray(a_meas, dtype=np.float64)
        fl = self._flags
        fl[0] = self._has_prev
        fl[1] = adapt
        fl[3] = bool(sensitivity)
        self.guard_count += K.packed_step(self._IB, self._PB, self._SB, u, y, a, fl, m.margin, m.dt)
        self._has_prev = True
        self.steps += 1
        return self._st["pred"].copy()

    def sensitivity(self) -> np.ndarray:
        """dŷ(k+1)/du(k) at the last step, (n_outputs, n_inputs), raw (SI) units."""
        return self._st["sens"].copy()

    # ------------------------------------------------------------------ prediction API
    # Everything below predicts from the current run state without learning and without changing
    # it (a work copy of the state is rolled forward): what ``step`` would return, and its
    # derivatives, for the whole model (linear backbone + residual HNFN, clips and guards).
    # ``y_meas``/``a_meas`` are the measurements at k (NaN or None = not measured: the model's
    # own values are fed back, as in ``step``).

    @property
    def has_state(self) -> bool:
        """True once ``step`` has run since the last ``reset`` (a prediction of the current sample exists)."""
        return bool(self._has_prev)

    @property
    def step_limit(self) -> float:
        """Largest fraction of a one-step prediction error one on-line learning step may remove
        per sub-model (the convergence guard's bound, 2 × ``margin`` of the model; guarded models
        only). The paper's guard uses 1.0; a controller that predicts many samples ahead may ask
        for less, so the model adapts on a time scale longer than its horizon."""
        return 2.0 * self.model.margin

    @step_limit.setter
    def step_limit(self, value: float) -> None:
        v = float(value)
        if not 0.0 < v <= 2.0:
            raise ValueError(f"OnlineIdentifier.step_limit: expected a fraction in (0, 2], got {value}")
        self.model.margin = 0.5 * v

    def _meas(self, y_meas, a_meas) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        y = np.full(m.n_outputs, np.nan) if y_meas is None else np.ascontiguousarray(y_meas, dtype=np.float64).reshape(m.n_outputs)
        a = np.full(m.n_aux, np.nan) if (a_meas is None or not m.n_aux) else np.ascontiguousarray(a_meas, dtype=np.float64).reshape(m.n_aux)
        return y, a

    def _peek_flags(self) -> tuple[np.ndarray, np.ndarray]:
        f0 = self._flags.copy()
        f0[0], f0[1], f0[3] = int(self._has_prev), 0, 1
        f1 = self._flags.copy()
        f1[0], f1[1], f1[3] = 1, 0, 0
        return f0, f1

    def rollout(self, u, y_meas=None, a_meas=None) -> tuple[np.ndarray, np.ndarray]:
        """ŷ(k+1..k+H) (H, n_outputs) under the inputs ``u`` (H, n_inputs) at k..k+H−1, the
        measurement at k fed back first (free run after it), and dŷ(k+1)/du(k) (n_outputs, n_inputs)."""
        m = self.model
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != m.n_inputs:
            raise ValueError(f"OnlineIdentifier.rollout: u must be (H, {m.n_inputs}) for inputs {m.input_names}, got {u.shape}")
        y, a = self._meas(y_meas, a_meas)
        f0, f1 = self._peek_flags()
        pred = np.empty((u.shape[0], m.n_outputs))
        sens = np.empty((m.n_outputs, m.n_inputs))
        K.packed_rollout(self._IB, self._PB, self._SB, self._SBw, f0, f1, m.margin, m.dt, u, y, a, self._off["pred"],
                         self._off["sens"], pred, sens)
        return pred, sens

    def snapshot(self) -> tuple[np.ndarray, bool]:
        """A copy of the run state as it is now (before the next ``step``), for :meth:`rollout_from`."""
        return self._SB.copy(), bool(self._has_prev)

    def rollout_from(self, state: tuple[np.ndarray, bool], u, y_meas=None, a_meas=None) -> np.ndarray:
        """ŷ (H, n_outputs) of :meth:`rollout` from a state saved by :meth:`snapshot` (the
        measurement at that sample fed back first), with the model's current parameters; the
        running state is not changed."""
        m = self.model
        SB0, has_prev = state
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != m.n_inputs or SB0.shape != self._SB.shape:
            raise ValueError(f"OnlineIdentifier.rollout_from: u must be (H, {m.n_inputs}) and the state one of snapshot()")
        y, a = self._meas(y_meas, a_meas)
        f0, f1 = self._peek_flags()
        f0[0] = int(has_prev)
        pred = np.empty((u.shape[0], m.n_outputs))
        K.packed_rollout(self._IB, self._PB, SB0, self._SBw, f0, f1, m.margin, m.dt, u, y, a, self._off["pred"],
                         self._off["sens"], pred, np.empty((m.n_outputs, m.n_inputs)))
        return pred

    def predict_next(self, u_k, y_meas=None, a_meas=None) -> tuple[np.ndarray, np.ndarray]:
        """ŷ(k+1) (n_outputs,) that ``step(u_k, y_meas, a_meas=a_meas)`` would return, and its
        input Jacobian dŷ(k+1)/du(k) (n_outputs, n_inputs), raw units; the state is not changed."""
        pred, sens = self.rollout(np.asarray(u_k, dtype=np.float64).reshape(1, -1), y_meas, a_meas)
        return pred[0], sens

    def responses(self, u, h, held: bool = False, y_meas=None, a_meas=None, G: np.ndarray | None = None,
                  which: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The rollout of :meth:`rollout` and its responses G (H, n_outputs, n_inputs) to each input:
        with ``held`` False G[j, :, i] = ∂ŷ(k+j+1)/∂u_i(k) (G[0] analytic, later rows one-sided
        differences with step ``h[i]``), with ``held`` True the response to u_i moved by h_i over
        the whole horizon. With ``G`` and ``which`` (bool per input) only those columns are
        recomputed, the others kept (in place)."""
        m = self.model
        u = np.ascontiguousarray(u, dtype=np.float64)
        H = u.shape[0]
        y, a = self._meas(y_meas, a_meas)
        f0, f1 = self._peek_flags()
        pred = np.empty((H, m.n_outputs))
        sens = np.empty((m.n_outputs, m.n_inputs))
        if G is None:
            G = np.zeros((H, m.n_outputs, m.n_inputs))
        if which is None:
            which = np.ones(m.n_inputs, dtype=np.bool_)
        K.packed_responses(self._IB, self._PB, self._SB, self._SBw, f0, f1, m.margin, m.dt, u, y, a, self._off["pred"],
                           self._off["sens"], np.ascontiguousarray(h, dtype=np.float64), bool(held), np.asarray(which, dtype=np.bool_),
                           pred, sens, G, np.empty((H, m.n_outputs)), np.empty_like(u))
        return pred, G

    # parameters: per sub-model (identifier output order) the backbone [lin0, one coefficient
    # per regressor], then the residual HNFN's consequents W (4N × R, row-major), centres c and
    # widths σ (R × N each); on-line learning adapts W, c, σ
    def _param_blocks(self):
        m = self.model
        out = []
        for j, sm in enumerate(m.submodels):
            _, N, R, _, ro, co, wo, nh = (int(v) for v in m._SI[j])
            out.append((j, sm, N, R, ro, co, wo, nh))
        return out

    def parameter_names(self) -> list[str]:
        """Names of the entries of :meth:`parameter_vector` (``"q:lin:M"``, ``"q:W[3,0]"``, ``"q:c[0,1]"``, ...)."""
        names = []
        for j, sm, N, R, ro, co, wo, nh in self._param_blocks():
            o = sm.output
            names += [f"{o}:lin:1"] + [f"{o}:lin:{r}" for r in sm.regressors]
            names += [f"{o}:W[{a},{b}]" for a in range(4 * nh) for b in range(R)]
            names += [f"{o}:c[{a},{b}]" for a in range(R) for b in range(nh)]
            names += [f"{o}:sigma[{a},{b}]" for a in range(R) for b in range(nh)]
        return names

    @staticmethod
    def _block_size(N: int, R: int, nh: int) -> int:
        """Parameters of one sub-model: intercept, N backbone coefficients, the HNFN's W (4 nh × R), c and σ (R × nh)."""
        return 1 + N + 4 * nh * R + 2 * R * nh

    def parameter_vector(self) -> np.ndarray:
        """The model's parameters as one vector (a copy; order of :meth:`parameter_names`)."""
        m = self.model
        parts = []
        for j, sm, N, R, ro, co, wo, nh in self._param_blocks():
            parts += [m._SF[j, K.SF_LIN0:K.SF_LIN0 + 1], m._RF[ro:ro + N, K.RF_LIN], m._wf[wo:wo + 4 * nh * R], m._cf[co:co + R * nh], m._sf[co:co + R * nh]]
        return np.concatenate(parts)

    def set_parameter_vector(self, theta) -> None:
        """Write a parameter vector (order of :meth:`parameter_names`) into the running model."""
        m = self.model
        theta = np.asarray(theta, dtype=float).ravel()
        n = sum(self._block_size(N, R, nh) for _, _, N, R, _, _, _, nh in self._param_blocks())
        if theta.shape != (n,) or not np.all(np.isfinite(theta)):
            raise ValueError(f"OnlineIdentifier.set_parameter_vector: expected {n} finite values, got {theta.shape}")
        o = 0
        for j, sm, N, R, ro, co, wo, nh in self._param_blocks():
            m._SF[j, K.SF_LIN0] = theta[o]
            m._RF[ro:ro + N, K.RF_LIN] = theta[o + 1:o + 1 + N]
            o += 1 + N
            m._wf[wo:wo + 4 * nh * R] = theta[o:o + 4 * nh * R]
            o += 4 * nh * R
            m._cf[co:co + R * nh] = theta[o:o + R * nh]
            o += R * nh
            m._sf[co:co + R * nh] = theta[o:o + R * nh]
            o += R * nh

    def parameter_jacobian(self, u_k, y_meas=None, a_meas=None) -> np.ndarray:
        """dŷ(k+1)/dθ (n_outputs, n_parameters) of :meth:`predict_next` at the same point, θ =
        :meth:`parameter_vector`: the backbone's coefficients (the raw regressors), the HNFN's
        consequents, centres and widths (its parameter gradient × its output scale); zero for
        a sub-model whose prediction the guard y_clip holds."""
        from hnfn_auv.hnfn.kernels import param_gradient_r

        m = self.model
        pred, _ = self.predict_next(u_k, y_meas, a_meas)  # leaves the advanced state in the work copy
        L, ny, nu = m.max_lag + 1, m.n_outputs, m.n_inputs
        W = self._SBw
        hy = W[self._off["hy"]:self._off["hy"] + L * ny].reshape(L, ny)
        hu = W[self._off["hu"]:self._off["hu"] + L * nu].reshape(L, nu)
        aux = W[self._off["aux"]:self._off["aux"] + m.n_aux]
        xprev = W[self._off["xprev"]:self._off["xprev"] + self._st["xprev"].size].reshape(self._st["xprev"].shape)
        blocks = self._param_blocks()
        n = sum(self._block_size(N, R, nh) for _, _, N, R, _, _, _, nh in blocks)
        Jp = np.zeros((ny, n))
        o = 0
        for j, sm, N, R, ro, co, wo, nh in blocks:
            out = int(m._SI[j, 0])
            size = self._block_size(N, R, nh)
            v, xs, ins = np.empty(N), np.empty(N), np.empty(N)  # v: the N regressor values the backbone reads
            K.sub_regressors(m._SI, m._SF, m._RI, m._RF, j, hy, hu, aux, xs, ins, v)
            if not _y_clipped(m, j, pred[out]):
                x = np.ascontiguousarray(xprev[j, :nh])
                c = m._cf[co:co + R * nh].reshape(R, nh)
                s = m._sf[co:co + R * nh].reshape(R, nh)
                Wm = m._wf[wo:wo + 4 * nh * R].reshape(4 * nh, R)
                gW, gc, gs = np.empty((4 * nh, R)), np.empty((R, nh)), np.empty((R, nh))
                param_gradient_r(x, c, s, Wm, R, float(m._SF[j, K.SF_EPS]), float(m._SF[j, K.SF_FREQ]), gW, gc, gs)
                d = np.empty(nh)  # how far each HNFN regressor lies beyond the clip (the kernels' own formula)
                if K.edge_distance(m._SF, m._RF, j, ro, nh, xs, v, ins, d):
                    # the continued residual H(x_c) + d·∇H(x_c): its parameter gradient adds the
                    # derivative of ∂H/∂θ along d (a central difference, as ``kernels.edge_curvature``)
                    t = 1e-4 / float(np.max(np.abs(d)))
                    g2 = [(np.empty((4 * nh, R)), np.empty((R, nh)), np.empty((R, nh))) for _ in range(2)]
                    for sg, (a1, a2, a3) in zip((1.0, -1.0), g2):
                        param_gradient_r(np.ascontiguousarray(x + sg * t * d), c, s, Wm, R, float(m._SF[j, K.SF_EPS]),
                                         float(m._SF[j, K.SF_FREQ]), a1, a2, a3)
                    gW = gW + (g2[0][0] - g2[1][0]) / (2 * t)
                    gc = gc + (g2[0][1] - g2[1][1]) / (2 * t)
                    gs = gs + (g2[0][2] - g2[1][2]) / (2 * t)
                ysc = float(m._SF[j, K.SF_Y_SCALE])
                Jp[out, o] = 1.0
                Jp[out, o + 1:o + 1 + N] = v
                q = o + 1 + N
                Jp[out, q:q + 4 * nh * R] = ysc * gW.ravel()
                Jp[out, q + 4 * nh * R:q + 4 * nh * R + R * nh] = ysc * gc.ravel()
                Jp[out, q + 4 * nh * R + R * nh:o + size] = ysc * gs.ravel()
            o += size
        return Jp

    @property
    def prediction(self) -> np.ndarray:
        return self._st["pred"].copy()

    def save(self, path) -> Path:
        """The whole identifier (adapted parameters) as JSON."""
        return self.model.save(path)

    @classmethod
    def load(cls, path) -> "OnlineIdentifier":
        return cls(CoupledIdentifier.load(path))
