"""OpenGL on the CPU (moderngl 5.13, headless EGL, Mesa llvmpipe) on the peers' workload (forward only).

Run with benchmarks/.peers/moderngl/bin/python. Not differentiable: the practical ceiling for plain
forward rendering on this CPU. The fragment shader evaluates the workload's Phong model per pixel
exactly like jaxshade's phong shader (interpolated position, renormalized vertex normal and color,
specular gated by N.L > 0, clip to [0, 1]); interpolation is OpenGL's perspective-correct one.
One call = clear + draw + glReadPixels of the RGBA8 framebuffer into a NumPy array.
"""
from __future__ import annotations

import importlib.util
import os

import moderngl
import numpy as np

_spec = importlib.util.spec_from_file_location("peers_workload", os.path.join(os.path.dirname(__file__), "workload.py"))
W = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(W)

VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_pos; in vec3 in_nrm; in vec3 in_col;
out vec3 v_pos; out vec3 v_nrm; out vec3 v_col;
void main() { v_pos = in_pos; v_nrm = in_nrm; v_col = in_col; gl_Position = mvp * vec4(in_pos, 1.0); }
"""
FRAGMENT = """
#version 330
uniform vec3 eye; uniform vec3 lpos[3]; uniform vec3 lint[3]; uniform vec4 mat; uniform float ambient;
in vec3 v_pos; in vec3 v_nrm; in vec3 v_col;
out vec4 f_color;
void main() {
    vec3 N = normalize(v_nrm), V = normalize(eye - v_pos);
    vec3 c = v_col * (mat.x * ambient), s = vec3(0.0);
    for (int j = 0; j < 3; ++j) {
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

_CTX = None


def context():
    global _CTX
    if _CTX is None:
        _CTX = moderngl.create_context(standalone=True, backend="egl")
    return _CTX


def mvp_matrix(res: int):
    R = np.diag([1.0, -1.0, -1.0]) @ W.look_at()  # OpenGL eye space: x right, y up, looking down -z
    view = np.eye(4)
    view[:3, :3], view[:3, 3] = R, -R @ W.EYE
    near, far, f = 0.01, 100.0, 1 / np.tan(np.radians(W.FOV_Y_DEG) / 2)
    proj = np.array([[f, 0, 0, 0], [0, f, 0, 0], [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)],
                     [0, 0, -1, 0]])
    return proj @ view


def run(kind, sub, res, repeats):
    ctx = context()
    v, f = W.icosphere(sub)
    data = np.concatenate([v, W.vertex_normals(v, f), W.vertex_colors(v)], 1).astype("f4")
    prog = ctx.program(vertex_shader=VERTEX, fragment_shader=FRAGMENT)
    vao = ctx.vertex_array(prog, [(ctx.buffer(data.tobytes()), "3f 3f 3f", "in_pos", "in_nrm", "in_col")],
                           index_buffer=ctx.buffer(f.astype("i4").tobytes()), index_element_size=4)
    fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((res, res), components=4)],
                          depth_attachment=ctx.depth_renderbuffer((res, res)))
    prog["mvp"].write(mvp_matrix(res).T.astype("f4").tobytes())
    prog["eye"].value = tuple(W.EYE)
    prog["lint"].write(W.LIGHT_INTENSITIES.astype("f4").tobytes())
    prog["ambient"].value = W.AMBIENT
    ctx.enable(moderngl.DEPTH_TEST)

    def draw(p, lights):
        prog["mat"].value = tuple(float(p[k]) for k in ("ka", "kd", "ks", "n"))
        prog["lpos"].write(np.asarray(lights, "f4").tobytes())
        fbo.use()
        fbo.clear(*W.BACKGROUND, 1.0, depth=1.0)
        vao.render(moderngl.TRIANGLES)
        return np.frombuffer(fbo.read(components=4), np.uint8).reshape(res, res, 4)[::-1]  # row 0 at the top

    first, ms, _ = W.time_calls(lambda: draw(W.PERTURBED, W.LIGHT_POSITIONS_PERTURBED), repeats)
    image = draw(W.MATERIAL, W.LIGHT_POSITIONS)[..., :3] / 255.0
    for obj in (vao, prog, fbo):
        obj.release()
    return {"ms": ms, "first_s": first, "image": image,
            "computes": "OpenGL rasterizer (Mesa llvmpipe), per-pixel Phong in GLSL, RGBA8, draw + read-back; "
                        "not differentiable"}


def main(argv=None):
    ctx = context()
    return W.runner_main("moderngl", run, lambda key: key.startswith("forward"),
                         {"moderngl": moderngl.__version__, "GL_RENDERER": ctx.info["GL_RENDERER"],
                          "GL_VERSION": ctx.info["GL_VERSION"]}, argv)


if __name__ == "__main__":
    main()
