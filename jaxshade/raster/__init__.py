"""Rasterization: from a mesh and a camera to per-pixel fragments."""
from .binning import WINDOW_SIZES, RasterPlan
from .hard import Fragments, plan_raster, rasterize

__all__ = ["WINDOW_SIZES", "RasterPlan", "Fragments", "plan_raster", "rasterize"]
