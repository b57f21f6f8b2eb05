"""jaxshade: differentiable triangle-mesh shading and inverse lighting in JAX."""
from .errors import CapacityWarning, OptionError, SceneError
from .types import Camera, Material, Mesh, PointLights, Scene
from .raster import Fragments, RasterPlan, plan_raster, rasterize

__version__ = "0.1.0"
from .camera import look_at, project, to_pixels, world_to_camera
from .interpolate import interpolate
from .lighting import light_factors
from .mesh import face_normals, load_mesh, vertex_normals
from .render import composite, render, render_with_fragments
from .scenes import cat_scene, default_scene, load_classic_npy
from .shading import shade
from .texture import sample_bilinear
from .validate import validate_scene
from .raster.soft import Soft, SoftFragments, composite_soft, soft_fragments
from .replan import Replanner
from .batch import ChunkPlan, map_batched, pad_meshes, pad_scenes, render_cameras, render_scenes
from ._jit import compiler_options, enable_compilation_cache, set_xla_defaults
