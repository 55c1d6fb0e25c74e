"""Blocked cross-validation over the estimation record: the selection rule of the log identifier.

One rule, fixed in code for every data set (docs/identification.md, "Selection by blocked
cross-validation"):

* **Folds.** The estimation part of every record (data set 1 followed by data set 2, contiguous)
  is cut into ``CV_FOLDS`` contiguous blocks: data set 1 into ``CV_FOLDS − 1`` equal blocks, data
  set 2 is the last block. Fold k holds block k of every record out; its training records are the
  pieces before and after the held block, each its own record (multi-experiment fitting: no
  regressor is ever built across a held block or a record boundary).
* **Candidates.** For every lag n (``LAG_RANGE``) the backbone (ARX(n, n) by least squares) and
  the residual HNFN candidates (``RESIDUAL_CANDIDATES`` × ``RESIDUAL_FEEDS``) are fitted in every
  fold on its training records. A candidate assigns one residual option (or none) to every
  sub-model; they are searched greedily output by output from the pure backbone. The
  ``CV_TRAIN_TOP`` best candidates as fitted and the best pure backbone also compete after a
  short training (Levenberg–Marquardt on windows of ``CV_WINDOWS`` samples, no acceptance test
  inside), and every candidate of the search also after **simulation-error training**
  (:func:`~hnfn_auv.ident.simerror.train_schedule`: Levenberg–Marquardt of the backbone and the
  residual's consequents jointly on windows that grow to the free run, ``TRAIN_STAGES``, with the
  stability guard), in every fold on its training records: the best pure backbone first, then
  the others feed by feed in turn, each feed's by CV score as fitted, within a fixed compute
  budget (``CV_TRAIN_BUDGET``; a long record's free-run stage trained on windows, about
  ``simerror.FREE_RUN_ROWS`` rows, and counted so). The ``CV_ANT_TOP`` best schedule-trained
  candidates with a residual also compete after the **antecedent stages**
  (``simerror.ANTECEDENT_STAGES``: centres and widths of the residual HNFN trained too,
  continued from each fold's schedule-trained model): a variant, chosen only by its CV score.
* **Product backbones** (with ``products``; ``identify_log`` always gives it). For every lag n a
  second family (n, ``PRODUCT_KEY``): in every fold, on its training records, the sub-models
  also carry the product terms of ``frols.product_pool`` (outputs × outputs, |y|y, the degree-3
  products of the outputs, cubes included; with the inputs also inputs × inputs, |u|u, outputs ×
  inputs; all at lag 0); forward selection by orthogonal least squares
  (``frols.forward_select``, the ARX regressors and the intercept forced in) orders them per
  sub-model, and the options of a sub-model are the linear backbone (ARX), linear + the first
  t = 1..``FROLS_MAX_TERMS`` terms, refitted by least squares and at the ridges of
  ``FROLS_RIDGES``, and the backbone with every term taken carrying each residual HNFN candidate
  fitted on its one-step residual (``product_options``). They enter the same greedy per-output
  search from ARX, under the same admissibility, the same score; the ``CV_PRODUCT_TRAIN_TOP``
  best product candidates with terms (as fitted) also compete after the whole simulation-error
  schedule (backbone coefficients of the terms taken and the consequents; terms left out stay
  out), outside ``CV_TRAIN_BUDGET``.
* **Score.** Free-run RMSE of every output on the held block, divided by the output's standard
  deviation over the whole estimation record; per fold the root mean square over the outputs;
  the CV score is the mean over the folds. Every candidate, whatever its lag, starts from the
  same measured first ``max(lags)`` samples of the held block and is scored from the next one
  on (a common start: a model of higher lag gets no more measured history, and no prediction
  made from an incomplete history is scored).
* **The ARX baseline and reference** is ARX(n, n) = the pure backbone of lag n, n chosen by the
  same CV score with the 1-SE rule: the lowest order whose paired per-fold difference to the
  best order has a mean within one standard error (orders are nested, so "lowest" is the
  simplest). ``identify_log`` compares the HNFN with exactly this model.
* **Never worse than ARX, in CV form** (:func:`admissible_errors`). A candidate is admissible
  only if, **in every fold and on every output**, its held-block error is at most
  (1 + ``SELECTION_TOLERANCE``) × the reference's. The reference itself is admissible, so the
  worst case is ARX. [choice, measured 2026-12-16: a paired test per output over the folds
  (no fold more than 5 % worse, the mean log-ratio — or the mean plus one standard error —
  within 1 %) admits the candidates that win on average despite one fold, and lost the KVLCC2
  zig-zag's r by 20 % (11 % with the standard error) on validation through the v it improved;
  docs/benchmarks.md, "Identification: a paired per-output admissibility, measured and not kept"]
* **Shrunk toward ARX** (``SHRINK``, ``CV_SHRINK``). The refused candidates of the reference's
  structure (its lag, plain or product family; inputs not held) whose CV score is below the best
  admissible one's — the lowest first, within ``CV_SHRINK_BUDGET``, forms with equal held-block errors once — also
  compete blended with the pure backbone, per sub-model θ = θ_ARX + α (θ − θ_ARX) and the residual
  HNFN scaled by α (the same fold models: no refit, no training), α from ``SHRINK_ALPHAS`` chosen
  greedily sub-model by sub-model from α = 0 (the reference) under the same admissibility and
  score; a trained candidate by one α for every sub-model (``CV_SHRINK_JOINT``). α = 0 is the reference, α = 1 the candidate; the model class is unchanged.
  Only candidates within ``CV_SHRINK_BOUND`` (5 %) of the reference in every fold and output as
  they are: the shrink does not hide a larger loss.
* **Choice**: the admissible candidate with the lowest CV score (a tie keeps the clipped model,
  the inputs' linear continuation and the unshrunk candidate).
* **Final fit** (``CV_REFIT``): the chosen structure refitted on the whole estimation record
  of every experiment (sets 1 + 2, contiguous, each record on its own), with its simulation-
  error training if it was chosen trained; ``identify_log`` fits the ARX baseline on the same
  records. With ``refit=False`` the last fold's model (fitted on set 1) is returned.

Validation records are never seen. The opt-in physics family of ``identify_log(physics=True)``
keeps the single hold-out rule of :func:`~hnfn_auv.ident.identifier.select_lags`.
"""

from __future__ import annotations

import copy
import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from hnfn_auv.ident.identifier import (LAG_RANGE, LINEAR_RIDGE, RESIDUAL_FEEDS, SELECTION_LM_ITERATIONS, SELECTION_MODE, SELECTION_ROWS,
                                       SELECTION_TOLERANCE, _pooled, _ridge_solve, fit_candidates)
from hnfn_auv.ident.kernels import KIND_INPUT, RF_OFFSET, RF_SCALE, RI_IDX, RI_KIND, RI_LAG, SF_U_HOLD, SF_X_CLIP

__all__ = ["CV_FOLDS", "CV_TRAIN_TOP", "CV_WINDOWS", "CV_TRAIN_BUDGET", "CV_MIN_PIECE", "CV_REFIT", "CV_PRODUCT_TRAIN_TOP",
           "CV_ANT_PER_LAG", "CV_SHRINK_BOUND", "admissible_errors", "training_order", "blocked_folds", "select_cv", "reference_arx", "vetoes"]

CV_FOLDS = 4             # contiguous blocks of the estimation record [choice: with the default split the blocks are 25 % each, set 2 is one]
CV_TRAIN_TOP = 3         # candidates (by CV score as fitted) that also compete after the short training [choice: speed budget]
CV_WINDOWS: tuple = (10, 40)  # the short training: windows of these lengths, rows thinned, on each fold's training records
SHORT, SCHEDULE = 1, 2   # the two trainings in the selection: short (CV_WINDOWS), the whole schedule (simerror.TRAIN_STAGES)
# the whole schedule followed by the antecedent stages (simerror.ANTECEDENT_STAGES: centres and widths trained too)
ANTECEDENT = 3
CV_ANT_TOP = 2           # candidates with a residual that also compete after the antecedent stages (the best by CV score after the schedule, admissible first) [choice: speed budget]
# and beside them the best such candidate of every lag [choice: the antecedent stages move a
# residual's CV score more than anything before them (N–P 2, estimation data: lag 2's best 0.204 →
# 0.099), so the two best *before* them decide which lag can be chosen; measured 2026-12-16 on N–P 2
# with the local structure, the two best were both of lag 3 and lag 2 was never given the stages]
CV_ANT_PER_LAG = 1
_TRAINED_LABEL = {0: "", SHORT: " +short simulation-error", SCHEDULE: " +simulation-error",
                  ANTECEDENT: " +simulation-error +antecedents"}
# every candidate with a residual also competes *continued* beyond its training range: the same
# fold models (as fitted or as trained), with the residual HNFN's tangent plane at the edge of the
# range instead of its flat value there (``CoupledIdentifier.x_extrap``, ``kernels.edge_distance``);
# kind CONTINUED + t is kind t continued [choice: which is right beyond the data is an empirical
# question the held blocks answer where they leave their training folds' range (their edges do);
# where no held block leaves it the scores tie and the clipped model is kept]
CONTINUED = 10
CV_CONTINUED = True      # offer the continued forms (False: every residual flat beyond its range, as before 2026-12-16, 16 UTC)
_TRAINED_LABEL.update({CONTINUED + t: lab + " +continued" for t, lab in list(_TRAINED_LABEL.items())})
# every candidate of a model without aux states (the log identifier's, product families included)
# also competes with its *inputs held* at the edge of their training range: the same fold models
# (as fitted, trained or continued), flat beyond the data in every input instead of continuing
# linearly as ARX does (``CoupledIdentifier.u_hold``); kind HELD + t is kind t held [choice: which
# extrapolation in an input is right is, like the residual's, an empirical question that only the
# held blocks that leave their training folds' input range can answer; a tie keeps the linear
# continuation, so on records whose held blocks stay inside the range nothing changes]
HELD = 100
CV_HELD = True           # offer the input-held forms (False: every input continues linearly, as before)
_TRAINED_LABEL.update({HELD + t: lab + " +inputs held" for t, lab in list(_TRAINED_LABEL.items())})


# the refused candidates also compete *shrunk toward the linear model*: per sub-model j the fold
# model's backbone coefficients blended with the pure backbone's (ARX(n, n) of the candidate's
# lag, as fitted in the fold: at the reference's lag the reference itself), θ_j = θ_ARX + α_j ·
# (θ_j − θ_ARX), and its residual HNFN scaled by α_j (consequents and output offset: the residual
# is linear in them), α_j from ``SHRINK_ALPHAS``; the same fold models (no refit, no training), the
# model class unchanged (a blended backbone and a scaled residual are parameters of the same
# family: save/load, the derivatives and the on-line use stay as they are); kind SHRINK · code + t
# is kind t shrunk, code = Σ_j g_j · len(SHRINK_ALPHAS)^j with g_j the index of α_j (0: α = 1)
# [choice: shrinkage toward ARX chosen by the CV, the same for every data set: where a candidate
# hurts a fold its error grows with α², where it helps the gain is linear in α, so a small α can
# pass every fold and keep part of the gain; a tie keeps the unshrunk candidate]
SHRINK = 1000
SHRINK_ALPHAS: tuple = (1.0, 0.75, 0.5, 0.25, 0.0)
CV_SHRINK = True         # offer the shrunk forms (False: candidates as they are, as before)
# a trained candidate is shrunk by one α for every sub-model (False: per sub-model, greedy, as an
# as-fitted one) [choice: the schedule trains the sub-models together; measured 2026-12-16 after a
# validation run (not blind): per sub-model, the blind HSVA → MARIN check chose a trained u beside
# untrained v and r, 1.45 × ARX on u of the MARIN zig-zag; docs/benchmarks.md, "Shrunk toward ARX"]
CV_SHRINK_JOINT = True
# the refused candidates (CV score below the best admissible one's) are shrunk, the lowest CV score
# first, within this compute budget: held-block rows × sub-models of the shrunk forms' free runs,
# a candidate's greedy search counted at its most (4 forms per sub-model it changes) [choice: a
# compute budget, the same for every data set, as CV_TRAIN_BUDGET: a record of a few hundred
# samples shrinks every refused candidate, the 10 000-sample three-output speed log about two]
CV_SHRINK_BUDGET = 600_000
# a refused candidate is shrunk only if, as it is (α = 1), no fold and output is worse than the
# reference's by more than this (relative; the "never more than 5 % worse than ARX")
# [choice, 2026-12-16 (branch i10np4), from estimation data: the shrink trades a loss that falls
# as α² against a gain linear in α, but where the loss is a cross effect through the coupled free
# run (an output whose sub-model the candidate leaves unchanged, fed a changed one) it falls about
# linearly in α (KVLCC2's v products, r in fold 2: 1.042 → 1.033 → 1.023 → 1.012 at α 1 → ¼), so a
# small α hides the loss under the 1 % tolerance without trading it away; how large a loss the grid
# may hide is bounded by the promise itself: a candidate more than 5 % worse than ARX somewhere at full
# strength is not brought in by scaling. On KVLCC2 (estimation folds) the local residual structure's v
# candidates lose u by 5.09–5.60 % in fold 2 as fitted (their continued form also v by 45 % in fold 0)
# and were chosen at α ¼ (u 1.009 in fold 2); main's products (r 1.021 in fold 2) and the glider's w
# residual (pitch 1.019 in fold 1) stay offered; docs/benchmarks.md, "N–P 4 on main by the local
# residual structure"]
CV_SHRINK_BOUND = 0.05


def _shrink_code(trained) -> int:
    """The shrinkage code of a candidate's kind (0: not shrunk)."""
    return int(trained or 0) // SHRINK


def _base_kind(trained) -> int:
    """A candidate's kind without its shrinkage."""
    return int(trained or 0) % SHRINK


def _shrink_alphas(code: int, n_sub: int) -> np.ndarray:
    """The per-sub-model blend factors α of shrinkage ``code``."""
    G = len(SHRINK_ALPHAS)
    return np.array([SHRINK_ALPHAS[(code // G ** j) % G] for j in range(n_sub)])


def _shrink_code_of(g: Sequence[int]) -> int:
    """The shrinkage code of the per-sub-model grid indices ``g`` (into ``SHRINK_ALPHAS``)."""
    G = len(SHRINK_ALPHAS)
    return int(sum(int(v) * G ** j for j, v in enumerate(g)))


def _shrunk_copy(m, lin_ref: Sequence[np.ndarray], alphas: Sequence[float]):
    """A packed copy of identifier ``m`` shrunk toward the linear backbone ``lin_ref`` (per sub-model
    [intercept, coefficients], the same regressor layout): θ_j = θ_ref + α_j (θ_j − θ_ref), the
    residual HNFN of sub-model j scaled by α_j. α = 0 is the linear model, α = 1 is ``m``."""
    c = _variant_copy(m)
    for j, a in enumerate(alphas):
        a = float(a)
        if a == 1.0:
            continue
        ref = np.asarray(lin_ref[j], dtype=float)
        c.lin_[j] = ref + a * (np.asarray(c.lin_[j], dtype=float) - ref)
        h = copy.copy(c.models_[j])  # (its own object: sub-models may share one HNFN)
        h.weights_ = np.ascontiguousarray(a * np.asarray(h.weights_, dtype=float))
        h.y_offset_ = a * float(h.y_offset_)
        c.models_[j] = h
    c._pack()
    return c


def _kind_label(trained, n_sub: int) -> str:
    """The label of a candidate's kind (training, continuation, inputs held, shrinkage)."""
    code = _shrink_code(trained)
    shrunk = " +shrunk α " + "/".join(f"{a:g}" for a in _shrink_alphas(code, n_sub)) if code else ""
    return _TRAINED_LABEL[_base_kind(trained)] + shrunk


def _is_continued(trained) -> bool:
    """Whether a candidate's training kind is a continued form (kind ``CONTINUED`` + t, or its held form)."""
    return bool(trained) and trained % HELD >= CONTINUED


def _is_held(trained) -> bool:
    """Whether a candidate's training kind is an input-held form (kind ``HELD`` + t)."""
    return bool(trained) and _base_kind(trained) >= HELD


def _variant_copy(m):
    """A copy of the fitted identifier ``m`` for a variant of it that is only scored (continued,
    inputs held, shrunk; never trained in place): its own lists of sub-model HNFNs (each a shallow
    copy) and backbone coefficients (copied), the rest shared with ``m`` (the structure, read only:
    names, regressor tables, candidate lists; the HNFNs' arrays, which nothing changes in place —
    the simulation-error training replaces them, ``simerror._write_back``, and trains deep copies).
    Every packed array is rebuilt by ``_pack``, so the variant predicts as a deep copy would, to the
    last digit. [choice: speed, measured 2026-12-17 (docs/benchmarks.md, "identify faster, the same
    models"): the deep copies of the variants were thousands per selection, Python work that holds
    the GIL the folds' threads share]"""
    c = copy.copy(m)
    c.models_ = [copy.copy(h) for h in m.models_]
    c.lin_ = None if m.lin_ is None else [np.array(v, dtype=float) for v in m.lin_]
    return c


def _packed_copy(m, **attrs):
    """A packed copy of identifier ``m`` with ``attrs`` set (``x_extrap``, ``u_hold``; ``_variant_copy``)."""
    c = _variant_copy(m)
    for k, v in attrs.items():
        setattr(c, k, v)
    c._pack()
    return c


def _first_hold(m, U, SI, RI, RF) -> int:
    """The first step at which the input-held model ``m`` (packed layout ``SI, RI, RF``) may hold an
    input of ``U`` at its range (``kernels.sub_regressors``: an input among the HNFN's regressors
    beyond the range is held there), or ``len(U)`` if it never does. The inputs are measured, so
    this is known before the run; a small margin makes the step, if anything, early."""
    SF, n = m._SF, U.shape[0]
    k_first = n
    for j in range(SI.shape[0]):
        lim = SF[j, SF_X_CLIP]
        if not (lim > 0.0 and SF[j, SF_U_HOLD] != 0.0):
            continue
        ro, N = int(SI[j, 4]), int(SI[j, 7])
        rows = RI[ro:ro + N]
        inp = rows[:, RI_KIND] == KIND_INPUT  # (the sub-model's input regressors among the HNFN's, all at once)
        if not inp.any():
            continue
        idx, lag = rows[inp, RI_IDX], rows[inp, RI_LAG]
        c, sc = RF[ro:ro + N, RF_OFFSET][inp], RF[ro:ro + N, RF_SCALE][inp]
        hi, lo = c + lim * sc, c - lim * sc
        tol = 1e-9 * (np.abs(hi) + np.abs(lo) + 1.0)
        if np.any((lag > 0) & ~((lo + tol < 0.0) & (0.0 < hi - tol))):  # the input history starts at 0
            return 0
        V = U[:, idx]
        out = (V >= hi - tol) | (V <= lo + tol)
        hit = out.any(axis=0)
        if hit.any():
            k_first = min(k_first, int(np.min(np.argmax(out, axis=0)[hit] + lag[hit])))  # U[k] is read at step k + lag
    return k_first


def _free_runs_with_held(m, mh, recs, n_initial):
    """The free runs of ``m`` and of its input-held form ``mh`` (``_packed_copy(m, u_hold=True)``) on
    ``recs`` from the common start ``n_initial``, equal bit for bit to ``m.predict(u, y, a,
    "free_run", n_initial=n_initial)`` and ``mh``'s: the two models compute the same until the first
    step at which ``mh`` holds an input (:func:`_first_hold`), so that part is run once and ``mh``
    continues from ``m``'s state there (the kernel's state is the histories and the last prediction;
    nothing of the run is fed back after the measured start). Where the hold could act inside the
    measured start, or the two models differ in anything but the hold, each runs whole. [choice:
    speed, measured 2026-12-16 (docs/benchmarks.md, "The log identifier on two cores"): the held
    forms' free runs were a quarter of ``hnfn-auv identify``'s time on the speed log, and their first
    hold comes on average 40 % into a held block]"""
    Ps, Phs = [], []
    lay, lay_h = m._prediction_layout(), mh._prediction_layout()
    same = (all(np.array_equal(a, b) for a, b in zip(lay, lay_h)) and np.array_equal(m._SF[:, :SF_U_HOLD], mh._SF[:, :SF_U_HOLD])
            and all(np.array_equal(getattr(m, f), getattr(mh, f)) for f in ("_cf", "_sf", "_wf", "_aux_src"))
            and (m.dt, m.guarded, m.margin, m.pairs_only) == (mh.dt, mh.guarded, mh.margin, mh.pairs_only))
    for u, y, a in recs:
        U, Y, A = m._check(u, y, a)
        ks = _first_hold(mh, U, *lay_h) if same else 0
        if ks <= max(m.max_lag + 1, int(n_initial or 0)) or ks >= U.shape[0]:  # (no shared part, or no hold at all)
            P = m.predict(u, y, a, "free_run", n_initial=n_initial)
            Ps.append(P)
            Phs.append(P.copy() if same and ks >= U.shape[0] else mh.predict(u, y, a, "free_run", n_initial=n_initial))
            continue
        Yfb, Ylearn, Afb = m._masks(Y, A, "free_run", 1, True, 1, n_initial)  # as ``predict``
        st = m._new_state(*m._initial(Y, A))
        pre = np.empty((ks, Y.shape[1]))
        # steps 0 .. ks − 1, shared (rows 1 .. ks − 1; row ks is the state's prediction)
        m._kernel_run(st, U[:ks], Yfb[:ks], Ylearn[:ks], Afb[:ks], pre, layout=lay)
        p_ks = st["pred"].copy()
        st_h = {k: v.copy() for k, v in st.items()}
        for model, layout, s, into in ((m, lay, st, Ps), (mh, lay_h, st_h, Phs)):
            P = np.empty_like(Y)
            model._kernel_run(s, U, Yfb, Ylearn, Afb, P, k_start=ks, layout=layout)  # rows ks + 1 ..
            P[:ks] = pre
            P[ks] = p_ks
            into.append(P)
    return Ps, Phs


def _extrap_copy(m, on: bool):
    """A packed copy of identifier ``m`` with its residual continued beyond the range (``on``) or clipped."""
    return _packed_copy(m, x_extrap=on)
# simulation-error training in the selection: at most this many training-record rows × sub-models,
# summed over the folds and the trained candidates (the best pure backbone is always trained)
# [choice: a compute budget, the same for every data set; a one-output record of a few thousand
# samples trains every candidate, the 10 000-sample three-output speed log only a few]
CV_TRAIN_BUDGET = 150_000
CV_REFIT = True          # the model returned: the chosen structure refitted on the whole estimation record (sets 1 + 2) [choice: measured 2026-12-16, docs/benchmarks.md]
CV_MIN_PIECE = 20        # a training piece or held block shorter than this (samples) is not used


def admissible_errors(E, E_ref, tol: float = SELECTION_TOLERANCE) -> bool:
    """Whether a candidate with held-block errors ``E`` (folds × outputs) is admissible against the
    reference's ``E_ref`` (module docstring, "Never worse than ARX"): finite and at most
    (1 + ``tol``) × the reference's error in every fold and on every output."""
    E, R = np.asarray(E, dtype=float), np.asarray(E_ref, dtype=float)
    return bool(np.all(np.isfinite(E)) and np.all(E <= R * (1.0 + tol) + 1e-15))


def blocked_folds(n1s: Sequence[int], n2s: Sequence[int], k: int = CV_FOLDS) -> list[dict]:
    """The folds of records whose estimation parts are set 1 (``n1s[r]`` samples) followed by set 2
    (``n2s[r]``). Each fold: ``{"train": [(record, start, stop), ...], "held": [...]}``; the last
    fold's training pieces are exactly the set-1 parts, its held blocks the set-2 parts."""
    if k < 2:
        raise ValueError("blocked cross-validation needs at least 2 folds")
    folds = [{"train": [], "held": []} for _ in range(k)]
    for r, (n1, n2) in enumerate(zip(n1s, n2s)):
        n = n1 + n2
        edges = [int(round(i * n1 / (k - 1))) for i in range(k)] + [n]
        for f in range(k):
            a, b = edges[f], edges[f + 1]
            if b - a >= CV_MIN_PIECE:
                folds[f]["held"].append((r, a, b))
            for s, e in ((0, a), (b, n)):
                if e - s >= CV_MIN_PIECE:
                    folds[f]["train"].append((r, s, e))
    return [f for f in folds if f["train"] and f["held"]]


def _train(m, recs, kind=None) -> None:
    """Simulation-error training of a candidate on ``recs`` (in every fold on its training records,
    and in the final refit on the estimation records): ``SHORT`` the short training (windows
    ``CV_WINDOWS``, no acceptance test inside), ``SCHEDULE`` the whole schedule with its guard,
    ``ANTECEDENT`` the schedule and then the antecedent stages (:func:`_train_antecedents`). The
    free-run stages of long records are trained on windows (``simerror.FREE_RUN_ROWS``)."""
    from hnfn_auv.ident.simerror import FREE_RUN_ROWS, train_schedule, train_simulation_error

    if (kind or SHORT) == SHORT:
        for w in CV_WINDOWS:
            train_simulation_error(m, recs, w, SELECTION_LM_ITERATIONS, max_rows=SELECTION_ROWS)
        m._pack()
        m.sim_training_ = {"stages": [{"window": w, "kept": True} for w in CV_WINDOWS]}
    else:
        m.sim_training_ = {"stages": train_schedule(m, recs, max_rows=SELECTION_ROWS, free_run_rows=FREE_RUN_ROWS)}
        if kind == ANTECEDENT:
            _train_antecedents(m, recs)


def _train_antecedents(m, recs) -> None:
    """The antecedent stages on a model trained by the whole schedule (appended to its stages)."""
    from hnfn_auv.ident.simerror import ANTECEDENT_STAGES, FREE_RUN_ROWS, train_schedule

    st = train_schedule(m, recs, ANTECEDENT_STAGES, max_rows=SELECTION_ROWS, antecedents=True, free_run_rows=FREE_RUN_ROWS)
    m.sim_training_ = {"stages": list(m.sim_training_["stages"]) + st}


def _continuation_kept(cont, flat, recs) -> bool:
    """The stability guard of a continued model (``simerror._guard``): its free run over ``recs``
    stays finite and is held by the prediction guard no more often than the clipped ``flat``'s."""
    from hnfn_auv.ident.simerror import _guard

    c1, ok1 = _guard(cont, recs)
    c0, ok0 = _guard(flat, recs)
    return ok1 and (c1 <= c0 or not ok0)


def vetoes(E_of: dict, score_of: dict, admissible: set, ref_E, chosen, label: Callable, names) -> dict:
    """Why the selection did not take more (``selection_["vetoed"]`` in ``metrics.json``): among the
    candidates with a lower CV score than the chosen one that the admissibility refused, the best
    overall (``"best"``) and, per output, the best that changes that output's sub-model alone
    (``"per_output"``: as fitted or continued, every other sub-model the linear backbone; None
    where no such candidate beat the chosen one), each with the fold and
    output where its held-block error is worst against the ARX reference's and that ratio (the
    veto; ``None`` with ``"diverged"`` where a free run did not stay finite) and each fold's largest
    ratio. ``E_of``: candidate key -> (folds × outputs) held-block errors, keys (structure key,
    combo, training); ``admissible``: the keys not to list (the admissible ones, and the continued
    forms the stability guard refused, marked ``"unstable"`` in ``tried``). [choice: a user whose
    model came out as ARX sees what was refused and where, not a silent "none"]"""
    beat = [k for k in E_of if k not in admissible and score_of[k] < score_of[chosen]]
    R_ref = np.asarray(ref_E, dtype=float)

    def worst(k):
        R = np.asarray(E_of[k], dtype=float) / R_ref
        bad = ~np.isfinite(R)
        f, o = np.argwhere(bad)[0] if bad.any() else np.unravel_index(int(np.argmax(R)), R.shape)
        return {"candidate": label(k), "cv_score": float(score_of[k]), "fold": int(f), "output": names[int(o)],
                "ratio_to_arx": None if bad.any() else float(R[f, o]), **({"diverged": True} if bad.any() else {}),
                "fold_max_ratio": [None if not np.all(np.isfinite(r)) else float(np.max(r)) for r in R]}

    per = {}
    for j, n in enumerate(names):
        # as fitted (or continued): a trained candidate's schedule moves every sub-model's backbone
        alone = [k for k in beat if k[1][j] and not any(i for jj, i in enumerate(k[1]) if jj != j) and not (k[2] or 0) % CONTINUED]
        per[n] = worst(min(alone, key=lambda k: score_of[k])) if alone else None
    return {"best": worst(min(beat, key=lambda k: score_of[k])) if beat else None, "per_output": per}


def reference_arx(model, Y_est, U_est, Y_set1, U_set1):
    """The ARX baseline of a model chosen by :func:`select_cv` (or the single hold-out): ARX(n, n)
    of the orders in ``model.arx_reference_``, fitted by least squares on the records the model's
    final fit used — the estimation records ``Y_est``/``U_est`` when it was refitted on them
    (``fitted_on == "estimation"``), else the set-1 records ``Y_set1``/``U_set1`` (lists of
    records, each on its own)."""
    from hnfn_auv.ident.arx import ARXModel

    ref = model.arx_reference_
    on_all = ref.get("fitted_on") == "estimation"
    return ARXModel(int(ref["na"]), int(ref["nb"])).fit(Y_est if on_all else Y_set1, U_est if on_all else U_set1)


def _within_one_se(fold_scores: dict) -> list:
    """The keys whose per-fold scores differ from the best key's (lowest mean) by a paired mean
    within one standard error of that difference (the 1-SE rule; the best key is always in)."""
    b = min(fold_scores, key=lambda k: float(np.mean(fold_scores[k])))
    out = []
    for k, s in fold_scores.items():
        d = np.asarray(s) - np.asarray(fold_scores[b])
        se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else 0.0
        if float(np.mean(d)) <= se + 1e-15:
            out.append(k)
    return out


def training_order(ranked: Sequence, first: Sequence, group: Callable, lag: Callable, score: Callable) -> list:
    """The order in which the candidates get the whole simulation-error schedule, until the budget
    is spent: ``first`` (the best pure backbone), then round i takes the i-th candidate of every
    (feed, lag) queue — feed by feed (``group``: 0 the pure backbones, then the feeds of
    ``RESIDUAL_FEEDS``), within a feed the lags by ``score`` (CV as fitted) of that i-th candidate.
    ``ranked``: the candidates by CV score as fitted; each queue keeps that order."""
    lags = sorted({lag(k) for k in ranked})
    groups = sorted({group(k) for k in ranked})
    queues = [[[k for k in ranked if lag(k) == n and group(k) == g and k not in first] for n in lags] for g in groups]
    order = list(first)
    for i in range(max((len(q) for qs in queues for q in qs), default=0)):
        for qs in queues:
            order += sorted((q[i] for q in qs if i < len(q)), key=score)
    return order


@dataclass
class _Lag:
    """The fold models of one lag: per fold the fitted backbone model and its residual options."""
    key: object
    models: list
    options: list  # [fold][sub-model] -> list of HNFNs (index 0: zero HNFN)
    n_opt: list = field(default_factory=list)  # per sub-model, options available in every fold


def select_cv(factory: Callable, U1, Y1, U2, Y2, lags: Sequence = LAG_RANGE, progress=None, folds: int = CV_FOLDS,
              refit: bool | None = None, products: Callable | None = None, *, aux: Callable | None = None,
              lag_of: Callable | None = None, arx_keys: Sequence | None = None, train: bool = True, explore: bool = False):
    """Choose the structure of the backbone family by blocked cross-validation (module docstring).

    ``factory(n)`` makes an unfitted backbone-family identifier of lag n; ``U1, Y1, U2, Y2`` are
    lists of records, ``U1[r]``/``U2[r]`` the contiguous set-1 / set-2 parts of record r.
    ``products(n)``: an unfitted identifier of lag n whose sub-models also carry the candidate
    product regressors (``frols.product_pool``): then the product backbones chosen by forward
    selection compete too (module docstring, "Product backbones").
    Returns ``(model, tried)``: the chosen structure fitted on the estimation records (``refit``,
    default ``CV_REFIT``; else on set 1, the last fold) and the CV record of every candidate.

    ``aux`` (models with auxiliary states, e.g. the six-sub-model identifier's φ̃, θ̃):
    ``aux(model)`` gives the aux measurements of every estimation record (sets 1 + 2, contiguous).
    ``lags`` may be structure keys other than the lag (``lag_of(key)`` is the lag, default
    ``int``); ``arx_keys``: the keys whose pure backbone is ARX(n, n), among which the reference
    is chosen (default: every key). ``train=False``: no simulation-error training in the
    selection (the candidates as fitted; a caller whose time budget does not allow it).
    ``explore`` (the six-sub-model identifier, ``auv.fit_auv_identifier``): in the product
    families the greedy search also follows a path whose steps need not be admissible, sweeping
    the outputs twice (a step in one sub-model changes what the others see in free run, so a
    coupled model can need two steps together); the choice is the best admissible candidate
    visited if its per-fold scores beat the ARX reference's by more than one standard error of the
    paired difference (the 1-SE rule of the orders, toward the simpler model), else ARX (more
    candidates are searched, so a gain within the folds' scatter is not taken)."""
    from hnfn_auv.hnfn.model import _one_blas_thread

    with _one_blas_thread(), _fold_pool(folds) as threads:  # small dense solves on shared cores: one BLAS thread is several times faster
        return _select_cv(factory, U1, Y1, U2, Y2, lags, progress, folds, refit, products, aux, lag_of or int, arx_keys,
                          train, explore, threads)


# Worker threads that evaluate the folds of one candidate side by side (None: one per available
# core, at most one per fold; 1: in this thread). [choice, measured 2026-12-16 (docs/benchmarks.md,
# "The log identifier on two cores"): the folds are independent and their free runs and trainings are
# compiled kernels that release the GIL (``kernels.coupled_run``, ``simerror.simulate_windows``) and
# LAPACK solves; threads share the fold models without pickling. Every fold is computed by the same
# code on its own objects and the results are collected in fold order, so the chosen model and every
# score are the same for any worker count (tests/test_crossval_workers.py)]. The environment variable
# HNFN_AUV_CV_WORKERS, if set, gives the count when CV_WORKERS is None (``identify_paper``'s worker
# processes set it to 1: they already use every core)
CV_WORKERS: int | None = None


def _env_workers() -> int | None:
    """``HNFN_AUV_CV_WORKERS`` as a positive integer, None if unset or empty; anything else is a
    one-line error naming the variable."""
    raw = os.environ.get("HNFN_AUV_CV_WORKERS", "").strip()
    if not raw:
        return None
    if not raw.isdigit() or int(raw) < 1:
        from hnfn_auv.io import InputError
        raise InputError(f"environment variable HNFN_AUV_CV_WORKERS: expected a positive integer, got {raw!r}")
    return int(raw)


@contextmanager
def _fold_pool(k: int):
    """A thread pool of ``CV_WORKERS`` workers (at most ``k``), or None for one worker."""
    n = CV_WORKERS if CV_WORKERS is not None else _env_workers() or (
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    n = max(1, min(int(n), int(k)))
    if n == 1:
        yield None
        return
    from hnfn_auv.hnfn.model import _BLAS_LIMITED

    limited = getattr(_BLAS_LIMITED, "on", False)

    def inside_blas_limit():  # the caller holds BLAS at one thread (process-wide): the workers must not enter and leave it again
        _BLAS_LIMITED.on = limited

    with ThreadPoolExecutor(max_workers=n, initializer=inside_blas_limit, thread_name_prefix="cv-fold") as ex:
        yield ex


def _fold_map(threads, fn, k: int) -> list:
    """``[fn(0), ..., fn(k - 1)]``, on the ``threads`` (a ``_fold_pool``) when there are any (results in fold order)."""
    return [fn(i) for i in range(k)] if threads is None else list(threads.map(fn, range(k)))


PRODUCT_KEY = "products"  # the key (n, PRODUCT_KEY) of the product-backbone family of lag n
FROLS_MAX_TERMS = 3       # product terms per sub-model: the first 1..3 of forward selection compete [choice: the pool has 2-9 terms; speed]
# each also with its product coefficients shrunk by these relative ridges (None: least squares) [choice:
# identifier.PRODUCT_RIDGES' two larger ones; one-step least squares of quadratic terms is often too strong in free run]
FROLS_RIDGES = (None, 1e-2, 1.0)
# product candidates (with terms; the best by CV score as fitted) that also compete after the whole
# simulation-error schedule, outside CV_TRAIN_BUDGET [choice: speed; the forward-selected terms are
# one-step fits, the schedule refits their coefficients for the free run, as every other family's]
CV_PRODUCT_TRAIN_TOP = 2


def _is_product(key) -> bool:
    """Whether a candidate key is a product family's, (structure key, PRODUCT_KEY)."""
    return isinstance(key, tuple) and len(key) == 2 and key[1] == PRODUCT_KEY


def product_options(m, recs) -> tuple[list[list], list[list[str]]]:
    """The backbone options of a fitted product-family model ``m`` on ``recs``: per sub-model
    [(zero HNFN, the linear backbone = ARX)] + [(zero HNFN, linear + the first t product terms of
    forward selection (``frols.forward_select``, the linear regressors and intercept forced in),
    refitted by least squares and at the ridges of ``FROLS_RIDGES``) for t = 1..``FROLS_MAX_TERMS``]
    + [(a residual HNFN candidate of ``m.hnfn_candidates`` fitted on the one-step residual of the
    backbone with every term taken (least squares), that backbone) for each candidate], and the
    terms in the order taken. The positions are the same in every fold: where forward selection
    took fewer than ``FROLS_MAX_TERMS`` terms the options of the last t taken repeat (duplicates,
    never a different model under the same index)."""
    from hnfn_auv.ident.arx import lstsq_scaled
    from hnfn_auv.ident.frols import forward_select

    options, terms = [], []
    nr = len(FROLS_RIDGES)
    # ``m.option_lags`` (the six-sub-model identifier's product family, ``auv.fit_auv_identifier``):
    # after the options above, every sub-model also gets the backbone options (ARX part + the first
    # t terms, padded the same way) with its linear part at each lower lag L (its columns of lag
    # >= L dropped), so one sub-model may keep few lags while another keeps many [choice]
    lag_variants = bool(getattr(m, "option_lags", False))
    n_lag = m.max_lag + 1
    opt_terms = []

    def backbone_options(lin, order, first):
        """[first] + the first t terms' options for t = 1..len(order), padded to FROLS_MAX_TERMS."""
        opts, o_terms = [first], [[]]
        for t in range(1, len(order) + 1):
            cols = np.concatenate([lin, pidx[order[:t]]])
            A = np.column_stack([X[:, cols], one])
            for ridge in FROLS_RIDGES:
                if ridge is None:
                    th = lstsq_scaled(A, y[:, None])[:, 0]
                else:  # the product terms shrunk (the linear part at the backbone's numerical ridge)
                    lam = np.full(A.shape[1], LINEAR_RIDGE)
                    lam[len(lin):-1] = ridge
                    th = _ridge_solve(A, y, lam)
                v = np.zeros(X.shape[1] + 1)
                v[0] = th[-1]
                v[1:][cols] = th[:-1]
                opts.append((m.models_[j], v))
                o_terms.append([sm.regressors[i] for i in pidx[order[:t]]])
        last = opts[-nr:] if order else opts[:1] * nr
        opts += last * (FROLS_MAX_TERMS - len(order))
        o_terms += (o_terms[-nr:] if order else o_terms[:1] * nr) * (FROLS_MAX_TERMS - len(order))
        return opts, o_terms

    for j, sm in enumerate(m.submodels):
        X, y = m._pairs(j, recs)
        prod = m._product_mask(j)
        lin = np.flatnonzero(~prod)
        pidx = np.flatnonzero(prod)
        one = np.ones((X.shape[0], 1))
        order, _ = forward_select(np.column_stack([X[:, lin], one]), X[:, pidx], y, FROLS_MAX_TERMS)
        opts, o_terms = backbone_options(lin, order, (m.models_[j], m.lin_[j].copy()))
        # the residual HNFN on the richest polynomial backbone (every term taken, least squares)
        # [choice: one backbone and the one-step feed only — the plain family's candidates × its
        # three feeds on every backbone option would multiply the fitting cost by 30; the
        # simulation-error schedule then refits the backbone and the consequents together]
        base = opts[-nr][1]
        nh = m.n_hnfn_[j]
        kw = {**m.hnfn, **m.hnfn_per_output.get(sm.output, {}), "de": None}
        r = y - X @ base[1:] - base[0]
        fits = fit_candidates(kw, m.hnfn_candidates, X[:, :nh], r) if X.shape[0] >= nh + 10 else [m.models_[j]] * len(m.hnfn_candidates)
        for h in fits:
            opts.append((h, base.copy()))
            o_terms.append([sm.regressors[i] for i in pidx[order]])  # (on the richest backbone)
        if lag_variants:
            col_lag = np.array([lag if kind <= 1 else 0 for kind, _, lag in m._regs[j]])
            for L in range(n_lag - 1, 0, -1):
                lin_L = np.flatnonzero(~prod & (col_lag < L))
                order_L, _ = forward_select(np.column_stack([X[:, lin_L], one]), X[:, pidx], y, FROLS_MAX_TERMS)
                v = np.zeros(X.shape[1] + 1)  # the linear backbone of lag L (least squares on its columns)
                th = lstsq_scaled(np.column_stack([X[:, lin_L], one]), y[:, None])[:, 0]
                v[0], v[1:][lin_L] = th[-1], th[:-1]
                o, t_ = backbone_options(lin_L, order_L, (m.models_[j], v))
                opts += o
                o_terms += t_
        options.append(opts)
        opt_terms.append(o_terms)
        terms.append([sm.regressors[i] for i in pidx[order]])
    labels = ["none"] + [f"products:{t}" + ("" if r is None else f" ridge {r:g}")
                         for t in range(1, FROLS_MAX_TERMS + 1) for r in FROLS_RIDGES]
    block = list(labels)
    labels += [f"products:{FROLS_MAX_TERMS}+{i}:one-step" for i in range(len(m.hnfn_candidates))]
    if lag_variants:
        labels += [f"lag {L}" + ("" if lab == "none" else " " + lab) for L in range(n_lag - 1, 0, -1) for lab in block]
    m.option_terms_ = opt_terms  # the product terms of every option of every sub-model
    m.candidate_labels_ = labels
    m.product_terms_ = terms
    return options, terms


def _product_residual(i: int, n_res: int) -> int:
    """The residual HNFN candidate of option ``i`` of a product family (``product_options``), or -1
    (``n_res``: the model's number of residual candidates; the options after them are lag variants)."""
    base = 1 + FROLS_MAX_TERMS * len(FROLS_RIDGES)
    return i - base if base <= i < base + n_res else -1


def _select_cv(factory, U1, Y1, U2, Y2, lags, progress, folds, refit, products=None, aux=None, lag_of=int, arx_keys=None,
               train=True, explore=False, threads=None):
    from hnfn_auv.ident.simerror import supports

    say = progress or (lambda msg: None)
    refit = CV_REFIT if refit is None else bool(refit)
    U1, Y1, U2, Y2 = (list(x) if isinstance(x, (list, tuple)) else [x] for x in (U1, Y1, U2, Y2))
    Ue = [np.vstack([a, b]) for a, b in zip(U1, U2)]
    Ye = [np.vstack([a, b]) for a, b in zip(Y1, Y2)]
    fl = blocked_folds([len(y) for y in Y1], [len(y) for y in Y2], folds)
    if not fl:
        raise ValueError("blocked cross-validation: the estimation records are too short to be cut into folds")
    K = len(fl)
    sd = np.nanstd(np.vstack(Ye), axis=0)
    sd[~(sd > 0)] = 1.0

    def lag(k):
        return lag_of(k[0]) if _is_product(k) else lag_of(k)

    def aux_of(m):
        return None if aux is None else [np.asarray(a, dtype=float) for a in aux(m)]

    def pieces(m, spec):
        A = aux_of(m)
        return m._records([Ue[r][a:b] for r, a, b in spec], [Ye[r][a:b] for r, a, b in spec],
                          None if A is None else [A[r][a:b] for r, a, b in spec])

    def family(key, make, options_of, errors):
        """The fold models of ``make()`` fitted on every fold's training records and their options
        (``options_of(model, records)``), or None if a fold cannot be fitted (too few samples)."""
        def fold(i):  # the folds are independent: CV_WORKERS threads fit them
            m = make()
            tr = pieces(m, fl[i]["train"])
            m.fit([u for u, _, _ in tr], [y for _, y, _ in tr], [a for _, _, a in tr])
            return m, options_of(m, tr)

        try:
            models, options = map(list, zip(*_fold_map(threads, fold, K)))
        except errors:
            return None
        lg = _Lag(key, models, options)
        lg.n_opt = [min(len(o[j]) for o in options) for j in range(len(models[0].submodels))]
        return lg

    # 1. per lag and fold: backbone and residual options on the fold's training records; with
    # ``products`` also the product family of the lag (the backbone plus forward-selected terms)
    fitted: dict = {}
    for key in lags:
        say(f"lag {key}: backbone + residual HNFN candidates in {K} folds")
        lg = family(key, lambda: factory(key), lambda m, tr: m.residual_options(tr), ValueError)
        if lg is None:
            continue
        fitted[key] = lg
        if products is not None:
            say(f"lag {key}: backbones with forward-selected product terms in {K} folds")
            lg = family((key, PRODUCT_KEY), lambda: products(key), lambda m, tr: product_options(m, tr)[0],
                        (ValueError, np.linalg.LinAlgError))
            if lg is not None:
                fitted[(key, PRODUCT_KEY)] = lg
    if not fitted:
        raise ValueError("blocked cross-validation: no lag could be fitted in every fold")
    # the common start of every held block: the first `start` samples measured, scored after them
    start = max(lag(k) for k in fitted)
    held = {key: [pieces(lg.models[i], f["held"]) for i, f in enumerate(fl)] for key, lg in fitted.items()}

    def apply(m, opts, combo):
        for j, i in enumerate(combo):
            o = opts[j][i]
            if isinstance(o, tuple):  # a product-family option: (residual HNFN, backbone)
                m.models_[j], m.lin_[j] = o[0], o[1].copy()
            else:
                m.models_[j] = o
        m._pack()

    def pure_backbone(m, opts):
        """The pure backbone's coefficients of ``m`` with options ``opts`` (per sub-model, copies;
        ``m`` is left with the zero combination applied)."""
        apply(m, opts, zero)
        return [np.array(v, dtype=float) for v in m.lin_]

    def evaluate(key, combo, trained=False):
        """(K, n_out) normalised held-block errors of ``combo`` at lag ``key``; with ``trained``
        also the trained fold models."""
        lg = fitted[key]

        def fold(i):  # fold i's errors and model (the folds are independent: CV_WORKERS threads run them)
            m = lg.models[i]
            lin_ref = pure_backbone(m, lg.options[i]) if _shrink_code(trained) else None
            apply(m, lg.options[i], combo)
            if _is_held(trained) and (key, combo, trained - HELD) in early_held:  # run with its unheld form (below)
                return early_held[(key, combo, trained - HELD)][i] + (None,)
            if _shrink_code(trained):  # the fold models of the base kind, shrunk toward the fold's pure backbone
                base = _base_kind(trained)
                m = _shrunk_copy(fold_models[(key, combo, base)][i] if base else m, lin_ref,
                                 _shrink_alphas(_shrink_code(trained), len(lin_ref)))
            elif _is_held(trained):  # the fold models of kind trained − HELD, inputs held
                base = trained - HELD
                m = _packed_copy(fold_models[(key, combo, base)][i] if base else m, u_hold=True)
            elif _is_continued(trained):  # the fold models of kind trained − CONTINUED, continued
                base = trained - CONTINUED
                m = _extrap_copy(fold_models[(key, combo, base)][i] if base else m, True)
            elif trained == ANTECEDENT:  # continues from the candidate's schedule-trained fold model
                m = copy.deepcopy(fold_models[(key, combo, SCHEDULE)][i])
                _train_antecedents(m, pieces(m, fl[i]["train"]))
            elif trained:
                m = copy.deepcopy(m)
                _train(m, pieces(m, fl[i]["train"]), trained)
            recs = held[key][i]
            if pair_held and not _is_held(trained) and not _shrink_code(trained):  # its input-held form too, from the shared part of the free runs
                mh = _packed_copy(m, u_hold=True)
                P, Ph = _free_runs_with_held(m, mh, recs, start)
                return m.prediction_errors(recs, P, sd, start), m, (mh.prediction_errors(recs, Ph, sd, start), mh)
            return m.holdout_errors(recs, None, None, SELECTION_MODE, scale=sd, n_initial=start), m, None

        # (the input-held forms, step (f) below, are scored with their unheld forms: ``early_held``)
        pair_held = CV_HELD and SELECTION_MODE == "free_run" and supports(lg.models[0])
        res = _fold_map(threads, fold, K)
        if all(r[2] is not None for r in res):
            early_held[(key, combo, trained)] = [r[2] for r in res]
        return np.vstack([r[0] for r in res]), ([r[1] for r in res] if trained else [])

    def summary(E):
        per_fold = np.array([_pooled(e) for e in E])
        return float(np.mean(per_fold)), per_fold, np.mean(E, axis=0)

    def shrink_search(pool, summary, add, admissible, zero, n_sub, ref_key):
        best_ok = min((summary(E)[0] for E in pool.values() if admissible(E)), default=np.inf)
        # the reference's structure (plain or product family), inputs not held: there α = 0 is the
        # reference itself (a held form's hold acts on its backbone too, and another lag's α = 0 is another ARX)
        same = {ref_key, (ref_key, PRODUCT_KEY)}
        refused = sorted((k for k in pool if k[0] in same and not _is_held(k[2]) and not admissible(pool[k])
                          and summary(pool[k])[0] < best_ok
                          and not _shrink_code(k[2]) and (k[1] != zero or _base_kind(k[2]) % CONTINUED)
                          and admissible_errors(pool[k], pool[(ref_key, zero, False)], CV_SHRINK_BOUND)
                          and supports(fitted[k[0]].models[0])),
                         key=lambda k: (summary(pool[k])[0], _is_continued(k[2])))
        taken: list = []
        form_rows = sum(b - a for f in fl for _, a, b in f["held"]) * n_sub  # one form's free runs
        spent = 0
        for key, combo, trained in refused:
            if any(np.array_equal(pool[(key, combo, trained)], pool[t]) for t in taken):
                continue  # forms with the same held-block errors (a continuation that never acts) once
            # the sub-models the candidate changes: those with a residual or product option; every
            # one where it was trained (the schedule moves every backbone)
            moved = [j for j in range(n_sub) if combo[j] or _base_kind(trained) % CONTINUED]
            cost = form_rows * (len(SHRINK_ALPHAS) - 1) * len(moved)
            if spent and spent + cost > CV_SHRINK_BUDGET:
                break
            spent += cost
            taken.append((key, combo, trained))
            say(f"lag {key}: {_TRAINED_LABEL[_base_kind(trained)] or 'as fitted'} candidate shrunk toward ARX")
            if CV_SHRINK_JOINT and _base_kind(trained) % CONTINUED:
                # a trained candidate: one α for every sub-model (they were trained together: a
                # per-sub-model α would pair trained sub-models with untrained ones)
                for a in range(1, len(SHRINK_ALPHAS) - 1):
                    add(key, combo, SHRINK * _shrink_code_of([a] * n_sub) + trained)
                continue
            # greedy over the sub-models it changes, from α = 0 (the reference), as the residual search:
            # per sub-model in turn the α of the grid with the lowest admissible CV score, if it improves
            g = [0] * n_sub
            zero_a = len(SHRINK_ALPHAS) - 1  # (the grid's last entry is α = 0)
            for j in moved:
                g[j] = zero_a
            cur_sc = summary(pool[(ref_key, zero, False)])[0]
            for j in moved:
                best = None
                for a in range(zero_a):
                    t = g[:j] + [a] + g[j + 1:]
                    code = _shrink_code_of(t)
                    E = add(key, combo, SHRINK * code + (trained or 0)) if code else pool[(key, combo, trained)]
                    if admissible(E) and summary(E)[0] < cur_sc:
                        best, cur_sc = a, summary(E)[0]
                if best is not None:
                    g[j] = best

    pool: dict = {}  # (key, combo, trained) -> E
    early_held: dict = {}  # (key, combo, trained) -> per fold (E, model) of its input-held form (kind HELD + trained)
    last_trained: dict = {}  # (key, combo, training) -> the trained model of the last fold
    fold_models: dict = {}  # (key, combo, training) -> the trained model of every fold

    def add(key, combo, trained=False):
        if (key, combo, trained) not in pool:
            E, ms = evaluate(key, combo, trained)
            pool[(key, combo, trained)] = E
            if trained:
                last_trained[(key, combo, trained)] = ms[-1]
                fold_models[(key, combo, trained)] = ms
        return pool[(key, combo, trained)]

    # 2. the reference and the ARX baseline: ARX(n, n) = the pure backbone of lag n, n chosen by the
    # same CV score and the 1-SE rule toward the lower order (orders are nested)
    n_sub = len(next(iter(fitted.values())).models[0].submodels)
    zero = (0,) * n_sub
    plain = [k for k in fitted if not _is_product(k)]
    arx_rows = {k: summary(add(k, zero)) for k in plain}
    arx_ok = [k for k in plain if (arx_keys is None or k in arx_keys) and np.all(np.isfinite(pool[(k, zero, False)]))]
    if not arx_ok:
        raise ValueError("blocked cross-validation: no ARX order gave a finite free run on every held block")
    ref_key = min(_within_one_se({k: arx_rows[k][1] for k in arx_ok}), key=lambda k: (lag_of(k), arx_rows[k][0]))
    ref = arx_rows[ref_key][2]
    ref_E = pool[(ref_key, zero, False)]

    def admissible(E):
        """Never worse than the ARX reference by more than the tolerance, on every output in every fold."""
        return admissible_errors(E, ref_E)

    # 3. greedy per output from the pure backbone, at every lag (and in every product family)
    #    (``explore``, product families: also a path whose steps need not be admissible, with two
    #    passes over the outputs; the choice below is still the best admissible candidate visited)
    for key, lg in fitted.items():
        say(f"lag {key}: residual options scored on the held blocks")
        for need_admissible in ((True, False) if explore and _is_product(key) else (True,)):
            cur = zero
            cur_sc = summary(add(key, cur))[0]
            for sweep in range(1 if need_admissible else 2):
                for j in range(n_sub):
                    best = None
                    for i in range(0 if sweep else 1, lg.n_opt[j]):
                        c = cur[:j] + (i,) + cur[j + 1:]
                        if c == cur:
                            continue
                        E = add(key, c)
                        sc = summary(E)[0]
                        if (admissible(E) or not need_admissible) and sc < cur_sc:
                            best, cur_sc = c, sc
                    if best is not None:
                        cur = best
    # 4. simulation-error training: (a) the best candidates as fitted and the best pure backbone
    #    after the short training; (b) every candidate of the search after the whole schedule,
    #    the best pure backbone first, then feed by feed, within the compute budget
    # (models with aux states are not trained; the product families in (d) below)
    trainable = {k for k, lg in fitted.items() if train and not _is_product(k) and supports(lg.models[0])}
    if trainable:
        ranked = sorted((k for k in pool if k[0] in trainable and np.isfinite(summary(pool[k])[0])), key=lambda k: summary(pool[k])[0])
        top = ranked[:CV_TRAIN_TOP]
        pure = [k for k in ranked if k[1] == zero]
        if pure and pure[0] not in top:
            top.append(pure[0])
        for key, combo, _ in top:
            say(f"lag {key}: short simulation-error training in every fold")
            add(key, combo, SHORT)
        # the others by feed in turn (pure backbones, one-step, SSPM-fed, free-run fits), each
        # feed's by CV score as fitted: the as-fitted score does not rank across feeds (a fit on
        # the free-run regressors scores worst as fitted and among the best once trained)
        # [choice, 2026-12-16 (branch i9np4b): nor across lags — the queues are per lag and feed, and
        # round i takes the i-th of every queue, feed by feed, within a feed the lags by the as-fitted
        # score of that i-th candidate: on N–P 2 with the local residual structure the as-fitted ranking
        # gave lag 3 every trained slot but the pure backbone's, and lag 2's best candidate (0.204 →
        # 0.099 once trained) was never trained; a lag is a nested order, each must get its share]
        nf = len(RESIDUAL_FEEDS)
        group = lambda k: next(((i - 1) % nf + 1 for i in k[1] if i), 0)  # noqa: E731
        order = training_order(ranked, pure[:1], group, lambda k: lag(k[0]), lambda k: summary(pool[k])[0])
        from hnfn_auv.ident.simerror import FREE_RUN_ROWS

        spent = 0
        # the rows a candidate's training simulates: its folds' training rows, the free run capped (simerror.FREE_RUN_ROWS)
        cost = sum(min(sum(b - a for _, a, b in f["train"]), FREE_RUN_ROWS) for f in fl) * n_sub
        for key, combo, _ in order:
            if spent and spent + cost > CV_TRAIN_BUDGET:
                break
            spent += cost
            say(f"lag {key}: simulation-error training (whole schedule) in every fold")
            add(key, combo, SCHEDULE)
        # (c) the best trained candidates with a residual (admissible first, then by CV score) also
        #     after the antecedent stages, continued from their schedule-trained fold models
        with_res = sorted((k for k in pool if k[2] == SCHEDULE and k[1] != zero and not _is_product(k[0])
                           and np.isfinite(summary(pool[k])[0])),
                          key=lambda k: (not admissible(pool[k]), summary(pool[k])[0]))
        ant = with_res[:CV_ANT_TOP]
        for lk in {k[0] for k in with_res}:
            ant += [k for k in with_res if k[0] == lk and k not in ant][:max(0, CV_ANT_PER_LAG - sum(a[0] == lk for a in ant))]
        for key, combo, _ in sorted(ant, key=with_res.index):
            say(f"lag {key}: simulation-error training of the antecedents in every fold")
            add(key, combo, ANTECEDENT)
    # (e) every candidate with a residual, continued beyond its training range (no refit, no training)
    #     (the trainable keys without products: the log identifier's; the six sub-models with aux states and the product families keep the clip)
    for key, combo, trained in [k for k in pool if CV_CONTINUED and k[0] in trainable and k[1] != zero
                                and np.isfinite(summary(pool[k])[0])]:
        add(key, combo, CONTINUED + (trained or 0))

    # (d) the product families: the CV_PRODUCT_TRAIN_TOP best product candidates with terms (by CV
    #     score as fitted, over every lag) after the whole schedule, outside the budget (as the
    #     best pure backbone: every family's best is trained)
    if train:
        prods = sorted((k for k in pool if _is_product(k[0]) and not k[2] and k[1] != zero and supports(fitted[k[0]].models[0])
                        and np.isfinite(summary(pool[k])[0])), key=lambda k: summary(pool[k])[0])
        for key, combo, _ in prods[:CV_PRODUCT_TRAIN_TOP]:
            say(f"lag {key[0]} products: simulation-error training (whole schedule) in every fold")
            add(key, combo, SCHEDULE)
    # (f) every candidate so far (models without aux states) with its inputs held at their range
    #     (no refit, no training: the fold models above; ``HELD``)
    for key, combo, trained in [k for k in pool if CV_HELD and supports(fitted[k[0]].models[0])
                                and np.isfinite(summary(pool[k])[0])]:
        add(key, combo, HELD + (trained or 0))

    # (g) the refused candidates with a CV score below the best admissible one's (the lowest first,
    #     within CV_SHRINK_BUDGET), shrunk toward their pure backbone (no refit, no training: the fold models
    #     above; ``SHRINK``): per sub-model that the candidate changes, α from SHRINK_ALPHAS
    if CV_SHRINK:
        shrink_search(pool, summary, add, admissible, zero, n_sub, ref_key)

    # 5. choice: the admissible candidate with the lowest CV score
    def n_params(key, combo):
        lg = fitted[key]
        m, opts = lg.models[-1], lg.options[-1]
        n = 0
        for j, i in enumerate(combo):
            o = opts[j][i]
            h, lin = o if isinstance(o, tuple) else (o, m.lin_[j])
            n += int(np.count_nonzero(lin)) if _is_product(key) else len(lin)
            if i and (not isinstance(o, tuple) or _product_residual(i, len(m.hnfn_candidates)) >= 0):
                n += h.weights_.size + h.centers_.size + h.sigmas_.size
        return int(n)

    rows = {k: summary(E) for k, E in pool.items()}
    ok = [k for k in pool if admissible(pool[k])]
    unstable = []

    def stable(k):
        """A continued form passes the stability guard: in every fold its free run over the fold's
        training records stays finite and is held by the prediction guard no more often than its
        clipped form's (checked only for the forms that would be chosen: the cost of the free runs)."""
        if not _is_continued(k[2]):
            return True
        for i, m in enumerate(fold_models[k]):
            if not _continuation_kept(m, _extrap_copy(m, False), pieces(m, fl[i]["train"])):
                unstable.append(k)
                return False
        return True

    # the lowest CV score (a tie keeps the clipped model and the inputs' linear continuation),
    # continued forms held to the stability guard
    ranked_ok = sorted(ok, key=lambda k: (rows[k][0], _is_continued(k[2]), _is_held(k[2]), _shrink_code(k[2]) != 0))
    b = next(k for k in ranked_ok if stable(k))
    ok = [k for k in ok if k not in unstable]
    chosen = b
    ref_k = (ref_key, zero, False)
    if explore and b != ref_k:  # (explore) a candidate other than ARX must beat it by more than one standard error
        d = rows[b][1] - rows[ref_k][1]
        se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else 0.0
        if not float(np.mean(d)) < -se:
            chosen = ref_k

    def label(k):
        key, combo, trained = k
        lab = fitted[key].models[-1].candidate_labels_
        parts = ",".join(lab[i] if i < len(lab) else str(i) for i in combo)
        name = f"lag {key[0]} products" if _is_product(key) else f"lag {key}"
        return f"{name} [{parts}]" + _kind_label(trained, len(combo))

    tried = {label(k): {"cv_score": rows[k][0], "fold_scores": rows[k][1].tolist(), "cv_nrmse": rows[k][2].tolist(),
                        "fold_nrmse": pool[k].tolist(), "admissible": k in ok, "n_params": n_params(k[0], k[1]),
                        **({"unstable": True} if k in unstable else {})} for k in pool}

    # 6. the chosen structure: the last fold's model (fit on set 1), or refitted on sets 1 + 2
    key, combo, trained = chosen
    continued, held_inputs = _is_continued(trained), _is_held(trained)
    alphas = _shrink_alphas(_shrink_code(trained), len(combo)) if _shrink_code(trained) else None
    trained = _base_kind(trained) % HELD
    lg = fitted[key]
    model = lg.models[-1]
    apply(model, lg.options[-1], combo)
    if chosen[2]:  # trained, continued or held: the last fold's model of that form
        model = last_trained[chosen]
    trained = trained - CONTINUED if continued else trained
    refit_flat = False  # the chosen continued form failed the stability guard at the final refit
    if refit:  # the chosen structure refitted on the whole estimation record of every experiment
        say(f"lag {key}: the chosen structure refitted on the whole estimation record")
        m = products(key[0]) if _is_product(key) else factory(key)
        recs = m._records(Ue, Ye, aux_of(m))
        m.fit(Ue, Ye, aux_of(m))
        opts = product_options(m, recs)[0] if _is_product(key) else m.residual_options(recs)
        if all(i < len(o) for i, o in zip(combo, opts)):
            lin_ref = pure_backbone(m, opts) if alphas is not None else None  # toward which a shrunk form is blended
            apply(m, opts, combo)
            if trained:
                _train(m, recs, trained)
            if alphas is not None:
                m = _shrunk_copy(m, lin_ref, alphas)
            if continued:  # kept only under the stability guard on the estimation records (else the clipped model)
                flat, m = m, _extrap_copy(m, True)
                if not _continuation_kept(m, flat, recs):
                    m, refit_flat = flat, True
            if held_inputs:  # held at the whole estimation record's input range
                m = _packed_copy(m, u_hold=True)
            model = m
    model.hnfn_candidates = list(model.hnfn_candidates)
    nf = len(RESIDUAL_FEEDS)
    prod_fam = _is_product(key)
    model.selected_ = {sm.output: (_product_residual(i, len(model.hnfn_candidates)) if prod_fam else (i - 1) // nf if i else -1)
                       for sm, i in zip(model.submodels, combo)}
    lab = model.candidate_labels_
    model.selection_ = {
        "rule": "blocked cross-validation", "mode": SELECTION_MODE, "tolerance": SELECTION_TOLERANCE, "folds": K,
        "fold_blocks": [{"train": f["train"], "held": f["held"]} for f in fl],
        "best": label(b), "chosen": label(chosen),
        "cv_score_best": rows[b][0], "cv_score_chosen": rows[chosen][0],
        "residual": {sm.output: (lab[i] if i else "none") + _TRAINED_LABEL[_base_kind(chosen[2])]
                     for sm, i in zip(model.submodels, combo)},
        **({"shrink": dict(zip(model.output_names, map(float, alphas)))} if alphas is not None else {}),
        "cv_nrmse_chosen": dict(zip(model.output_names, rows[chosen][2].tolist())),
        "cv_nrmse_arx": dict(zip(model.output_names, ref.tolist())),
        **({"continuation": "rejected by the stability guard at the final refit: the residual is clipped"} if refit_flat else {}),
        "vetoed": vetoes(pool, {k: r[0] for k, r in rows.items()}, set(ok) | set(unstable), ref_E, chosen, label, model.output_names),
    }
    if prod_fam:  # the product terms each sub-model's backbone took (forward selection on the final fit's records)
        model.selection_["products"] = {sm.output: list(t[i]) for sm, t, i in zip(model.submodels, model.option_terms_, combo)}
    n_trained = sum(1 for k in pool if k[2] == SCHEDULE)
    n_ant = sum(1 for k in pool if k[2] == ANTECEDENT)
    if trained:
        model.sim_training_ = {"kept": [{"window": st["window"], "method": "gradient", "cv": True,
                                         "antecedents": bool(st.get("antecedents", False))}
                                        for st in model.sim_training_["stages"] if st["kept"]],
                               "stages": model.sim_training_["stages"], "candidates_trained": n_trained,
                               "candidates_trained_antecedents": n_ant}
    else:
        model.sim_training_ = {"kept": [], "candidates_trained": n_trained, "candidates_trained_antecedents": n_ant}
    model.lags_tried_ = tried
    model.arx_reference_ = {"na": lag_of(ref_key), "nb": lag_of(ref_key), "lag": ref_key, "rule": "blocked cross-validation, 1-SE",
                            "cv_nrmse": ref.tolist(), "cv_score_by_lag": {str(k): arx_rows[k][0] for k in plain},
                            "fitted_on": "estimation" if refit else "set1"}
    model.defer_gradient_ = False
    return model, tried
