"""Effects on demand, continued: where lighting is evaluated, what a specular-only render reads, and what a
gradient with respect to material and lights (fixed geometry) differentiates.

Same method as ``test_effects``: the jaxpr after dead-code elimination, recursing into sub-jaxprs.
"""
from __future__ import annotations

import collections
import dataclasses

import jax
import jax.extend  # noqa: F401  (jax.extend.core.Jaxpr)
import jax.numpy as jnp
import pytest
from test_effects import PLAN, SCENE, _hard, _jaxpr, _leaf_used

import jaxshade as js
from jaxshade.render import _render_hard

COMBINED = ("ambient", "diffuse", "specular")


def _walk(jaxpr):
    """Every equation, sub-jaxprs included; a conditional's identical branches (the materialization
    fences of jaxshade._fence run the same function in both) are walked once."""
    for eqn in jaxpr.eqns:
        yield eqn
        if eqn.primitive.name == "cond":
            yield from (e for b in {str(b): b for b in eqn.params["branches"]}.values() for e in _walk(b.jaxpr))
            continue
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", sub)
                if isinstance(inner, jax.extend.core.Jaxpr):
                    yield from _walk(inner)


def _counts(jaxpr) -> collections.Counter:
    return collections.Counter(e.primitive.name for e in _walk(jaxpr))


@pytest.mark.parametrize("shader, rate", [("flat", "faces"), ("gouraud", "vertices"), ("phong", "pixels")])
def test_lighting_is_evaluated_at_the_shaders_rate(shader, rate):
    # the specular lobe (x ** n = exp(n log x)) is computed once per light and per face / vertex / pixel
    L = SCENE.lights.positions.shape[0]
    want = {"faces": (L, SCENE.mesh.num_faces), "vertices": (L, SCENE.mesh.verts.shape[0]),
            "pixels": (L, *SCENE.camera.resolution)}[rate]
    jaxpr, _ = _hard(("specular",), shader)
    logs = [tuple(v.aval.shape) for e in _walk(jaxpr) if e.primitive.name == "log" for v in e.outvars]
    assert logs == [want], logs
    # flat shading needs no vertex normals (their accumulation is the hard path's only scatter-add)
    assert ("scatter-add" in _counts(jaxpr)) == (shader != "flat")


def test_specular_only_reads_no_surface_color():
    # the highlight keeps the light's color (main color model): ka, kd and the vertex colors are not read
    _, used = _hard(("specular",))
    for pick in (lambda s: s.material.ka, lambda s: s.material.kd, lambda s: s.mesh.colors):
        assert not _leaf_used(used, SCENE, pick)
    assert _leaf_used(used, SCENE, lambda s: s.material.ks) and _leaf_used(used, SCENE, lambda s: s.material.n)


def test_material_and_light_gradient_does_not_differentiate_geometry():
    target = js.render(SCENE)

    def loss(mat, lpos, verts):
        s = SCENE.replace(material=mat, lights=js.PointLights(lpos, SCENE.lights.intensities),
                          mesh=dataclasses.replace(SCENE.mesh, verts=verts))
        return jnp.mean((_render_hard(s, "phong", COMBINED, PLAN, False)[0] - target) ** 2)

    args = (SCENE.material, SCENE.lights.positions, SCENE.mesh.verts)
    fwd = _counts(_jaxpr(loss, *args)[0])
    shading = _counts(_jaxpr(jax.grad(loss, argnums=(0, 1)), *args)[0])
    geometry = _counts(_jaxpr(jax.grad(loss, argnums=2), *args)[0])
    # no cotangent reaches vertex attributes: no scatter-add (transposed gather) beyond the forward's vertex normals
    assert shading["scatter-add"] == fwd["scatter-add"], (shading["scatter-add"], fwd["scatter-add"])
    assert geometry["scatter-add"] > fwd["scatter-add"], "the check is meaningful: a vertex gradient scatters"
