"""The AUV identification set-up: the six sub-models of the paper, data from the plant.

Sub-models (the paper's §3.3, Fig. 6; docs/identification.md), each predicting its velocity one sample ahead:

====== ============================ ==========================================
output paper inputs                  extended set [choice]
====== ============================ ==========================================
u      X, r̃, q̃, ũ                   same
v      ũ, r̃, ṽ                      same
w      ũ, q̃, w̃                      same
p      p̃                            p̃, φ̃   (roll restoring moment z_G W sin φ)
q      M, q̃                         M, q̃, θ̃ (pitch restoring moment z_G W sin θ)
r      N, r̃                         same
====== ============================ ==========================================

φ̃ and θ̃ are measured attitude angles (IMU) between which the model integrates p̃ and q̃
(small-angle kinematics; an approximation the data decide on). The on-line learning rates
default to the paper's Table 4 (η_w, η_c; the paper gives no rate for the widths, ours is 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from hnfn_auv.ident.identifier import (LAG_RANGE, RESIDUAL_CANDIDATES, CoupledIdentifier, SubModelSpec, lagged_regressors, physics_terms,
                                       select_lags)
from hnfn_auv.ident.metrics import NU_NAMES

__all__ = [
    "AUV_INPUTS",
    "SEED_INPUT_SET",
    "PAPER_INPUT_SET",
    "resolve_input_set_name",
    "BACKBONE_Y_CLIP",
    "BACKBONE_X_CLIP",
    "EXTENDED_INPUT_SET",
    "INPUT_SETS",
    "TABLE4_RATES",
    "DEFAULT_HNFN",
    "AUVRecord",
    "auv_identifier",
    "fit_auv_identifier",
    "arx_baseline",
    "AUV_CV_TRAIN",
    "AUV_PRODUCTS",
    "simulate_auv_record",
    "default_n_s",
]

AUV_INPUTS = ("X", "M", "N")
SEED_INPUT_SET: dict[str, tuple[str, ...]] = {
    "u": ("X", "r", "q", "u"),
    "v": ("u", "r", "v"),
    "w": ("u", "q", "w"),
    "p": ("p",),
    "q": ("M", "q"),
    "r": ("N", "r"),
}
EXTENDED_INPUT_SET: dict[str, tuple[str, ...]] = {
    "u": ("X", "r", "q", "u", "X@1", "u@1"),
    "v": ("u", "r", "v", "r@1", "v@1"),
    "w": ("u", "q", "w", "q@1", "w@1"),
    "p": ("p", "phi", "p@1"),
    "q": ("M", "q", "theta", "M@1", "q@1"),
    "r": ("N", "r", "N@1", "r@1"),
}
PAPER_INPUT_SET = SEED_INPUT_SET
# "paper" (backbone family, ours): the paper's input set as the residual HNFN's premises, on a
# linear backbone over every measured signal (X, M, N and the six velocities at lags 0..n−1, the
# ARX(n, n) regressors), so the family contains ARX(n, n). "paper-regressors": the paper's input
# set alone, in the backbone and the HNFN (the paper's structure; it cannot contain ARX).
# Without the backbone (the paper's HNFN alone) "paper" is the paper's regressors exactly.
INPUT_SETS = {"paper": PAPER_INPUT_SET, "paper-regressors": PAPER_INPUT_SET, "extended": EXTENDED_INPUT_SET}
# "seed" was the old name of the paper's input set; still accepted, with a DeprecationWarning.
DEPRECATED_INPUT_SET_NAMES = {"seed": "paper"}
# Prediction guard of the backbone family: ±3 (normalised) around the training range of the
# output, i.e. the range widened by its full width on each side; a divergence guard, not a
# limit the linear backbone meets in normal use (reported when it acts) [choice].
BACKBONE_Y_CLIP = 3.0
# The residual HNFN of the backbone family sees its regressors clipped to the training range
# (normalised ±1): outside the data it is held at its boundary value and only the linear
# backbone extrapolates (a nonlinear correction is trusted only where there was data) [choice].
BACKBONE_X_CLIP = 1.0
AUX = {"phi": "p", "theta": "q"}
# The attitude in the backbone family: roll and pitch propagated by the Euler-angle kinematics from
# the model's own p̃, q̃, r̃ (between measurements; in free run from the first sample on), entering
# the sub-models only through the bounded restoring terms of Fossen's g(η) (W − B and the moments of
# r_G W − r_B B multiply exactly these) [choice: first principles, and measured on data sets 1 and 2
# before any validation number (docs/benchmarks.md): φ integrated from p̃ alone is 4.1° RMS off on
# set 2 (φ's own spread is 0.29°: the yaw rate's r tan θ term dominates φ̇ at this pitch), by the
# kinematics 0.014°; a linear term in an integrated angle has no bound, these do]
RESTORING = ("sin(phi)cos(theta)", "sin(theta)", "cos(phi)cos(theta)")

# the paper's Table 4: (eta_w, eta_c) per sub-model
TABLE4_RATES: dict[str, tuple[float, float]] = {
    "u": (0.009, 0.1), "v": (0.009, 0.1), "w": (0.009, 0.1), "p": (0.03, 0.05), "q": (0.45, 0.3), "r": (0.1, 0.05),
}

# The six-sub-model identifier's blocked cross-validation without the simulation-error training of
# its candidates [choice: time budget, measured 2026-12-16 on our plant (docs/benchmarks.md): with
# it the three input sets' nominal fits cost 19 / 28 / 74 s CPU instead of 6 / 7 / 22 s, so
# identify_paper() (six fits) could not stay within 90 s, and it changed no choice: no trained
# candidate was admissible]. ``fit_auv_identifier(..., train=True)`` turns it on.
AUV_CV_TRAIN = False
# The product backbones (the velocities' products at lag 0, forward-selected per sub-model) compete
# in the six-sub-model identifier's cross-validation as in the log identifier's [choice: first
# principles: Fossen's Coriolis/centripetal C(ν)ν and quadratic damping |ν|ν are exactly such
# products, and the roll channel, which no input drives, is forced through them (u·r, v·w, ...);
# decided before any validation number, the CV's every-fold admissibility decides per fit].
AUV_PRODUCTS = True
# The greedy search of the six-sub-model identifier's cross-validation also explores a path of
# inadmissible steps and sweeps the six sub-models twice (``crossval.select_cv(explore=True)``)
# [choice: the sub-models feed each other in free run — measured on data sets 1 and 2 only, the
# roll sub-model with the restoring term lowers its CV error 3.6× but moves sway by 7 %, which the
# sway sub-model can only answer once roll has changed; the choice stays the best admissible]
AUV_CV_EXPLORE = True

# off-line HNFN settings of every sub-model [choice]: at most five rules as in the paper.
DEFAULT_HNFN: dict = {
    "max_rules": 5,
    "epochs": 30,
    "de": {"pop_size": 10, "generations": 8},
    "random_state": 0,
}
# candidate structure settings, one picked per sub-model by its one-step RMSE on data set 2
HNFN_CANDIDATES: tuple[dict, ...] = (
    {"entropy_threshold": 0.1, "sigma_init": 0.4, "epochs": 0},
    {"entropy_threshold": 0.2, "sigma_init": 0.8, "epochs": 0},
    {"entropy_threshold": 0.1, "sigma_init": 0.4, "learning_rates": (0.005, 0.001, 0.001)},
)


def auv_identifier(input_set: str | Mapping[str, Sequence[str]] = "paper", dt: float = 0.1, *, hnfn: Mapping | None = None,
                   rates: Mapping[str, tuple[float, float]] | None = None, eta_sigma: float = 0.0, increment: bool = True,
                   hnfn_per_output: Mapping[str, Mapping] | None = None, candidates: bool = True,
                   backbone: bool = True, lags: int = 1, physics: bool = False,
                   products: Sequence[str] = (), attitude: bool | None = None) -> CoupledIdentifier:
    """The six-sub-model identifier (unfitted) for inputs (X, M, N) and outputs (u, v, w, p, q, r).

    ``input_set``: ``"paper"``, ``"paper-regressors"``, ``"extended"`` (ours) or a mapping. With
    the backbone, ``"paper"`` is the paper's §3.3 regressors as the residual HNFN's premises on a
    linear backbone over all measured signals (the ARX regressors; ours: it contains ARX) and
    ``"paper-regressors"`` the paper's regressors alone (the paper's structure); without the
    backbone both are the paper's HNFN on its regressors.
    ``backbone`` (default): each sub-model is a linear model of its regressors plus an HNFN on the
    residual, selected on data set 2 in free run (``CoupledIdentifier._fit_backbone``);
    ``backbone=False`` is the paper's HNFN alone (one-step selection and DE).
    ``lags`` (backbone family): every regressor at lags 0..lags−1. The backbone family's
    extended set is the ARX regressors (all inputs and velocities) plus φ̃, θ̃, so at every lag it
    contains ARX(lags, lags); with ``backbone=False`` it is ``EXTENDED_INPUT_SET``.
    ``physics``: every sub-model also reads the products of the velocities it feeds back at
    lag 0 (``identifier.physics_terms``: ν_a ν_b and |ν_a| ν_a, Fossen's Coriolis and quadratic
    damping terms), in the backbone and in the residual HNFN.
    ``attitude`` (backbone family, ``"paper"`` and ``"extended"``): the restoring terms
    ``RESTORING`` of φ̃, θ̃ (propagated by the Euler kinematics, ``kinematics="euler"``) in every
    sub-model's backbone (for ``"paper"`` outside the HNFN's premises), default off: like product
    terms they enter a fit only where a selection gives them a coefficient, which
    :func:`fit_auv_identifier`'s product family does per sub-model (a plain ``fit`` keeps them at 0
    unless its set-2 product ridge step takes them); ``"extended-noaux"`` is ``"extended"``.
    ``products`` (backbone family): further product regressors of every sub-model's backbone
    (``frols.product_pool`` names, at lag 0; coefficients 0 until the selection gives them one).
    Use :func:`fit_auv_identifier` to choose the lags (blocked cross-validation over the estimation records).
    """
    input_set = resolve_input_set_name(input_set)
    premises = None
    if isinstance(input_set, str):
        if input_set not in INPUT_SETS and not (backbone and input_set == "extended-noaux"):
            raise ValueError(f"input set: expected one of {sorted(INPUT_SETS)} or a mapping, got {input_set!r}")
        regs = INPUT_SETS.get(input_set, {})
        if backbone and input_set == "extended-noaux":
            input_set, attitude = "extended", False
        if attitude and not (backbone and input_set in ("paper", "extended")):
            raise ValueError("attitude: the restoring terms are part of the backbone family's 'paper' and 'extended' sets only")
        if backbone and input_set in ("paper", "extended"):
            attitude = bool(attitude)
            regs = {o: AUV_INPUTS + NU_NAMES for o in NU_NAMES}
        if backbone and input_set == "paper":
            # the paper's regressors are the HNFN's premises; the backbone reads every measured signal
            premises = {o: PAPER_INPUT_SET[o] for o in NU_NAMES}
    else:
        regs = {k: tuple(v) for k, v in input_set.items()}
    if int(lags) < 1:
        raise ValueError(f"lags must be >= 1, got {lags}")
    if int(lags) > 1:
        regs = {o: lagged_regressors(r, int(lags), unlagged=tuple(AUX)) for o, r in regs.items()}
    if attitude:  # (backbone-only terms: after the others)
        regs = {o: tuple(r) + RESTORING for o, r in regs.items()}
    if physics:
        regs = {o: tuple(r) + physics_terms([v for v in NU_NAMES if v in r]) for o, r in regs.items()}
    if products:
        if not backbone:
            raise ValueError("products: product regressors need the backbone family (backbone=True)")
        regs = {o: tuple(r) + tuple(p for p in products if p not in r) for o, r in regs.items()}
    rates = {**TABLE4_RATES, **dict(rates or {})}
    if premises is not None:  # (a lagged premise exists only from lags 2 on)
        premises = {o: tuple(r for r in premises[o] if r in regs[o]) for o in NU_NAMES}
    subs = [SubModelSpec(o, regs[o], increment, rates[o][0], rates[o][1], eta_sigma, None if premises is None else premises[o])
            for o in NU_NAMES]
    used_aux = {a for r in regs.values() for a in r if a in AUX}
    euler = any(t in r for r in regs.values() for t in RESTORING)
    aux = {a: AUX[a] for a in ("phi", "theta") if a in used_aux or euler}
    return CoupledIdentifier(AUV_INPUTS, NU_NAMES, subs, dt, aux=aux, hnfn={**DEFAULT_HNFN, **dict(hnfn or {})},
                             hnfn_per_output=hnfn_per_output,
                             hnfn_candidates=(RESIDUAL_CANDIDATES if backbone else HNFN_CANDIDATES) if candidates else None,
                             backbone=backbone, y_clip=BACKBONE_Y_CLIP if backbone else None,
                             x_clip=BACKBONE_X_CLIP if backbone else 1.5, kinematics="euler" if euler else None)


def fit_auv_identifier(input_set, rec1, rec2, dt: float = 0.1, *, hnfn: Mapping | None = None, candidates: bool = True,
                       backbone: bool = True, lags: Sequence[int] = LAG_RANGE, progress=None, physics: bool = False,
                       train: bool | None = None, products: bool | None = None) -> CoupledIdentifier:
    """Fit the six-sub-model identifier on the estimation records ``rec1`` + ``rec2`` (data sets 1
    and 2: separate experiments, never joined) with every choice made on them, never on validation.

    Backbone family (default): the log identifier's rule, :func:`~hnfn_auv.ident.crossval.select_cv`
    (docs/identification.md, "The six sub-models"): every estimation record is cut into
    ``CV_FOLDS`` equal contiguous blocks, fold k holds block k of every record out; lags over
    ``lags`` (the ARX order range), residual HNFN per sub-model and simulation-error training
    (models without aux states) chosen by the free-run CV score from a common measured start;
    the reference is ARX(n, n) with n chosen by the same CV (1-SE rule), a candidate admissible
    only within 1 % of it on every output in every fold; the chosen structure is refitted on the
    whole estimation records. The ARX baseline of this model is ``model.arx_reference_`` (its
    orders) fitted on the same records (:func:`arx_baseline`). ``train`` (default
    ``AUV_CV_TRAIN``, off): the simulation-error training of the candidates inside the selection.
    ``"paper-regressors"`` (the paper's structure) cannot contain ARX: its reference is its own
    pure backbone (the paper's regressors in a linear model), so its choice is within the paper's
    structure. ``"extended"``: the ARX regressors with φ̃, θ̃ and without them compete; the
    reference is chosen among the variants without (exactly ARX(n, n)).
    ``products`` (default ``AUV_PRODUCTS``, on; ``"paper"`` and ``"extended"`` only): the product
    backbones compete in the same cross-validation as for a log (``crossval.select_cv``'s
    product family: the backbone's ARX regressors plus the first 1..3 products of the velocities
    (``frols.product_pool``: Coriolis, centripetal and quadratic-damping terms of Fossen's
    equations) taken by forward selection per sub-model, under the same every-fold admissibility);
    the variants with φ̃, θ̃ get none.
    ``physics=True`` (opt-in product regressors) keeps the single hold-out of data set 2
    (:func:`~hnfn_auv.ident.identifier.select_lags`), as ``identify_log`` does.
    Otherwise (``backbone=False``) the paper's HNFN alone, fitted on set 1 and selected on set 2.
    ``rec1``/``rec2``: :class:`AUVRecord` or lists of them (several experiments).
    """
    from hnfn_auv.ident.crossval import CV_FOLDS, select_cv

    from hnfn_auv.ident.frols import product_pool

    train = AUV_CV_TRAIN if train is None else bool(train)
    products = AUV_PRODUCTS if products is None else bool(products)

    r1 = list(rec1) if isinstance(rec1, (list, tuple)) else [rec1]
    r2 = list(rec2) if isinstance(rec2, (list, tuple)) else [rec2]
    U1, Y1, U2, Y2 = [r.tau for r in r1], [r.nu_meas for r in r1], [r.tau for r in r2], [r.nu_meas for r in r2]
    name = resolve_input_set_name(input_set)
    paired = backbone and name in ("paper", "extended")

    def make(k, products=(), attitude=None):
        if paired:
            return auv_identifier(name, dt, hnfn=hnfn, candidates=candidates, lags=k, physics=physics, products=products,
                                  attitude=attitude)
        return auv_identifier(input_set, dt, hnfn=hnfn, candidates=candidates, backbone=backbone, lags=k, physics=backbone and physics)

    if not backbone:
        m = make(1)
        return m.fit(U1, Y1, [aux_of(m, r) for r in r1], U2, Y2, [aux_of(m, r) for r in r2])
    keys = list(lags)
    if physics:
        A1, A2 = (lambda m: [aux_of(m, r) for r in r1]), (lambda m: [aux_of(m, r) for r in r2])
        model, _ = select_lags(make, U1, Y1, A1, U2, Y2, A2, keys, progress)
        return model
    # "paper" and "extended": the plain family (backbone + residual HNFN) on the ARX regressors;
    # the product family adds the attitude's restoring terms (``RESTORING``, the Euler kinematics)
    # and the velocities' products to every sub-model's candidate pool, taken by forward selection
    # per sub-model [choice: first principles (Fossen's g(η), C(ν)ν, |ν|ν); the cross-validation
    # decides per sub-model and the ARX option stays in every sub-model's options]
    pool = product_pool(NU_NAMES)  # products of the outputs only, as identify_log's
    def make_products(k):
        m = make(k, pool, attitude=True)
        m.option_lags = True  # each sub-model's linear part also at the lower lags (crossval.product_options)
        return m

    with_products = make_products if products and paired else None
    make_plain = (lambda k: make(k, attitude=False)) if paired else make
    recs = r1 + r2
    # each estimation record cut into CV_FOLDS equal blocks: its first CV_FOLDS − 1 as "set 1", the
    # last as "set 2" of select_cv (the folds are the same either way; no record is joined to another)
    cut = [int(round(r.t.size * (CV_FOLDS - 1) / CV_FOLDS)) for r in recs]
    Ua, Ya = [r.tau[:c] for r, c in zip(recs, cut)], [r.nu_meas[:c] for r, c in zip(recs, cut)]
    Ub, Yb = [r.tau[c:] for r, c in zip(recs, cut)], [r.nu_meas[c:] for r, c in zip(recs, cut)]
    model, _ = select_cv(make_plain, Ua, Ya, Ub, Yb, keys, progress, aux=lambda m: [aux_of(m, r) for r in recs],
                         train=train, products=with_products, explore=AUV_CV_EXPLORE)
    return model


def arx_baseline(model: CoupledIdentifier, rec1, rec2):
    """The ARX baseline of a model of :func:`fit_auv_identifier`: ARX(n, n) of the orders its
    selection chose (``model.arx_reference_``), fitted by least squares on the same estimation
    records (each on its own) as the model's final fit; with the single hold-out (``physics``,
    ``fitted_on`` absent) on data set 1."""
    from hnfn_auv.ident.crossval import reference_arx

    r1 = list(rec1) if isinstance(rec1, (list, tuple)) else [rec1]
    r2 = list(rec2) if isinstance(rec2, (list, tuple)) else [rec2]
    return reference_arx(model, [r.nu_meas for r in r1 + r2], [r.tau for r in r1 + r2], [r.nu_meas for r in r1], [r.tau for r in r1])


def resolve_input_set_name(input_set):
    """Map a deprecated input-set name ("seed") to its current one ("paper"), with a warning."""
    if isinstance(input_set, str) and input_set in DEPRECATED_INPUT_SET_NAMES:
        import warnings

        new = DEPRECATED_INPUT_SET_NAMES[input_set]
        warnings.warn(f"input set {input_set!r} is deprecated; use {new!r}", DeprecationWarning, stacklevel=3)
        return new
    return input_set


def default_n_s(dt: float) -> np.ndarray:
    """SSPM N_s per velocity channel = sensor period / sample time (the paper's §3.4 default)."""
    from hnfn_auv.vehicle.sensors import DEFAULT_PERIODS

    return np.array([max(1, int(round(DEFAULT_PERIODS[n] / dt))) for n in NU_NAMES], dtype=np.int64)


@dataclass
class AUVRecord:
    """One open-loop run sampled every ``dt``: truth and measurement (every sample)."""

    t: np.ndarray  # (n,)
    tau: np.ndarray  # (n, 3) command held over [t_k, t_k+1)
    nu: np.ndarray  # (n, 6) true body velocities at t_k
    att: np.ndarray  # (n, 2) true (phi, theta) at t_k
    nu_meas: np.ndarray  # (n, 6) measured (noisy if noise_pct > 0)
    att_meas: np.ndarray  # (n, 2)
    dt: float
    noise_pct: float = 0.0
    hydro_pct: float = 0.0


def simulate_auv_record(vehicle, tau: np.ndarray, dt: float, *, noise_pct: float = 0.0, seed: int = 0,
                        change_at: float | None = None, vehicle_after=None, noise_reference: np.ndarray | None = None) -> AUVRecord:
    """Run ``vehicle`` open loop under ``tau`` (n, 3) and measure every sample.

    ``noise_pct``: Gaussian sensor noise with std = that % of each channel's RMS in the
    noise-free run (docs/vehicle.md; ``noise_reference`` overrides the run used for the RMS).
    ``change_at``/``vehicle_after``: the plant switches to ``vehicle_after`` at that time (s).
    """
    from hnfn_auv.vehicle import SensorSuite, simulate_open_loop

    tau = np.ascontiguousarray(tau, dtype=float)
    n = tau.shape[0]
    if change_at is None:
        res = simulate_open_loop(vehicle, tau, n * dt, dt)
        X = np.hstack([res.eta, res.nu, res.u_actual])
    else:
        k_c = int(round(change_at / dt))
        if not 0 < k_c < n:
            raise ValueError(f"change_at = {change_at} s is outside the run (0, {n * dt}) s")
        r1 = simulate_open_loop(vehicle, tau[:k_c], k_c * dt, dt)
        r2 = simulate_open_loop(vehicle_after, tau[k_c:], (n - k_c) * dt, dt, eta0=r1.eta[-1], nu0=r1.nu[-1],
                                u_actual0=r1.u_actual[-1])
        X = np.vstack([np.hstack([r1.eta, r1.nu, r1.u_actual])[:-1], np.hstack([r2.eta, r2.nu, r2.u_actual])])
    X = X[:n]
    sensors = SensorSuite(periods=0.0, seed=seed)
    if noise_pct > 0:
        sensors = sensors.with_relative_noise(noise_pct, X if noise_reference is None else noise_reference)
    Ym = np.empty((n, 12))
    for k in range(n):
        Ym[k], _ = sensors.measure(k * dt, X[k])
    return AUVRecord(t=np.arange(n) * dt, tau=tau, nu=X[:, 6:12].copy(), att=X[:, 3:5].copy(), nu_meas=Ym[:, 6:12].copy(),
                     att_meas=Ym[:, 3:5].copy(), dt=dt, noise_pct=float(noise_pct), hydro_pct=0.0)


def aux_of(model: CoupledIdentifier, rec: AUVRecord) -> np.ndarray:
    """The aux measurements (phi, theta columns the model uses) of a record."""
    cols = {"phi": 0, "theta": 1}
    return np.ascontiguousarray(rec.att_meas[:, [cols[a] for a in model.aux]]) if model.aux else np.zeros((rec.t.size, 0))
