"""fitting: recover material, lights and ambient -- and cameras, pose and shape -- from images (optax + Gauss-Newton).

    result = fitting.fit(scene, targets, free=("ka", "kd", "ks", "n", "light_positions"), cameras=cams)
    result.material, result.lights, result.report   # values, uncertainty, identifiability
    result = fitting.fit(scene, targets, free=("camera", "kd", "light_positions"), cameras=cams)
    result.cameras, result.report                   # refined camera poses (fitting.geometry)

Modules: :mod:`fitting.params` (names, the one map to physical ranges, initialisation),
:mod:`fitting.objective` (rasterize once, deferred shading, the loss), :mod:`fitting.solve` (multi-start Adam,
Gauss-Newton refinement), :mod:`fitting.geometry` (cameras, object pose, vertices: soft coverage with managed
capacities), :mod:`fitting.shape` (differentiable Chamfer and normal-consistency losses),
:mod:`fitting.report` (uncertainty, identifiability, errors against the truth), :mod:`fitting.problems`
(synthetic problems), :mod:`fitting.cli` (``jaxshade fit``).
"""
import inspect as _inspect

from . import solve as _solve
from .geometry import GEOMETRY_NAMES, FitDiverged, GeometryResult, Stage, fit_geometry, wants_geometry
from .params import DEFAULT_FREE, NAMES
from .report import Report, Truth, assign
from .solve import FitResult, StepInfo


def fit(scene, targets, **kwargs):
    """Fit the free parameters; with a geometry name in ``free`` (:data:`GEOMETRY_NAMES`) this is
    :func:`fitting.geometry.fit_geometry` (returns a :class:`GeometryResult`), else
    :func:`fitting.solve.fit` (returns a :class:`FitResult`). The appearance fit's documentation follows.
    """
    if wants_geometry(kwargs.get("free", ())):
        return fit_geometry(scene, targets, **kwargs)
    return _solve.fit(scene, targets, **kwargs)


fit.__doc__ = fit.__doc__ + "\n" + (_solve.fit.__doc__ or "")
fit.__signature__ = _inspect.signature(_solve.fit)

__all__ = ["fit", "fit_geometry", "FitResult", "GeometryResult", "FitDiverged", "Stage", "StepInfo", "Report",
           "Truth", "assign", "NAMES", "DEFAULT_FREE", "GEOMETRY_NAMES"]
