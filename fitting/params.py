"""Free and fixed parameters: names, shapes, the one map to physical ranges, initialisation.

Parameter names (the ``free=`` / ``fixed=`` vocabulary of :func:`fitting.fit`):

========================  =============  ===============================================
name                      shape          unconstrained -> physical (the only place)
========================  =============  ===============================================
``"ka"``, ``"kd"``,       [] or [3]      ``sigmoid(u)``: reflection coefficients in (0, 1)
``"ks"``
``"n"``                   []             ``exp(u)``: shininess > 0, optimized on a log scale
``"light_positions"``     [L, 3]         ``center + radius * u``: free, in units of the
                                         object's bounding sphere (so one learning rate
                                         suits every scene size)
``"light_intensities"``   [L, 3]         ``exp(u)``: > 0, log scale
``"ambient"``             [] or [3]      ``exp(u)``: > 0, log scale
``"light_directions"``    [D, 2]         identity: the stereographic chart (:func:`chart_to_direction`)
                                         of each directional light's direction, in the view
                                         basis of the fit (2 numbers per direction, no pole
                                         but the direction straight behind the object)
``"directional_``         [D, 3]         ``exp(u)``: > 0, log scale
intensities"``
``"environment"``         [9, 3]         identity: the SH radiance coefficients (the image
                                         is linear in them)
``"gain"``                [3] or []      ``exp(u)``: exposure / white balance, > 0: the
                                         surface radiance is multiplied by it before
                                         clipping and encoding
``"light_attenuation"``   [L, 3]         ``exp(u)``: falloff coefficients (c, l, q) >= 0
========================  =============  ===============================================

The last five exist when the scene has what they describe: directional lights, an environment, point lights
with falloff (a gain always: 1 unless fitted). A name the scene has nothing for is an :class:`OptionError`.

A material's :class:`jaxshade.Coating` (a plastic's diffuse lobe) and spot lights' cones are not names: a fit
holds them at the scene's values (the fixed values ``"coating_ior"``, ``"coating_roughness"``,
``"spot_directions"`` and ``"spot_angles"``, data of the model: other values share its compiled programs). A
GGX highlight (``Material(specular="ggx")``) is kept by the fixed key ``"specular_ggx"`` (an empty array: the
key is the static choice); ``ks`` is then its scale, and ``"n"`` changes nothing (leave it fixed).

The optimizer (Adam) works on the unconstrained ``u``; the Gauss-Newton
refinement and the uncertainty report work on the physical values
themselves, flattened into one vector in the order of :data:`NAMES`
(:meth:`ParamSpec.flatten`), with the physical bounds of :data:`BOUNDS`
enforced by projection.

The object frame (bounding-sphere ``center`` [3] and ``radius`` []) is data
(array leaves), not static configuration, so that the compiled step is shared
by every scene with the same array shapes.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxshade import Camera, Coating, DirectionalLights, Environment, Material, OptionError, PointLights, Scene
from jaxshade.environment import fibonacci_directions

__all__ = ["NAMES", "CLASSIC_NAMES", "COEFFICIENTS", "DEFAULT_FREE", "BOUNDS", "ParamSpec", "Frame", "make_spec",
           "object_frame", "to_physical", "to_unconstrained", "physical_from_scene", "default_init", "light_starts",
           "assemble", "assemble_extra", "view_basis", "chart_to_direction", "direction_to_chart",
           "direction_starts", "check_names", "check_init", "lighting_basis_guess",
           "fibonacci_sphere", "distinct_lights", "mirror_lights", "assignments", "dead_lights", "diffuse_misfit",
           "ranked_assignments", "revive_dead_lights"]

NAMES = ("ka", "kd", "ks", "n", "light_positions", "light_intensities", "ambient", "light_directions",
         "directional_intensities", "environment", "gain", "light_attenuation")
#: the names of the classic Phong model (a geometry fit frees only these)
CLASSIC_NAMES = NAMES[:7]
#: the names whose map is the identity (unbounded physical values)
_LINEAR = ("light_directions", "environment")
COEFFICIENTS = ("ka", "kd", "ks")
DEFAULT_FREE = ("ka", "kd", "ks", "n", "light_positions")

#: Physical bounds used by the projection in the Gauss-Newton refinement (and to clamp inputs to the inverse map).
BOUNDS = {"ka": (0.0, 1.0), "kd": (0.0, 1.0), "ks": (0.0, 1.0), "n": (1e-3, 1e4),
          "light_positions": (-np.inf, np.inf), "light_intensities": (0.0, np.inf), "ambient": (0.0, np.inf),
          "light_directions": (-np.inf, np.inf), "directional_intensities": (0.0, np.inf),
          "environment": (-np.inf, np.inf), "gain": (0.0, np.inf), "light_attenuation": (0.0, np.inf)}

#: Default initial values (material mid-range, shininess 10).
DEFAULT_INIT = {"ka": 0.3, "kd": 0.5, "ks": 0.5, "n": 10.0, "light_intensities": 1.0, "ambient": 0.3,
                "directional_intensities": 1.0, "gain": 1.0}
#: parameters a default start takes from the scene (the falloff, the environment): no neutral value fits all
#: Default radius of the shell the initial lights lie on, in bounding radii.
DEFAULT_SHELL = 3.0

_CHANNELS = "rgb"
_AXES = "xyz"
#: component names of the [L, k] parameters (default: channels)
_COMPONENTS = {"light_positions": _AXES, "light_directions": "st", "light_attenuation": "clq"}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frame:
    """The object's bounding sphere: ``center`` float [3], ``radius`` float []; and the view basis ``basis``
    float [3, 3] (rows e1, e2, a: a the unit axis toward the cameras), the chart of light directions."""

    center: jnp.ndarray
    radius: jnp.ndarray
    basis: jnp.ndarray = None


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """Which parameters are free, and the shape of each (static, hashable).

    Attributes:
      free: free parameter names, in the order of :data:`NAMES`.
      shapes: ((name, shape), ...) for every parameter of :data:`NAMES`
        (free or fixed): () or (3,) for coefficients and ambient, (L, 3) for lights.
    """

    free: tuple
    shapes: tuple

    def shape(self, name: str) -> tuple:
        return dict(self.shapes)[name]

    @property
    def num_lights(self) -> int:
        return self.shape("light_positions")[0]

    @property
    def size(self) -> int:
        """Number of free scalars."""
        return int(sum(int(np.prod(self.shape(n))) for n in self.free))

    def flatten(self, phys: Mapping[str, Any]):
        """Free physical values -> one vector [size] (order of :data:`NAMES`, C order within a parameter)."""
        parts = [jnp.ravel(jnp.asarray(phys[n])) for n in self.free]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,))

    def unflatten(self, vec) -> dict:
        """Inverse of :meth:`flatten`."""
        out, k = {}, 0
        for n in self.free:
            shp = self.shape(n)
            size = int(np.prod(shp))
            out[n] = vec[k:k + size].reshape(shp)  # a NumPy vector stays NumPy (no device dispatch)
            k += size
        return out

    def labels(self) -> list[str]:
        """A label per free scalar: ``ka``, ``kd[g]``, ``light_positions[1].z``, ..."""
        out = []
        for n in self.free:
            shp = self.shape(n)
            if shp == ():
                out.append(n)
            elif len(shp) == 1:
                out += [f"{n}[{_CHANNELS[c]}]" for c in range(shp[0])]
            else:
                comp = _COMPONENTS.get(n, _CHANNELS)
                out += [f"{n}[{j}].{comp[c]}" for j in range(shp[0]) for c in range(shp[1])]
        return out

    def owners(self) -> list[tuple[str, int | None, int | None]]:
        """For each free scalar: (parameter name, light index or None, component index or None)."""
        out = []
        for n in self.free:
            shp = self.shape(n)
            if shp == ():
                out.append((n, None, None))
            elif len(shp) == 1:
                out += [(n, None, c) for c in range(shp[0])]
            else:
                out += [(n, j, c) for j in range(shp[0]) for c in range(shp[1])]
        return out

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper physical bounds per free scalar, float64 [size] each."""
        lo, hi = [], []
        for n, _, _ in self.owners():
            lo.append(BOUNDS[n][0])
            hi.append(BOUNDS[n][1])
        return np.asarray(lo, np.float64), np.asarray(hi, np.float64)


def _check_known(names, role: str) -> None:
    """Raise OptionError naming the entries of ``names`` (an iterable of parameter names given as ``role``:
    "free", "fixed", "init") that are not in :data:`NAMES`."""
    bad = [n for n in names if n not in NAMES]
    if bad:
        raise OptionError(f"unknown {role} parameter(s) {bad}: choose from {NAMES}")


def check_names(free: Sequence[str], fixed: Mapping[str, Any] | None) -> tuple[tuple, dict]:
    """Validate ``free`` and ``fixed``; returns (free in canonical order, fixed dict).

    Raises:
      OptionError: an unknown name, a repeated name, or a name both free and fixed.
    """
    if isinstance(free, str):
        free = (free,)
    try:
        free = tuple(free)
    except TypeError:
        raise OptionError(f"free must be a sequence of parameter names from {NAMES}, got {free!r}") from None
    fixed = dict(fixed or {})
    _check_known(free, "free")
    _check_known(fixed, "fixed")
    dup = sorted({n for n in free if free.count(n) > 1})
    if dup:
        raise OptionError(f"parameter(s) {dup} listed more than once in free")
    both = [n for n in NAMES if n in free and n in fixed]
    if both:
        raise OptionError(f"parameter(s) {both} are both free and fixed: a parameter is either optimized (free=) "
                          "or held at a given value (fixed=), not both")
    if not free:
        raise OptionError("nothing to fit: free is empty")
    return tuple(n for n in NAMES if n in free), fixed


def physical_from_scene(scene: Scene, basis=None) -> dict:
    """The physical values of every parameter a scene has (JAX arrays; see the module table): the light
    directions in the chart of ``basis`` (:func:`view_basis`; default: that of the scene's camera)."""
    m = scene.material
    out = {"ka": m.ka, "kd": m.kd, "ks": m.ks, "n": m.n, "light_positions": scene.lights.positions,
           "light_intensities": scene.lights.intensities, "ambient": scene.ambient,
           "gain": jnp.ones((), scene.mesh.verts.dtype)}
    if scene.directional is not None:
        b = view_basis(scene) if basis is None else basis
        out["light_directions"] = direction_to_chart(scene.directional.directions, b)
        out["directional_intensities"] = scene.directional.intensities
    if scene.environment is not None:
        out["environment"] = scene.environment.sh
    if scene.lights.attenuation is not None:
        out["light_attenuation"] = scene.lights.attenuation
    return out


def _missing_kind(name: str) -> str:
    """What a scene needs before ``name`` can be fitted or fixed."""
    return {"light_directions": "directional lights (Scene(directional=jaxshade.DirectionalLights(...)))",
            "directional_intensities": "directional lights (Scene(directional=jaxshade.DirectionalLights(...)))",
            "environment": "an environment (Scene(environment=jaxshade.Environment.constant(0.1)), say)",
            "light_attenuation": "point lights with falloff (PointLights(attenuation='inverse_square'), say)"}[name]


# ----------------------------------------------------------------------------- the chart of light directions
def view_basis(scene: Scene, cameras: Sequence[Camera] | None = None) -> np.ndarray:
    """float64 [3, 3]: rows e1, e2, a with ``a`` the unit axis from the object's center toward the cameras
    (their mean; default: the scene's camera) and e1, e2 completing a right-handed frame."""
    c = np.asarray(_center_radius(scene)[0], np.float64)
    cams = [scene.camera] if not cameras else list(cameras)
    d = np.sum([_unit(np.asarray(cam.eye, np.float64) - c) for cam in cams], axis=0)
    a = _unit(d if np.linalg.norm(d) > 1e-6 else np.asarray(cams[0].eye, np.float64) - c)
    e1, e2 = _basis(a)
    return np.stack([e1, e2, a])


def _xp(*arrays):
    """jax.numpy if any of ``arrays`` is a JAX array (or tracer), else NumPy (float64 on the host)."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def chart_to_direction(s, basis):
    """Unit directions float [..., 3] of stereographic chart coordinates ``s`` float [..., 2]:
    ``d = (2 s1 e1 + 2 s2 e2 + (1 - |s|^2) a) / (1 + |s|^2)``. ``s = 0`` is the view axis ``a``; |s| = 1 is
    90 degrees off it; the one point the chart misses is ``-a``, light from straight behind the object,
    which lights nothing the cameras see. Smooth everywhere (no gradient singularity). NumPy in, NumPy out."""
    xp = _xp(s, basis)
    s, b = xp.asarray(s), xp.asarray(basis)
    q = (s * s).sum(-1, keepdims=True)
    return (2 * s[..., :1] * b[0] + 2 * s[..., 1:2] * b[1] + (1 - q) * b[2]) / (1 + q)


def direction_to_chart(d, basis):
    """Inverse of :func:`chart_to_direction` for directions float [..., 3] (need not be unit): float [..., 2].
    A direction within 1e-6 of ``-a`` is moved off it first."""
    xp = _xp(d, basis)
    d, b = xp.asarray(d), xp.asarray(basis)
    d = d / xp.linalg.norm(d, axis=-1, keepdims=True)
    z = xp.maximum(d @ b[2], -1 + 1e-6)
    return xp.stack([d @ b[0], d @ b[1]], axis=-1) / (1 + z)[..., None]


def direction_starts(basis, num_lights: int, starts: int, *, seed: int = 0, guess=None) -> np.ndarray:
    """Initial directions of D directional lights for each start: float64 [starts, D, 3].

    The first start is ``guess`` [D, 3] when given; the others are directions of a Fibonacci lattice on the
    side of the cameras (at most 80 degrees from the view axis), a different one for each light, in an order
    drawn with ``seed``."""
    b = np.asarray(basis, np.float64)
    lattice = fibonacci_sphere(max(8 * starts * max(num_lights, 1), 64))
    lattice = lattice[lattice @ b[2] > np.cos(np.deg2rad(80.0))]
    rng = np.random.default_rng(seed)
    out = np.stack([lattice[rng.choice(len(lattice), num_lights, replace=False)] for _ in range(starts)])
    if guess is not None and starts:
        out[0] = _unit(np.asarray(guess, np.float64).reshape(num_lights, 3))
    return out


def _coerce(name: str, value, shape: tuple, dtype, basis=None) -> jnp.ndarray:
    a = np.asarray(value, np.float64)
    if name == "light_directions" and a.shape[-1:] == (3,):  # directions given as vectors: their chart
        if not (np.all(np.isfinite(a)) and np.all(np.linalg.norm(a, axis=-1) > 0)):
            raise OptionError(f"light_directions must be finite non-zero direction vectors, got {value!r}")
        a = np.asarray(direction_to_chart(a, basis), np.float64)
    if not np.all(np.isfinite(a)):
        raise OptionError(f"value for {name} must be finite, got {value!r}")
    if a.shape == (1,) and shape == ():
        a = a.reshape(())
    try:
        a = np.broadcast_to(a, shape)
    except ValueError:
        raise OptionError(f"value for {name} has shape {a.shape}, which does not fit the parameter's shape {shape}"
                          ) from None
    lo, hi = BOUNDS[name]
    if np.any(a < lo) or np.any(a > hi) or (name == "n" and np.any(a <= 0)):
        raise OptionError(f"value for {name} is outside its range [{lo}, {hi}]: {value!r}")
    return jnp.asarray(a, dtype)


def make_spec(scene: Scene, free: Sequence[str], *, fixed: Mapping[str, Any] | None = None,
              rgb: Sequence[str] | None = None, basis=None) -> tuple[ParamSpec, dict]:
    """The parameter spec of a fit and the fixed physical values.

    Args:
      scene: supplies the number of lights and every value that is neither free nor in ``fixed``.
      free: names of the free parameters.
      fixed: {name: value} overriding scene values of non-free parameters (``light_directions`` as direction
        vectors [D, 3] or chart coordinates [D, 2]).
      rgb: names among ka, kd, ks, ambient, gain fitted per channel ([3]); default: the
        shape the scene's value has (a free gain: per channel).
      basis: the view basis of the direction chart (:func:`view_basis`; default: the scene camera's).
    Returns:
      (:class:`ParamSpec`, {name: physical value} for every parameter the scene has; free ones
      hold the scene's value, used only with ``init="scene"``). The values also hold ``"direction_basis"``
      [3, 3] (the chart's basis) when the scene has directional lights.
    """
    free, fixed = check_names(free, fixed)
    rgb = None if rgb is None else tuple(rgb)
    if rgb is not None:
        bad = [n for n in rgb if n not in ("ka", "kd", "ks", "ambient", "gain")]
        if bad:
            raise OptionError(f"rgb= accepts ka, kd, ks, ambient, gain; got {bad}")
    dt = scene.mesh.verts.dtype
    basis = np.asarray(view_basis(scene) if basis is None else basis, np.float64)
    values = physical_from_scene(scene, basis)
    absent = [n for n in (*free, *fixed) if n not in values]
    if absent:
        raise OptionError(f"parameter {absent[0]!r} needs a scene with {_missing_kind(absent[0])}")
    L = scene.lights.num_lights
    shapes, out = {}, {}
    for n in NAMES:
        if n not in values or (n == "gain" and n not in free and n not in fixed):  # no gain: none traced
            continue
        v = fixed[n] if n in fixed else values[n]
        vshape = tuple(np.shape(v))
        vshape = () if vshape in ((), (1,)) else vshape
        if n in ("light_positions", "light_intensities", "light_attenuation"):
            shp = (L, 3)
        elif n in ("light_directions", "directional_intensities"):
            shp = (scene.directional.num_lights, 2 if n == "light_directions" else 3)
        elif n == "environment":
            shp = (9, 3)
        elif n == "n":
            shp = ()
        elif n in free and rgb is not None:
            shp = (3,) if n in rgb else ()
        elif n == "gain" and n in free:
            shp = (3,)
        else:
            shp = vshape
        if shp == () and vshape == (3,):  # a free grey parameter started from an RGB scene value
            v = np.mean(np.asarray(v, np.float64))
        shapes[n] = shp
        out[n] = _coerce(n, v, shp, dt, basis)
    if "light_directions" in out:
        out["direction_basis"] = jnp.asarray(basis, dt)
    for name, x in _held(scene).items():  # held fixed (see the module docstring)
        out[name] = jnp.asarray(x, dt)
    return ParamSpec(free=free, shapes=tuple((n, shapes[n]) for n in NAMES if n in shapes)), out


def _held(scene: Scene) -> dict:
    """The model's parts a fit holds at the scene's values, where the scene has them: its coating, its spot
    lights' cones."""
    out = {}
    if scene.material.coating is not None:
        out["coating_ior"], out["coating_roughness"] = scene.material.coating.ior, scene.material.coating.roughness
    if scene.material.specular == "ggx":  # a marker: the key's presence (static) is the lobe, its value unused
        out["specular_ggx"] = np.zeros((0,))
    if scene.lights.spot_directions is not None:
        out["spot_directions"], out["spot_angles"] = scene.lights.spot_directions, scene.lights.spot_angles
    return out


def _center_radius(scene: Scene) -> tuple[np.ndarray, float]:
    v = np.asarray(scene.mesh.verts, np.float64)
    used = np.unique(np.asarray(scene.mesh.faces).reshape(-1))
    v = v[used] if used.size else v
    lo, hi = v.min(0), v.max(0)
    c = (lo + hi) / 2
    r = float(np.max(np.linalg.norm(v - c, axis=1))) if len(v) else 1.0
    return c, (r if r > 0 else 1.0)


def object_frame(scene: Scene, cameras: Sequence[Camera] | None = None) -> Frame:
    """The bounding sphere of the mesh (center of the bounding box, radius to the farthest vertex) and the
    view basis of ``cameras`` (default: the scene's camera; :func:`view_basis`)."""
    c, r = _center_radius(scene)
    dt = scene.mesh.verts.dtype
    return Frame(center=jnp.asarray(c, dt), radius=jnp.asarray(r, dt),
                 basis=jnp.asarray(view_basis(scene, cameras), dt))


# ----------------------------------------------------------------------------- the map (the one place)
def to_physical(u: Mapping[str, jnp.ndarray], frame: Frame) -> dict:
    """Unconstrained values -> physical values (see the module table). Works on any leading batch axes."""
    out = {}
    for n, x in u.items():
        if n in COEFFICIENTS:
            out[n] = jax.nn.sigmoid(x)
        elif n == "light_positions":
            out[n] = frame.center + frame.radius * x
        elif n in _LINEAR:
            out[n] = x
        else:  # n, intensities, ambient, gain, attenuation
            out[n] = jnp.exp(x)
    return out


def to_unconstrained(phys: Mapping[str, Any], frame: Frame) -> dict:
    """Physical values -> unconstrained values (inverse of :func:`to_physical`).

    Values on a bound (a coefficient of exactly 0 or 1, zero intensity) are
    moved inside by 1e-6 (relative for the log-scale parameters) first.
    """
    out = {}
    for n, x in phys.items():
        x = jnp.asarray(x)
        if n in COEFFICIENTS:
            x = jnp.clip(x, 1e-6, 1 - 1e-6)
            out[n] = jnp.log(x) - jnp.log1p(-x)
        elif n == "light_positions":
            out[n] = (x - frame.center) / frame.radius
        elif n in _LINEAR:
            out[n] = x
        else:
            out[n] = jnp.log(jnp.maximum(x, 1e-6))
    return out


def assemble(phys: Mapping[str, jnp.ndarray], fixed: Mapping[str, jnp.ndarray]) -> tuple[Material, PointLights,
                                                                                          jnp.ndarray]:
    """(Material, PointLights, ambient) from free physical values, completed with the fixed ones (and the
    scene's light falloff, ``light_attenuation`` [L, 3], spot cones and coating, where :func:`make_spec` found
    them)."""
    v = {**fixed, **phys}
    coating = Coating(ior=v["coating_ior"], roughness=v["coating_roughness"]) if "coating_ior" in v else None
    mat = Material(ka=v["ka"], kd=v["kd"], ks=v["ks"], n=v["n"], coating=coating,
                   specular="ggx" if "specular_ggx" in v else "phong")
    lights = PointLights(positions=v["light_positions"], intensities=v["light_intensities"],
                         attenuation=v.get("light_attenuation"), spot_directions=v.get("spot_directions"),
                         spot_angles=v.get("spot_angles"))
    return mat, lights, v["ambient"]


def assemble_extra(phys: Mapping[str, jnp.ndarray], fixed: Mapping[str, jnp.ndarray]) -> dict:
    """The rest of the model (:func:`fitting.objective.predict`'s ``extra``): {"directional":
    DirectionalLights, "environment": Environment, "gain": float [] or [3]}, each where the scene has it (a
    gain where it is free or fixed, :func:`make_spec`)."""
    v = {**fixed, **phys}
    out = {}
    if "light_directions" in v:
        out["directional"] = DirectionalLights(directions=chart_to_direction(v["light_directions"],
                                                                             v["direction_basis"]),
                                               intensities=v["directional_intensities"])
    if "environment" in v:
        out["environment"] = Environment(sh=v["environment"])
    if "gain" in v:
        out["gain"] = v["gain"]
    return out


# ----------------------------------------------------------------------------- initialisation
def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _view_axis(frame: Frame, cameras: Sequence[Camera]) -> np.ndarray:
    """Unit vector from the object center toward the cameras (mean over views)."""
    c = np.asarray(frame.center, np.float64)
    d = np.sum([_unit(np.asarray(cam.eye, np.float64) - c) for cam in cameras], axis=0)
    if np.linalg.norm(d) < 1e-6:
        d = np.asarray(cameras[0].eye, np.float64) - c
    return _unit(d)


def _basis(axis):
    helper = np.array([0.0, 1.0, 0.0]) if abs(axis[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = _unit(np.cross(axis, helper))
    w = np.cross(axis, u)
    return u, w


#: ``k`` nearly uniform unit vectors, float64 [k, 3] (a Fibonacci lattice)
fibonacci_sphere = fibonacci_directions


def _nnls(G: np.ndarray, h: np.ndarray, iters: int = 3000) -> np.ndarray:
    """min_w 0.5 w^T G w - h^T w subject to w >= 0 (accelerated projected gradient)."""
    v = np.ones(G.shape[0])
    for _ in range(50):  # power iteration for the largest eigenvalue (a LAPACK eigensolver is slower here)
        v = G @ v
        v /= max(np.linalg.norm(v), 1e-300)
    lip = 1.05 * float(v @ G @ v) if G.size else 1.0  # (5% margin: the iteration approaches from below)
    if not lip > 0:
        return np.zeros_like(h)
    w = np.zeros_like(h)
    y, t = w.copy(), 1.0
    for _ in range(iters):
        w_new = np.maximum(y - (G @ y - h) / lip, 0.0)
        t_new = (1 + np.sqrt(1 + 4 * t * t)) / 2
        y = w_new + (t - 1) / t_new * (w_new - w)
        w, t = w_new, t_new
    return w


def lighting_basis_guess(points, normals, colors, target, frame: Frame, num_lights: int, *,
                         directions: int = 128, radii: Sequence[float] = (2.0, 3.0, 4.5),
                         separation_deg: float = 20.0, max_samples: int = 4096, seed: int = 0,
                         intensities=None) -> np.ndarray | None:
    """A data-driven first guess of the light positions: float64 [L, 3], or None.

    The diffuse image is linear in the intensities of lights at fixed
    positions. With candidate lights at ``directions`` directions (a Fibonacci
    sphere) times ``radii`` bounding radii from the center, the non-negative
    least-squares fit of the target by ``color * max(N . L_k, 0)`` per candidate
    (plus an ambient ``color`` term) puts weight where light comes from; the
    ``num_lights`` heaviest directions, at least ``separation_deg`` apart, are
    the guess, each at its heaviest radius. Specular highlights and saturated
    pixels (left out) only perturb it: it is a starting point for the optimizer.

    With ``intensities`` (float [L, 3], known and distinct: colored lights) every candidate is one of the
    lights, ``color * I_l * max(N . L_k, 0)`` (at most 1024 samples, one radius (3), 1.5 x the directions):
    the colors tell the lights apart, so lights closer than ``separation_deg`` are found too, and light ``l``
    of the guess is the heaviest candidate of light ``l`` (the assignment).

    Args:
      points, normals, colors, target: float [Q, 3] surface point, (unnormalized)
        normal, surface color and target color of every sample (rows with a
        zero normal are padding).
    """
    p = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    col = np.asarray(colors, np.float64)
    t = np.asarray(target, np.float64)
    nn = np.linalg.norm(n, axis=1)
    ok = (nn > 1e-12) & (t.max(1) < 0.995)
    if ok.sum() < 8 or num_lights < 1:
        return None
    colored = intensities is not None
    if colored:
        directions, radii, max_samples = 3 * directions // 2, (3.0,), min(max_samples, 1024)
    idx = np.nonzero(ok)[0]
    if idx.size > max_samples:
        idx = np.random.default_rng(seed).choice(idx, max_samples, replace=False)
    p, n, col, t = p[idx], n[idx] / nn[idx, None], col[idx], t[idx]
    c = np.asarray(frame.center, np.float64)
    R = float(frame.radius)
    dirs = fibonacci_sphere(directions)
    tints = np.asarray(intensities, np.float64).reshape(num_lights, 3) if colored else np.ones((1, 3))
    ndl = []
    for r in radii:
        L = (c + r * R * dirs)[None] - p[:, None]  # [Q, K, 3]
        L /= np.linalg.norm(L, axis=-1, keepdims=True)
        ndl.append(np.maximum(np.einsum("qd,qkd->qk", n, L), 0.0))
    ndl = np.concatenate(ndl, axis=1)  # [Q, radii * K]
    # basis columns: ambient color, then color * tint_l * ndl_k for every (tint l, candidate k); the Gram matrix
    # sum_c tint_lc tint_mc (ndl^T diag(color_c^2) ndl) is assembled per channel, never forming the basis
    cc = np.stack([(ndl * col[:, ch, None] ** 2).T @ ndl for ch in range(3)])  # [3, K', K']
    G = np.einsum("lc,mc,ckj->lkmj", tints, tints, cc).reshape(len(tints) * ndl.shape[1], -1)
    ga = np.einsum("qc,lc,qk->lk", col * col, tints, ndl).reshape(-1)  # ambient x candidates
    G = np.block([[np.array([[np.sum(col * col)]]), ga[None]], [ga[:, None], G]])
    h = np.concatenate([[np.sum(col * t)], np.einsum("qc,lc,qk->lk", col * t, tints, ndl).reshape(-1)])
    w = _nnls(G, h, iters=1500 if colored else 3000)
    wr = w[1:].reshape(len(tints), len(radii), directions)  # [light (or 1), radius, direction]
    if colored:
        out = []
        for l in range(num_lights):
            total = wr[l].sum(0)
            k = int(np.argmax(total)) if np.any(total > 0) else int(np.argmax(dirs @ dirs[0]))
            out.append(c + radii[int(np.argmax(wr[l][:, k]))] * R * dirs[k])
        return np.stack(out) if np.any(wr > 0) else None
    wr = wr[0]
    total = wr.sum(0)
    if not np.any(total > 0):
        return None
    cos_sep = np.cos(np.deg2rad(separation_deg))
    chosen = []
    for k in np.argsort(-total):
        if total[k] <= 0 or len(chosen) == num_lights:
            break
        if all(dirs[k] @ dirs[j] < cos_sep for j in chosen):
            chosen.append(int(k))
    while len(chosen) < num_lights:  # fewer distinct peaks than lights: spread the rest around the first
        chosen.append(int(np.argsort(dirs @ dirs[chosen[0]])[len(chosen) * directions // (num_lights + 1)]))
    out = [c + radii[int(np.argmax(wr[:, k]))] * R * dirs[k] for k in chosen]
    return np.stack(out)


def distinct_lights(spec: ParamSpec, values: Mapping[str, Any]) -> bool:
    """Whether the lights are not interchangeable: fixed intensities that differ between lights (swapping two
    lights' positions then changes the images, so a start is positions *and* an assignment of lights to them)."""
    if spec.num_lights < 2 or "light_intensities" in spec.free:
        return False
    inten = np.asarray(values["light_intensities"], np.float64).reshape(spec.num_lights, 3)
    scale = max(float(np.abs(inten).max()), 1e-12)
    return bool(np.any(np.abs(inten - inten[:1]) > 1e-6 * scale))


def mirror_lights(positions: np.ndarray, frame: Frame, cameras: Sequence[Camera]) -> np.ndarray:
    """Every light reflected through the plane through the center perpendicular to the view axis
    (front <-> back, the set a diffuse image confuses most easily), float64 [..., L, 3]."""
    c = np.asarray(frame.center, np.float64)
    axis = _view_axis(frame, cameras)
    off = np.asarray(positions, np.float64) - c
    return c + off - 2 * (off @ axis)[..., None] * axis


def assignments(num_lights: int, *, limit: int = 24, seed: int = 0) -> list[tuple[int, ...]]:
    """Orders of the lights to try: all ``L!`` permutations (identity first) when ``L! <= limit``, else the
    identity and ``limit - 1`` distinct ones drawn with ``seed``."""
    if math.factorial(num_lights) <= limit:
        return list(itertools.permutations(range(num_lights)))
    rng = np.random.default_rng(seed)
    out = [tuple(range(num_lights))]
    while len(out) < limit:
        q = tuple(int(i) for i in rng.permutation(num_lights))
        if q not in out:
            out.append(q)
    return out


def dead_lights(positions, points, normals) -> np.ndarray:
    """bool [..., L]: lights that light none of the samples (N . L <= 0 at every surface point), whose diffuse and
    specular terms, and so their gradients, vanish.

    Args:
      positions: float [..., L, 3]; points, normals: float [Q, 3] surface samples (zero normals: padding).
    """
    p = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    ok = np.linalg.norm(n, axis=1) > 1e-12
    p, n = p[ok], n[ok]
    pos = np.asarray(positions, np.float64)
    if len(p) == 0:
        return np.zeros(pos.shape[:-1], bool)
    # N.(x - p) > 0 for some sample <=> max_q (N_q . x - N_q . p_q) > 0; one light at a time (memory O(Q))
    offset = np.sum(n * p, axis=1)
    flat = pos.reshape(-1, 3)
    lit = np.array([bool(np.any(n @ x > offset)) for x in flat], bool)
    return ~lit.reshape(pos.shape[:-1])


def revive_dead_lights(positions, surface: tuple, frame: Frame, *, preferred=None, shell: float = DEFAULT_SHELL,
                       seed: int = 0) -> tuple[np.ndarray, int]:
    """Move every dead light (:func:`dead_lights`: it lights no sample, so no gradient can move it) to a lit place.

    Light ``l`` goes to ``preferred[l]`` (e.g. the best assignment of the lighting-basis guess) when that
    lights some sample, else to a random direction on the shell of ``shell`` bounding radii that does.

    Args:
      positions: float [S, L, 3] light positions of every start; surface: (points, normals) float [Q, 3].
      preferred: float [L, 3] or None.
    Returns:
      (positions float64 [S, L, 3], number of lights moved).
    """
    pos = np.array(positions, np.float64)
    dead = dead_lights(pos, *surface)
    if not dead.any():
        return pos, 0
    rng = np.random.default_rng(seed)
    c = np.asarray(frame.center, np.float64)
    R = float(frame.radius) * shell
    pref_ok = None if preferred is None else ~dead_lights(np.asarray(preferred, np.float64), *surface)
    for s, l in zip(*np.nonzero(dead)):
        if pref_ok is not None and pref_ok[l]:
            pos[s, l] = preferred[l]
            continue
        for _ in range(50):
            cand = c + R * _unit(rng.normal(size=3))
            if not dead_lights(cand[None], *surface)[0]:
                pos[s, l] = cand
                break
    return pos, int(dead.sum())


def light_starts(frame: Frame, cameras: Sequence[Camera], num_lights: int, starts: int, *, seed: int = 0,
                 shell: float = DEFAULT_SHELL, guess: np.ndarray | None = None,
                 candidates: Sequence[np.ndarray] | None = None, surface: tuple | None = None) -> np.ndarray:
    """Initial light positions for each start: float64 [starts, L, 3].

    The leading starts are ``candidates`` (light sets [L, 3], best first, e.g. the guess under every
    assignment of colored lights and mirrored, :func:`ranked_assignments`; at most half of the starts), else
    ``guess`` (e.g. :func:`lighting_basis_guess`) and its *mirror* (:func:`mirror_lights`), else the lights
    spread around the direction of the cameras, 50 degrees off it, on the shell of radius ``shell``
    bounding radii. After them, every second start is the mirror of the previous one; with a guess or
    candidates, a quarter of the others perturb the first (each light turned by about 20 degrees, its
    distance scaled by up to 1.5); the rest are random directions on the shell (uniform on the sphere,
    seeded). With ``surface`` = (points, normals) of the visible samples, a random
    light that would light none of them (:func:`dead_lights`: it would get no gradient) is drawn again.
    """
    c = np.asarray(frame.center, np.float64)
    R = float(frame.radius) * shell
    axis = _view_axis(frame, cameras)
    u, w = _basis(axis)
    rng = np.random.default_rng(seed)
    lead = [np.asarray(x, np.float64).reshape(num_lights, 3) for x in (candidates or [])][:max(1, starts // 2)]
    if guess is not None and not lead:
        g = np.asarray(guess, np.float64).reshape(num_lights, 3)
        lead = [g, mirror_lights(g, frame, cameras)]
    base = lead[0] if lead else None

    def random_lights():
        out = c + R * _unit(rng.normal(size=(num_lights, 3)))
        if surface is not None:
            for _ in range(20):
                dead = dead_lights(out, *surface)
                if not dead.any():
                    break
                out[dead] = c + R * _unit(rng.normal(size=(int(dead.sum()), 3)))
        return out

    out = []
    for s in range(starts):
        k = s - len(lead)  # index among the starts after the leading ones
        if k < 0:
            out.append(lead[s])
        elif s == 0:
            ang = 2 * np.pi * (np.arange(num_lights) / max(num_lights, 1)) + np.pi / 4
            tilt = np.deg2rad(50.0) if num_lights > 0 else 0.0
            dirs = (np.cos(tilt) * axis[None] + np.sin(tilt) * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w))
            out.append(c + R * _unit(dirs))
        elif k % 2 == 1 or (not lead and s % 2 == 1):
            out.append(mirror_lights(out[-1], frame, cameras))
        elif base is not None and k % 8 == 0:
            g = base - c
            d = np.linalg.norm(g, axis=1, keepdims=True)
            dirs = _unit(g / d + 0.35 * rng.normal(size=g.shape))
            out.append(c + dirs * d * np.exp(rng.uniform(-0.4, 0.4, (num_lights, 1))))
        else:
            out.append(random_lights())
    return np.stack(out) if out else np.zeros((0, num_lights, 3))


def diffuse_misfit(points, normals, colors, target, light_sets, intensities, ambient, *, max_samples: int = 2048,
                   seed: int = 0) -> np.ndarray:
    """How well each light set explains the target's diffuse shading: float64 [S] (mean squared residual).

    For each set [L, 3] of light positions (light k with intensity ``intensities[k]``), the best
    ``ka, kd >= 0`` of ``color * (ka * ambient + kd * sum_k I_k max(N . L_k, 0))`` is found by least squares
    (specular highlights and saturated pixels only perturb it): a cheap score that tells the assignments of
    colored lights apart before any optimization.

    Args:
      points, normals, colors, target: float [Q, 3] (zero normals: padding); light_sets: float [S, L, 3];
      intensities: float [L, 3]; ambient: float [] or [3].
      max_samples: at most this many samples are used (drawn with ``seed``).
    """
    p, n, col, t = (np.asarray(x, np.float64) for x in (points, normals, colors, target))
    nn = np.linalg.norm(n, axis=1)
    idx = np.nonzero((nn > 1e-12) & (t.max(1) < 0.995))[0]
    if idx.size > max_samples:
        idx = np.random.default_rng(seed).choice(idx, max_samples, replace=False)
    p, n, col, t = p[idx], n[idx] / nn[idx, None], col[idx], t[idx]
    sets = np.asarray(light_sets, np.float64)
    I = np.asarray(intensities, np.float64)
    amb = np.broadcast_to(np.asarray(ambient, np.float64), (3,))
    L = sets[:, None] - p[None, :, None]  # [S, Q, L, 3]
    L = L / np.maximum(np.linalg.norm(L, axis=-1, keepdims=True), 1e-300)
    ndl = np.maximum(np.einsum("qd,sqld->sql", n, L), 0.0)
    diff = col[None] * np.einsum("sql,lc->sqc", ndl, I)  # [S, Q, 3]
    amb_b = (col * amb).reshape(-1)
    out = np.empty(len(sets))
    for s in range(len(sets)):
        A = np.stack([amb_b, diff[s].reshape(-1)], 1)
        coef = np.maximum(np.linalg.lstsq(A, t.reshape(-1), rcond=None)[0], 0.0)
        r = A @ coef - t.reshape(-1)
        out[s] = float(r @ r) / max(r.size, 1)
    return out


def ranked_assignments(guess, points, normals, colors, target, frame: Frame, cameras: Sequence[Camera],
                       intensities, ambient, *, limit: int = 24, seed: int = 0) -> list[np.ndarray]:
    """The guess's positions under every assignment of the (distinct) lights to them (:func:`assignments`),
    and the same mirrored (:func:`mirror_lights`), best :func:`diffuse_misfit` first: list of float64 [L, 3]."""
    g = np.asarray(guess, np.float64)
    sets = [g[list(q)] for q in assignments(len(g), limit=limit, seed=seed)]
    sets = np.stack(sets + [mirror_lights(s, frame, cameras) for s in sets])
    score = diffuse_misfit(points, normals, colors, target, sets, intensities, ambient)
    return [sets[i] for i in np.argsort(score, kind="stable")]


def check_init(init: Any, free: Sequence[str]) -> None:
    """Raise OptionError unless ``init`` is None, "scene" or a dict of free parameter names."""
    if init is not None and not (isinstance(init, str) and init == "scene") and not isinstance(init, Mapping):
        raise OptionError(f"init must be None, 'scene' or a dict {{name: value}}, got {init!r}")
    if isinstance(init, Mapping):
        _check_known(init, "init")
        notfree = [n for n in init if n not in free]
        if notfree:
            raise OptionError(f"init given for parameter(s) {notfree} that are not free (use fixed= for those)")


def default_init(spec: ParamSpec, values: Mapping[str, jnp.ndarray], frame: Frame, cameras: Sequence[Camera], *,
                 starts: int, seed: int = 0, init: Any = None, guess: np.ndarray | None = None,
                 candidates: Sequence[np.ndarray] | None = None, surface: tuple | None = None,
                 direction_guess: np.ndarray | None = None) -> dict:
    """Physical initial values of the free parameters for every start: {name: [starts, *shape]}.

    Args:
      values: the scene's (or ``fixed``'s) values (:func:`make_spec`).
      init: None (defaults: material mid-range, n = 10, lights on a shell
        around the object, see :func:`light_starts`, directional lights spread on the cameras' side,
        :func:`direction_starts`; the falloff and the environment from the scene); ``"scene"`` (start from
        the scene's values, light starts beyond the first still multi-start);
        or a dict {name: value} overriding some defaults (a given
        ``light_positions`` [L, 3] or ``light_directions`` [D, 3] is used for the first start).
      guess: optional data-driven light positions [L, 3] for the first start
        (see :func:`light_starts`); candidates, surface: see :func:`light_starts`.
      direction_guess: optional data-driven light directions [D, 3] for the first start.
    """
    check_init(init, spec.free)
    basis = values.get("direction_basis")
    given = {}
    if isinstance(init, Mapping):
        given = {n: _coerce(n, v, spec.shape(n), values["ka"].dtype, basis) for n, v in init.items()}
    elif init == "scene":
        given = {n: values[n] for n in spec.free}
    dt = values["ka"].dtype
    out = {}
    for n in spec.free:
        shp = spec.shape(n)
        if n == "light_positions":
            pos = light_starts(frame, cameras, shp[0], starts, seed=seed, guess=guess, candidates=candidates,
                               surface=surface)
            if n in given:
                pos[0] = np.asarray(given[n], np.float64)
            out[n] = jnp.asarray(pos, dt)
        elif n == "light_directions":
            dirs = direction_starts(basis, shp[0], starts, seed=seed, guess=direction_guess)
            chart = np.asarray(direction_to_chart(dirs, basis), np.float64)
            if n in given:
                chart[0] = np.asarray(given[n], np.float64)
            out[n] = jnp.asarray(chart, dt)
        else:
            v = given[n] if n in given else (jnp.full(shp, DEFAULT_INIT[n], dt) if n in DEFAULT_INIT else values[n])
            out[n] = jnp.broadcast_to(jnp.asarray(v, dt), (starts,) + shp)
    return out
