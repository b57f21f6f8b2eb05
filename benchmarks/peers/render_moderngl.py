"""Render recovery-benchmark scenes with OpenGL (moderngl, headless EGL): 8-bit targets from a second renderer.

    benchmarks/.peers/moderngl/bin/python benchmarks/peers/render_moderngl.py SCENES.npz IMAGES.npz

Run in the peers' moderngl environment (``make bench-peers`` installs it); ``benchmarks/recovery.py``
calls it. ``SCENES.npz`` holds, for scene ``i``, arrays ``i/verts`` [V, 3], ``i/normals`` [V, 3] (the vertex
normals jaxshade interpolates), ``i/colors`` [V, 3], ``i/faces`` [F, 3], ``i/lpos`` [L, 3], ``i/lint`` [L, 3]
(L <= 4), ``i/material`` [4] (ka, kd, ks, n), ``i/ambient`` [3], ``i/background`` [3] and, per view ``v``,
``i/cam{v}`` [12] (eye, target, up, focal, sensor H, sensor W) and ``i/res{v}`` [2] (M, N). ``IMAGES.npz``
receives ``i/view{v}``: uint8 [M, N, 3], row 0 at the top.

The fragment shader is jaxshade's phong model per pixel (interpolated position, renormalized normal and
color; specular gated by N.L > 0, not tinted; clip to [0, 1]); the projection is jaxshade's pinhole camera
(:mod:`jaxshade.camera`: x right, y down, pixel centers at half-integers). OpenGL's own rasterization rules,
float32 arithmetic in GLSL and the RGBA8 framebuffer make it an independent second renderer.
"""
from __future__ import annotations

import sys

import moderngl
import numpy as np

VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_pos; in vec3 in_nrm; in vec3 in_col;
out vec3 v_pos; out vec3 v_nrm; out vec3 v_col;
void main() { v_pos = in_pos; v_nrm = in_nrm; v_col = in_col; gl_Position = mvp * vec4(in_pos, 1.0); }
"""
FRAGMENT = """
#version 330
uniform vec3 eye; uniform vec3 lpos[4]; uniform vec3 lint[4]; uniform int nlights; uniform vec4 mat;
uniform vec3 ambient;
in vec3 v_pos; in vec3 v_nrm; in vec3 v_col;
out vec4 f_color;
void main() {
    vec3 N = normalize(v_nrm), V = normalize(eye - v_pos);
    vec3 c = v_col * mat.x * ambient, s = vec3(0.0);
    for (int j = 0; j < nlights; ++j) {
        vec3 L = normalize(lpos[j] - v_pos);
        float ndl = dot(N, L);
        if (ndl > 0.0) {
            c += v_col * (mat.y * ndl) * lint[j];
            s += mat.z * pow(max(dot(2.0 * ndl * N - L, V), 0.0), mat.w) * lint[j];
        }
    }
    f_color = vec4(clamp(c + s, 0.0, 1.0), 1.0);
}
"""


def _unit(v):
    return v / np.linalg.norm(v)


def mvp_matrix(cam: np.ndarray, near: float, far: float) -> np.ndarray:
    """jaxshade's look-at pinhole camera as an OpenGL model-view-projection matrix [4, 4]."""
    eye, target, up = cam[0:3], cam[3:6], cam[6:9]
    focal, H, W = cam[9], cam[10], cam[11]
    z = _unit(target - eye)
    x = _unit(np.cross(z, up))
    y = np.cross(z, x)
    R = np.diag([1.0, -1.0, -1.0]) @ np.stack([x, y, z])  # OpenGL eye space: y up, looking down -z
    view = np.eye(4)
    view[:3, :3], view[:3, 3] = R, -R @ eye
    proj = np.array([[2 * focal / W, 0, 0, 0], [0, 2 * focal / H, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])
    return proj @ view


def render_scene(ctx, prog, d: dict, views: int) -> list[np.ndarray]:
    data = np.concatenate([d["verts"], d["normals"], d["colors"]], 1).astype("f4")
    vao = ctx.vertex_array(prog, [(ctx.buffer(data.tobytes()), "3f 3f 3f", "in_pos", "in_nrm", "in_col")],
                           index_buffer=ctx.buffer(d["faces"].astype("i4").tobytes()), index_element_size=4)
    L = len(d["lpos"])
    lpos, lint = np.zeros((4, 3), "f4"), np.zeros((4, 3), "f4")
    lpos[:L], lint[:L] = d["lpos"], d["lint"]
    prog["lpos"].write(lpos.tobytes())
    prog["lint"].write(lint.tobytes())
    prog["nlights"].value = L
    prog["mat"].value = tuple(float(x) for x in d["material"])
    prog["ambient"].value = tuple(float(x) for x in d["ambient"])
    radius = float(np.max(np.linalg.norm(d["verts"] - d["verts"].mean(0), axis=1)))
    out = []
    for v in range(views):
        cam, (M, N) = d[f"cam{v}"], (int(d[f"res{v}"][0]), int(d[f"res{v}"][1]))
        dist = float(np.linalg.norm(cam[0:3] - d["verts"].mean(0)))
        near, far = max(1e-3 * dist, dist - 2 * radius), dist + 2 * radius
        fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((N, M), components=4)],
                              depth_attachment=ctx.depth_renderbuffer((N, M)))
        prog["mvp"].write(mvp_matrix(cam, near, far).T.astype("f4").tobytes())
        prog["eye"].value = tuple(float(x) for x in cam[0:3])
        fbo.use()
        bg = d["background"]
        fbo.clear(float(bg[0]), float(bg[1]), float(bg[2]), 1.0, depth=1.0)
        vao.render(moderngl.TRIANGLES)
        img = np.frombuffer(fbo.read(components=4), np.uint8).reshape(M, N, 4)[::-1, :, :3]  # row 0 at the top
        out.append(np.ascontiguousarray(img))
        fbo.release()
    vao.release()
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    src, dst = argv
    z = np.load(src)
    ids = sorted({k.split("/")[0] for k in z.files}, key=int)
    ctx = moderngl.create_context(standalone=True, backend="egl")
    ctx.enable(moderngl.DEPTH_TEST)
    prog = ctx.program(vertex_shader=VERTEX, fragment_shader=FRAGMENT)
    out = {}
    for i in ids:
        d = {k.split("/", 1)[1]: z[k] for k in z.files if k.split("/")[0] == i}
        views = sum(1 for k in d if k.startswith("cam"))
        for v, img in enumerate(render_scene(ctx, prog, d, views)):
            out[f"{i}/view{v}"] = img
    np.savez_compressed(dst, **out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
