"""load_mesh on PLY, GLB and OFF files written with trimesh: geometry, uvs (v flipped to rows-down) and texture.

The texture's rows are distinct colors and every uv sits on a texel center, so
sampling the loaded texture at the loaded uvs must return exactly the texel
the file's (v-up) uv names: ``row = (1 - v) (h - 1)``, ``column = u (w - 1)``.
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

import jaxshade as js

H, W = 4, 5
TEX = np.random.default_rng(3).integers(0, 256, (H, W, 3)).astype(np.uint8)


def _mesh():
    box = trimesh.creation.box()
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, H, len(box.vertices)), rng.integers(0, W, len(box.vertices))
    uv = np.stack([cols / (W - 1), 1.0 - rows / (H - 1)], axis=1)  # file convention: v up
    mesh = trimesh.Trimesh(box.vertices, box.faces, process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(TEX))
    return mesh, rows, cols


def _check_textured(m: js.Mesh, ref: trimesh.Trimesh, rows, cols, atol):
    np.testing.assert_allclose(np.asarray(m.verts), ref.vertices, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m.faces), ref.faces)
    assert m.textured and m.texture.shape == (H, W, 3)
    np.testing.assert_allclose(np.asarray(m.texture), TEX / 255.0, rtol=0, atol=1e-6)
    sampled = np.asarray(js.sample_bilinear(m.texture, m.uvs, wrap="clamp"))  # repeat would wrap u = 1 to 0
    np.testing.assert_allclose(sampled, TEX[rows, cols] / 255.0, rtol=0, atol=atol)


def test_ply_with_uvs_and_texture_file(tmp_path):
    mesh, rows, cols = _mesh()
    Image.fromarray(TEX).save(tmp_path / "tex.png")
    data = mesh.export(file_type="ply")  # trimesh writes the uvs (s, t) but not the texture's name
    head, body = data.split(b"end_header\n", 1)
    (tmp_path / "m.ply").write_bytes(head + b"comment TextureFile tex.png\nend_header\n" + body)
    _check_textured(js.load_mesh(tmp_path / "m.ply"), mesh, rows, cols, atol=1e-6)  # float32 texture
    # without the texture file: uvs and no texture (not trimesh's grey placeholder image)
    (tmp_path / "bare.ply").write_bytes(data)
    bare = js.load_mesh(tmp_path / "bare.ply")
    assert bare.uvs is not None and bare.texture is None and not bare.textured


def test_glb_with_uvs_and_texture(tmp_path):
    mesh, rows, cols = _mesh()
    mesh.export(tmp_path / "m.glb")
    _check_textured(js.load_mesh(tmp_path / "m.glb"), mesh, rows, cols, atol=1e-5)  # float32 uvs in the file


def test_off_geometry_with_a_polygon(tmp_path):
    """OFF holds geometry only; a quad face is triangulated."""
    path = tmp_path / "m.off"
    path.write_text("OFF\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 0.5 1\n4 0 1 2 3\n3 0 1 4\n")
    m = js.load_mesh(path)
    assert m.uvs is None and m.texture is None and m.colors is None
    np.testing.assert_array_equal(np.asarray(m.verts), [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]])
    faces = np.asarray(m.faces)
    assert faces.shape == (3, 3) and (0, 1, 4) in set(map(tuple, np.sort(faces, 1).tolist()))
    quad = faces[[not set(f) == {0, 1, 4} for f in faces.tolist()]]
    assert set(quad.ravel()) == {0, 1, 2, 3}  # two triangles covering the quad
    area = sum(0.5 * np.linalg.norm(np.cross(*(np.asarray(m.verts)[f[1:]] - np.asarray(m.verts)[f[0]]))) for f in quad)
    assert area == pytest.approx(1.0)


@pytest.mark.parametrize("ext", ["ply", "obj", "off"])
def test_save_mesh_round_trips_vertices_faces_and_colors(tmp_path, ext):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    c = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], np.float32)
    path = js.save_mesh(js.Mesh(verts=v, faces=f, colors=c), tmp_path / f"m.{ext}")
    back = js.load_mesh(path)
    np.testing.assert_allclose(np.asarray(back.verts), v, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(back.faces), f)
    if ext == "ply":  # OFF carries geometry only; OBJ vertex colors are not a standard
        np.testing.assert_allclose(np.asarray(back.colors), c, atol=1 / 255)


def test_save_mesh_names_an_unknown_format(tmp_path):
    with pytest.raises(js.SceneError, match=r"\.ply"):
        js.save_mesh(js.Mesh(verts=np.eye(3, dtype=np.float32), faces=[[0, 1, 2]]), tmp_path / "m.xyz")
