"""The damped Gauss-Newton step both refinements share (:func:`fitting.solve._refine` and the geometry fit's
Levenberg-Marquardt): normal equations with Marquardt scaling, solved for a growing damping."""
from __future__ import annotations

import numpy as np

__all__ = ["damped_steps"]


def damped_steps(J: np.ndarray, r: np.ndarray, mu: float, *, tries: int):
    """Yield ``(delta, mu)``: the Levenberg-Marquardt steps from residuals ``r`` [n] and Jacobian ``J``
    [n, p] (float64), for damping ``mu`` growing between tries (a caller that rejects a step resumes the
    iteration).

    ``delta`` [p] solves ``(H + mu diag(d)) delta = -g`` with ``H = J^T J``, ``g = J^T r`` and Marquardt's
    scaling ``d = diag(H)`` (floored at 1e-12 of its largest entry, so that a parameter without influence
    keeps a damped, finite step). A singular system multiplies ``mu`` by 10 and a rejected step by 6; each
    counts as one of the ``tries``. ``mu`` is the damping that made ``delta``.
    """
    g = J.T @ r
    H = J.T @ J
    d = np.diag(H).copy()
    d = np.maximum(d, 1e-12 * max(float(d.max(initial=0.0)), 1e-300))
    for _ in range(tries):
        try:
            delta = -np.linalg.solve(H + mu * np.diag(d), g)
        except np.linalg.LinAlgError:
            mu *= 10
            continue
        yield delta, mu
        mu *= 6
