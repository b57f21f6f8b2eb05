"""Effects on demand: what a scene or call does not ask for is absent from the traced program.

Checked on the jaxpr after dead-code elimination, recursing into sub-jaxprs
(jit, cond branches, scan bodies): a term that is not requested contributes no
primitive, and an input that is not needed is not used at all.
"""
from __future__ import annotations

import collections

import jax
import jax.extend  # noqa: F401  (jax.extend.core.Jaxpr)
import numpy as np
import pytest
from jax._src.interpreters import partial_eval as pe

import jaxshade as js
from jaxshade.render import _render_hard, _render_soft

SCENE = js.default_scene((16, 16))
PLAN = js.plan_raster(SCENE.mesh, SCENE.camera)


def _jaxpr(fn, *args):
    closed = jax.make_jaxpr(fn)(*args)
    jaxpr, used = pe.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))
    return jaxpr, used


def primitive_counts(jaxpr, acc=None) -> collections.Counter:
    """{primitive name: number of equations} of a jaxpr and its sub-jaxprs."""
    acc = collections.Counter() if acc is None else acc
    for eqn in jaxpr.eqns:
        acc[eqn.primitive.name] += 1
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", sub)
                if isinstance(inner, jax.extend.core.Jaxpr):
                    primitive_counts(inner, acc)
    return acc


def _primitives(jaxpr):
    return set(primitive_counts(jaxpr))


def _hard(terms, shader="phong", scene=SCENE):
    return _jaxpr(lambda s: _render_hard(s, shader, terms, PLAN, False)[0], scene)


def _leaf_used(used, scene, pick):
    leaves = jax.tree_util.tree_leaves(scene)
    target = pick(scene)
    idx = [i for i, x in enumerate(leaves) if x is target]
    assert len(idx) == 1
    return used[idx[0]]


POWER = {"pow", "exp", "log", "integer_pow"}


@pytest.mark.parametrize("shader", ["flat", "gouraud", "phong"])
def test_diffuse_only_has_no_power_operation(shader):
    prims = _primitives(_hard(("diffuse",), shader)[0])
    assert not (prims & POWER), prims & POWER
    prims_spec = _primitives(_hard(("specular",), shader)[0])
    assert prims_spec & {"exp", "log"}, "the specular lobe should appear when asked for"


def test_ambient_only_does_not_touch_lights_or_normals():
    jaxpr, used = _hard(("ambient",))
    assert not _leaf_used(used, SCENE, lambda s: s.lights.positions)
    assert not _leaf_used(used, SCENE, lambda s: s.lights.intensities)
    assert not _leaf_used(used, SCENE, lambda s: s.material.kd)
    assert not _leaf_used(used, SCENE, lambda s: s.material.n)
    # no vertex normals (their accumulation is the only scatter-add of the hard path)
    assert "scatter-add" not in _primitives(jaxpr)
    assert "scatter-add" in _primitives(_hard(("diffuse",))[0])


def test_untextured_render_never_reads_the_texture():
    _, used_phong = _hard(("ambient", "diffuse", "specular"), "phong")
    assert not _leaf_used(used_phong, SCENE, lambda s: s.mesh.texture)
    assert not _leaf_used(used_phong, SCENE, lambda s: s.mesh.uvs)
    _, used_tex = _hard(("ambient", "diffuse", "specular"), "texture")
    assert _leaf_used(used_tex, SCENE, lambda s: s.mesh.texture)
    assert not _leaf_used(used_tex, SCENE, lambda s: s.mesh.colors)


def test_unused_terms_drop_their_material_coefficients():
    _, used = _hard(("diffuse",))
    assert not _leaf_used(used, SCENE, lambda s: s.material.ks)
    assert not _leaf_used(used, SCENE, lambda s: s.material.ka)
    assert _leaf_used(used, SCENE, lambda s: s.material.kd)


def test_hard_coverage_has_no_soft_masks():
    assert "logistic" not in _primitives(_hard(("ambient", "diffuse", "specular"))[0])
    soft = js.Soft(mode="blur")  # the blur's sigmoid coverage masks (edge mode has none: it has no topology here)
    plan = js.plan_raster(SCENE.mesh, SCENE.camera, soft=soft)
    jaxpr, _ = _jaxpr(lambda s, so: _render_soft(s, so, None, "phong", ("diffuse",), plan, False)[0], SCENE, soft)
    assert "logistic" in _primitives(jaxpr)


def test_number_of_lights_is_static():
    one = SCENE.replace(lights=js.PointLights(SCENE.lights.positions[:1], SCENE.lights.intensities[:1]))
    j1 = _hard(("diffuse",), scene=one)[0]
    j3 = _hard(("diffuse",))[0]
    shapes = lambda j: {tuple(v.aval.shape) for e in j.eqns for v in e.outvars}  # noqa: E731
    assert len(j1.eqns) == len(j3.eqns)
    assert shapes(j1) != shapes(j3)
    np.testing.assert_allclose(np.asarray(js.render(one, terms="diffuse")).shape, (16, 16, 3))
