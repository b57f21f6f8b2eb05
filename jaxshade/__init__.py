"""jaxshade: differentiable triangle-mesh shading and inverse lighting in JAX.

Everything a user needs is importable from here (``jaxshade.__all__``); the
submodules hold the internals and the stage-level helpers.
"""
from ._jit import (
    CompileStats,
    compiler_options,
    count_compiles,
    enable_compilation_cache,
    release_programs,
    set_xla_defaults,
)
from .batch import (
    DEFAULT_MEMORY_BUDGET,
    ChunkPlan,
    batch_plan,
    map_batched,
    pad_meshes,
    pad_scenes,
    parse_budget,
    render_cameras,
    render_cameras_numpy,
    render_scenes,
    render_scenes_numpy,
)
from .camera import camera_to_pixels, look_at, project, to_pixels, world_to_camera
from .color import ENCODINGS, linear_to_srgb, srgb_to_linear
from .errors import CapacityWarning, CompileLimitError, OptionError, SceneError
from .interpolate import interpolate
from .interreflection import Interreflection
from .lighting import (
    COATING_FIT,
    GGX_REFLECTION_SAMPLES,
    TERMS,
    coating_factor,
    ggx_reflection_transfer,
    ggx_specular,
    light_factors,
    spot_factor,
)
from .mesh import face_normals, load_mesh, save_mesh, vertex_normals
from .raster import WINDOW_SIZES, Fragments, RasterPlan, plan_raster, rasterize
from .raster.cull import culling_is_exact
from .raster.soft import SOFT_MODES, Soft, SoftFragments, composite_soft, soft_fragments
from .render import cast_scene, composite, render, render_with_fragments
from .replan import Replanner
from .scenes import cat_scene, data_path, default_scene, load_classic_npy, uv_sphere
from .shading import SHADERS, shade, shade_points
from .shadows import ShadowMaps, Shadows, environment_transfer, plan_shadows, shadow_maps, shadow_visibility
from .texture import sample_bilinear
from .types import (
    FALLOFFS,
    TEXTURE_WRAPS,
    Camera,
    Coating,
    DirectionalLights,
    Environment,
    Material,
    Mesh,
    PointLights,
    Scene,
)
from .validate import validate_scene

__version__ = "0.1.0"

__all__ = [
    # scene types and errors
    "Mesh", "Camera", "PointLights", "DirectionalLights", "Environment", "Coating", "Material", "Scene",
    "TEXTURE_WRAPS", "FALLOFFS",
    "SceneError", "OptionError", "CapacityWarning", "CompileLimitError",
    # rendering
    "render", "render_with_fragments", "validate_scene", "cast_scene", "SHADERS", "TERMS",
    # color encodings
    "ENCODINGS", "linear_to_srgb", "srgb_to_linear",
    # the stages
    "rasterize", "plan_raster", "RasterPlan", "Fragments", "WINDOW_SIZES", "culling_is_exact",
    "Soft", "SOFT_MODES", "SoftFragments", "soft_fragments", "composite_soft",
    "interpolate", "shade", "shade_points", "light_factors", "coating_factor", "COATING_FIT", "ggx_specular",
    "ggx_reflection_transfer", "GGX_REFLECTION_SAMPLES", "spot_factor",
    "sample_bilinear", "composite",
    # the bounce light
    "Interreflection",
    # shadows
    "Shadows", "plan_shadows", "ShadowMaps", "shadow_maps", "shadow_visibility", "environment_transfer",
    # cameras and meshes
    "look_at", "world_to_camera", "project", "to_pixels", "camera_to_pixels",
    "load_mesh", "save_mesh", "vertex_normals", "face_normals",
    # bundled scenes
    "cat_scene", "default_scene", "load_classic_npy", "uv_sphere", "data_path",
    # batches
    "render_cameras", "render_scenes", "render_cameras_numpy", "render_scenes_numpy", "batch_plan", "pad_scenes",
    "pad_meshes", "map_batched", "ChunkPlan", "parse_budget", "DEFAULT_MEMORY_BUDGET",
    # geometry in optimization loops
    "Replanner",
    # compilation
    "compiler_options", "enable_compilation_cache", "set_xla_defaults", "count_compiles", "CompileStats",
    "release_programs",
]
