"""fitting: recover material, lights and ambient from images of known geometry (optax + Gauss-Newton).

    result = fitting.fit(scene, targets, free=("ka", "kd", "ks", "n", "light_positions"), cameras=cams)
    result.material, result.lights, result.report   # values, uncertainty, identifiability

Modules: :mod:`fitting.params` (names, the one map to physical ranges,
initialisation), :mod:`fitting.objective` (rasterize once, deferred shading,
the loss), :mod:`fitting.solve` (multi-start Adam, Gauss-Newton refinement),
:mod:`fitting.report` (uncertainty, identifiability, errors against the
truth), :mod:`fitting.problems` (synthetic problems), :mod:`fitting.cli`
(``jaxshade fit``).
"""
from .params import DEFAULT_FREE, NAMES
from .report import Report, Truth, assign
from .solve import FitResult, StepInfo, fit

__all__ = ["fit", "FitResult", "StepInfo", "Report", "Truth", "assign", "NAMES", "DEFAULT_FREE"]
