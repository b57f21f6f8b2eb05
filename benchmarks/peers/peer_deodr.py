"""DEODR 0.2.3 on the peers' workload (run with benchmarks/.peers/deodr/bin/python; see workload.py).

DEODR's rasterizer (compiled C++, float64, hand-written adjoint) interpolates per-vertex colors
(Gouraud, affine interpolation) and has no point lights or specular term, so the Phong model of
the workload (three point lights, ka, kd, ks, n) is evaluated per vertex here in NumPy, with its
hand-written adjoint, and the lit vertex colors go through ``deodr.differentiable_renderer.Scene2D``
(what ``Scene3D.render`` does after its own, directional-only, lighting). Projection, silhouette
edge flags and winding come from DEODR (``PerspectiveCamera``, ``ColoredTriMesh``); pixel centers
at half-integers like jaxshade. Hard: sigma 0 (plain z-buffer); soft: sigma 1 (DEODR's default
edge-overdraw antialiasing, whose gradient also flows through the silhouettes).
"""
from __future__ import annotations

import importlib.util
import os

import deodr
import numpy as np
from deodr.differentiable_renderer import PerspectiveCamera, Scene2D, renderScene, renderSceneB
from deodr.triangulated_mesh import ColoredTriMesh

_spec = importlib.util.spec_from_file_location("peers_workload", os.path.join(os.path.dirname(__file__), "workload.py"))
W = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(W)


def phong_vertices(P, N, C, params):
    """Per-vertex lit colors (unclipped) [V, 3] and what the adjoint needs."""
    ka, kd, ks, n = params[:4]
    lpos = params[4:].reshape(3, 3)
    V = W.EYE - P
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    nv = np.sum(N * V, 1)
    col = C * (ka * W.AMBIENT)
    spec = np.zeros_like(P)
    saved = []
    for j in range(3):
        d = lpos[j] - P
        r = np.linalg.norm(d, axis=1)
        L = d / r[:, None]
        ndl = np.sum(N * L, 1)
        lit = ndl > 0
        rv = 2 * ndl * nv - np.sum(L * V, 1)  # R.V with R = 2 (N.L) N - L
        pos = lit & (rv > 0)
        rvc = np.where(pos, rv, 1.0)
        s = np.where(pos, rvc ** n, 0.0)
        col = col + kd * C * W.LIGHT_INTENSITIES[j] * np.maximum(ndl, 0)[:, None]
        spec = spec + ks * W.LIGHT_INTENSITIES[j] * s[:, None]
        saved.append((r, L, ndl, lit, rvc, pos, s))
    return col + spec, (V, nv, saved)


def phong_vertices_backward(P, N, C, params, saved, G):
    """Gradient of the loss w.r.t. the 13 parameters, given G = dloss / d(unclipped vertex color) [V, 3]."""
    ka, kd, ks, n = params[:4]
    V, nv, per_light = saved
    g = np.zeros(13)
    g[0] = W.AMBIENT * np.sum(G * C)
    for j, (r, L, ndl, lit, rvc, pos, s) in enumerate(per_light):
        I = W.LIGHT_INTENSITIES[j]
        gc = np.sum(G * C * I, 1)  # d loss / d (kd max(N.L, 0)) per vertex
        gs = np.sum(G * I, 1)  # d loss / d (ks s) per vertex
        g[1] += np.sum(gc * np.maximum(ndl, 0))
        g[2] += np.sum(gs * s)
        g[3] += ks * np.sum(gs * s * np.log(rvc))
        ds_drv = np.where(pos, n * rvc ** (n - 1), 0.0)
        gL = (kd * gc * lit)[:, None] * N + (ks * gs * ds_drv)[:, None] * (2 * nv[:, None] * N - V)
        gd = (gL - np.sum(gL * L, 1, keepdims=True) * L) / r[:, None]  # through L = d / |d|
        g[4 + 3 * j: 7 + 3 * j] = np.sum(gd, 0)
    return g


class Renderer:
    def __init__(self, sub: int, res: int, sigma: float):
        v, f = W.icosphere(sub)
        self.P, self.faces = v, f.astype(np.uint32)
        self.N, self.C = W.vertex_normals(v, f), W.vertex_colors(v)
        self.mesh = ColoredTriMesh(f, v, colors=self.C)
        self.camera = PerspectiveCamera(res, res, W.FOV_Y_DEG, W.EYE, rot=W.look_at())
        self.res, self.sigma = res, sigma

    def scene2d(self, colors):
        ij, depths = self.camera.project_points(self.P)
        nf, nv = len(self.faces), len(self.P)
        edgeflags = self.mesh.edge_on_silhouette(ij) if self.sigma > 0 else np.zeros((nf, 3), bool)
        return Scene2D(faces=self.faces, faces_uv=self.faces, ij=ij, depths=depths, textured=np.zeros(nf, bool),
                       uv=np.zeros((nv, 2)), shade=np.zeros(nv), colors=colors, shaded=np.zeros(nf, bool),
                       edgeflags=edgeflags, height=self.res, width=self.res, nb_colors=3, texture=np.zeros((0, 0, 3)),
                       background_color=W.BACKGROUND.astype(np.float64), clockwise=self.mesh.clockwise,
                       backface_culling=True, integer_pixel_centers=False)

    def forward(self, params):
        col, saved = phong_vertices(self.P, self.N, self.C, params)
        s2 = self.scene2d(np.clip(col, 0.0, 1.0))
        image = np.empty((self.res, self.res, 3))
        zbuf = np.empty((self.res, self.res))
        renderScene(s2, self.sigma, image, zbuf)
        return image, (col, saved, s2, zbuf)

    def loss_and_grad(self, params, target):
        image, (col, saved, s2, zbuf) = self.forward(params)
        diff = image - target
        image_b = 2 * diff / diff.size
        renderSceneB(s2, self.sigma, image.copy(), zbuf, image_b)
        G = s2.colors_b * ((col > 0) & (col < 1))  # through the clip
        return float(np.mean(diff ** 2)), phong_vertices_backward(self.P, self.N, self.C, params, saved, G)


def run(kind, sub, res, repeats):
    soft = kind.startswith("soft")
    r = Renderer(sub, res, 1.0 if soft else 0.0)
    true = W.params_vector(W.MATERIAL, W.LIGHT_POSITIONS)
    pert = W.params_vector(W.PERTURBED, W.LIGHT_POSITIONS_PERTURBED)
    what = ("soft (sigma 1, edge overdraw antialiasing)" if soft else "hard z-buffer (sigma 0)") + \
        ", Gouraud: Phong lit per vertex in NumPy, affine color interpolation, float64"
    if kind.endswith("forward"):
        first, ms, _ = W.time_calls(lambda: r.forward(pert), repeats)
        return {"ms": ms, "first_s": first, "image": r.forward(true)[0], "computes": what}
    target = r.forward(true)[0]
    first, ms, (_, g) = W.time_calls(lambda: r.loss_and_grad(pert, target), repeats)
    return {"ms": ms, "first_s": first, "grad": g,
            "computes": what + "; DEODR's renderSceneB + hand-written per-vertex Phong adjoint"}


def main(argv=None):
    return W.runner_main("deodr", run, lambda key: not key.startswith("fit step"),
                         {"deodr": getattr(deodr, "__version__", "0.2.3"), "numpy": np.__version__}, argv)


if __name__ == "__main__":
    main()
