"""A general Differential Evolution optimiser (DE/rand/1/bin), bounded and seeded.

Used by the HNFN's second training stage (docs/hnfn.md) and by any other layer that needs a
derivative-free optimiser (e.g. a PID auto-tuner). The population is seeded around a
starting point ``x0`` (the back-propagation solution, or a hand-tuned design), every trial
vector is kept inside ``[lower, upper]``, and all evaluations of one generation go through
``map_fn(objective, list_of_vectors)`` so they can run on a process pool or a cluster
(``map_fn=pool.map`` with a picklable, top-level objective).

Algorithm (Storn & Price 1997): for each target i pick distinct r1, r2, r3 != i,
mutant v = x_r1 + F (x_r2 - x_r3), binomial crossover with rate CR (at least one
coordinate from the mutant), greedy selection. Coordinates that leave the bounds are
reset to a random point between the parent and the violated bound. Member 0 of the
initial population is ``x0`` itself, so the result is never worse than the start.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

__all__ = ["DEResult", "differential_evolution"]


@dataclass
class DEResult:
    """Best vector ``x``, its objective ``fun``, best-so-far per generation, evaluations."""

    x: np.ndarray
    fun: float
    history: np.ndarray = field(repr=False)
    n_evals: int = 0


def _as_vec(name: str, v, n: int | None = None) -> np.ndarray:
    a = np.asarray(v, dtype=float).ravel()
    if n is not None and a.shape[0] != n:
        raise ValueError(f"differential_evolution: {name} has {a.shape[0]} entries, expected {n}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"differential_evolution: {name} contains NaN or infinite values")
    return a


def differential_evolution(
    objective: Callable[[np.ndarray], float],
    x0: Sequence[float],
    lower: Sequence[float],
    upper: Sequence[float],
    *,
    pop_size: int = 20,
    generations: int = 50,
    F: float = 0.5,
    CR: float = 0.9,
    init_spread: float = 0.1,
    seed: int | None = None,
    map_fn: Callable[[Callable, Iterable], Iterable] = map,
    progress: Callable[[int, float], None] | None = None,
    f0: float | None = None,
) -> DEResult:
    """Minimise ``objective`` over the box [lower, upper] starting around ``x0``.

    ``init_spread`` is the standard deviation of the initial population around x0 as a
    fraction of (upper - lower). ``progress(generation, best)`` is called after each
    generation (generation 0 = the initial population). Non-finite objective values are
    treated as +inf. ``f0``, if given, is the already known objective of ``x0`` (member 0 of the
    initial population): it is not evaluated again, so ``n_evals = pop_size * (generations + 1) - 1``.
    """
    x0 = _as_vec("x0", x0)
    d = x0.shape[0]
    lo = _as_vec("lower", lower, d)
    hi = _as_vec("upper", upper, d)
    if np.any(lo > hi):
        k = int(np.argmax(lo > hi))
        raise ValueError(f"differential_evolution: lower[{k}] = {lo[k]} > upper[{k}] = {hi[k]}")
    if pop_size < 4:
        raise ValueError(f"differential_evolution: pop_size must be >= 4 (DE/rand/1 needs 3 others), got {pop_size}")
    if generations < 0:
        raise ValueError(f"differential_evolution: generations must be >= 0, got {generations}")
    if not (0.0 < F <= 2.0):
        raise ValueError(f"differential_evolution: F must be in (0, 2], got {F}")
    if not (0.0 <= CR <= 1.0):
        raise ValueError(f"differential_evolution: CR must be in [0, 1], got {CR}")
    if init_spread < 0:
        raise ValueError(f"differential_evolution: init_spread must be >= 0, got {init_spread}")
    rng = np.random.default_rng(seed)
    x0 = np.clip(x0, lo, hi)
    span = hi - lo

    pop = x0 + init_spread * span * rng.standard_normal((pop_size, d))
    pop[0] = x0
    pop = np.clip(pop, lo, hi)

    def evaluate(vectors: np.ndarray) -> np.ndarray:
        vals = np.array([float(v) for v in map_fn(objective, [row.copy() for row in vectors])], dtype=float)
        vals[~np.isfinite(vals)] = np.inf
        return vals

    if f0 is None:
        fit = evaluate(pop)
        n_evals = pop_size
    else:
        fit = np.concatenate([[float(f0) if np.isfinite(f0) else np.inf], evaluate(pop[1:])])
        n_evals = pop_size - 1
    history = np.empty(generations + 1)
    best = int(np.argmin(fit))
    history[0] = fit[best]
    if progress is not None:
        progress(0, float(fit[best]))

    idx = np.arange(pop_size)
    for g in range(1, generations + 1):
        trials = np.empty_like(pop)
        for i in range(pop_size):
            r1, r2, r3 = rng.choice(idx[idx != i], size=3, replace=False)
            mutant = pop[r1] + F * (pop[r2] - pop[r3])
            cross = rng.random(d) < CR
            cross[rng.integers(d)] = True
            trial = np.where(cross, mutant, pop[i])
            low_bad = trial < lo
            high_bad = trial > hi
            if low_bad.any():
                trial[low_bad] = lo[low_bad] + rng.random(low_bad.sum()) * (pop[i][low_bad] - lo[low_bad])
            if high_bad.any():
                trial[high_bad] = hi[high_bad] - rng.random(high_bad.sum()) * (hi[high_bad] - pop[i][high_bad])
            trials[i] = trial
        tfit = evaluate(trials)
        n_evals += pop_size
        better = tfit <= fit
        pop[better] = trials[better]
        fit[better] = tfit[better]
        best = int(np.argmin(fit))
        history[g] = fit[best]
        if progress is not None:
            progress(g, float(fit[best]))

    return DEResult(x=pop[best].copy(), fun=float(fit[best]), history=history, n_evals=n_evals)
