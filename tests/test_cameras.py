"""Camera constructors and conversions (jaxshade.conventions): R/t/K, field of view, OpenGL, PyTorch3D.

Each form is checked three ways: (1) its projection of random points, written
out from that convention's own definition (K x, OpenGL clip -> NDC -> window,
PyTorch3D's row-vector view transform, NDC and screen mapping), equals
jaxshade's pixel coordinates; (2) the round trip through the look-at form gives
the matrices back; (3) the converted camera renders the same image (hard path,
float64, small shared-plan scene: one compile).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import NEAR, RES, random_mesh, render_small

import jaxshade as js


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _camera(rng, res=(24, 40), dtype=np.float64):
    """A random look-at camera with non-square pixels (sensor aspect != resolution aspect)."""
    eye = rng.uniform(-5, 5, 3)
    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    return js.Camera(eye=f(eye), target=f(eye + rng.normal(size=3)), up=f(rng.normal(size=3)), focal=f(1.3),
                     sensor=f((1.1, 1.7)), resolution=res)


def _points_in_front(cam, rng, n=50):
    """World points in front of the camera (camera depth 1..6)."""
    R, t = (np.asarray(a, np.float64) for a in js.look_at(cam.eye, cam.target, cam.up))
    pc = np.concatenate([rng.uniform(-1, 1, (n, 2)), rng.uniform(1, 6, (n, 1))], axis=1)
    return (pc - t) @ R  # R^T (pc - t)


def _pixels(cam, pts):
    """jaxshade's continuous pixel coordinates (u column, v row) of world points."""
    return np.asarray(js.camera_to_pixels(js.world_to_camera(pts, cam), cam), np.float64)


@pytest.fixture
def rng():
    return np.random.default_rng(42)


def test_look_at_reproduces_R_of_from_matrices(x64, rng):
    """eye = -R^T t, target = eye + s R[2], up = -R[1]: look_at gives R and t back (float64 rounding)."""
    K = np.array([[30.0, 0, 20], [0, 25.0, 12], [0, 0, 1]])
    for _ in range(20):
        R, t = _rotation(rng), rng.uniform(-50, 50, 3)
        cam = js.Camera.from_matrices(R, t, K, (24, 40))
        R2, t2 = js.look_at(cam.eye, cam.target, cam.up)
        np.testing.assert_allclose(np.asarray(R2), R, rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.asarray(t2), t, rtol=0, atol=1e-12)
        R3, t3, K3 = cam.as_matrices()
        np.testing.assert_allclose(np.asarray(K3), K, rtol=1e-14, atol=0)


def test_look_at_reproduces_R_in_float32(rng):
    R = _rotation(rng).astype(np.float32)
    t = rng.uniform(-5, 5, 3).astype(np.float32)
    cam = js.Camera.from_matrices(R, t, np.array([[20, 0, 20], [0, 20, 12], [0, 0, 1]], np.float32), (24, 40))
    assert cam.eye.dtype == np.float32
    np.testing.assert_allclose(np.asarray(js.look_at(cam.eye, cam.target, cam.up)[0]), R, rtol=0, atol=1e-6)


def test_matrices_project_like_the_camera(x64, rng):
    cam = _camera(rng)
    pts = _points_in_front(cam, rng)
    R, t, K = (np.asarray(a) for a in cam.as_matrices())
    h = (pts @ R.T + t) @ K.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], _pixels(cam, pts), rtol=0, atol=1e-9)
    assert K[0, 0] != K[1, 1]  # non-square pixels are representable
    back = js.Camera.from_matrices(R, t, K, cam.resolution)
    np.testing.assert_allclose(_pixels(back, pts), _pixels(cam, pts), rtol=0, atol=1e-9)
    for a, b in zip(back.as_matrices(), (R, t, K)):
        np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=1e-12)


def test_from_fov(x64, rng):
    eye, target, up = np.array([1.0, 2.0, 5.0]), np.zeros(3), np.array([0.0, 1.0, 0.0])
    cam = js.Camera.from_fov(eye, target, up, 60.0, (30, 50))
    # the top and bottom rows' edges are 30 degrees off the axis
    R, t = (np.asarray(a) for a in js.look_at(cam.eye, cam.target, cam.up))
    edge = (np.array([0.0, math.tan(math.radians(30)), 1.0]) - t) @ R  # camera y down: the bottom edge
    np.testing.assert_allclose(_pixels(cam, edge[None])[0], (25.0, 30.0), atol=1e-9)
    _, _, K = cam.as_matrices()
    assert float(K[0, 0]) == pytest.approx(float(K[1, 1]), rel=1e-15)  # square pixels
    with pytest.raises(js.SceneError, match="fov_y_degrees"):
        js.Camera.from_fov(eye, target, up, 180.0, (30, 50))


def test_opengl_round_trip_and_projection(x64, rng):
    cam = _camera(rng)
    view, proj = (np.asarray(a) for a in cam.as_opengl(near=0.5, far=20.0))
    pts = _points_in_front(cam, rng)
    clip = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ (proj @ view).T
    ndc = clip[:, :3] / clip[:, 3:]
    M, N = cam.resolution
    window = np.stack([(ndc[:, 0] + 1) * N / 2, (1 - ndc[:, 1]) * M / 2], axis=1)  # NDC y points up
    np.testing.assert_allclose(window, _pixels(cam, pts), rtol=0, atol=1e-9)
    eye_z = (np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ view.T)[:, 2]
    assert np.all(eye_z < 0)  # OpenGL cameras look down -z
    back = js.Camera.from_opengl(view, proj, cam.resolution)
    assert back.near == pytest.approx(0.5, rel=1e-12)
    np.testing.assert_allclose(_pixels(back, pts), _pixels(cam, pts), rtol=0, atol=1e-9)
    for a, b in zip(back.as_opengl(near=0.5, far=20.0), (view, proj)):
        np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=1e-12)


def test_pytorch3d_round_trip_and_projection(x64, rng):
    """PyTorch3D: X_view = X @ R + T (x left, y up); NDC x = fx X/Z + px, the shorter side spans [-1, 1],
    screen u = W/2 - s x_ndc; in screen space (in_ndc=False) u = fx X/Z + px directly (x flipped to right)."""
    cam = _camera(rng)
    pts = _points_in_front(cam, rng)
    M, N = cam.resolution
    s = min(M, N) / 2
    ref = _pixels(cam, pts)
    for in_ndc in (True, False):
        p3 = cam.as_pytorch3d(in_ndc=in_ndc)
        R, T, f, pp = (np.asarray(p3[k]) for k in ("R", "T", "focal_length", "principal_point"))
        assert p3["image_size"] == (M, N) and p3["in_ndc"] is in_ndc
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        view = pts @ R + T
        assert np.all(view[:, 2] > 0)  # +Z forward
        x, y = view[:, 0] / view[:, 2], view[:, 1] / view[:, 2]
        if in_ndc:
            u = N / 2 - s * (f[0] * x + pp[0])
            v = M / 2 - s * (f[1] * y + pp[1])
        else:  # screen-space parameters: the NDC step flips x and y back
            u, v = pp[0] - f[0] * x, pp[1] - f[1] * y
        np.testing.assert_allclose(np.stack([u, v], 1), ref, rtol=0, atol=1e-9)
        back = js.Camera.from_pytorch3d(R, T, (M, N), focal_length=f, principal_point=pp, in_ndc=in_ndc)
        np.testing.assert_allclose(_pixels(back, pts), ref, rtol=0, atol=1e-9)
        out = back.as_pytorch3d(in_ndc=in_ndc)
        for k in ("R", "T", "focal_length", "principal_point"):
            np.testing.assert_allclose(np.asarray(out[k]), np.asarray(p3[k]), rtol=0, atol=1e-12)
    # FoVPerspectiveCameras: K[1, 1] = 1 / tan(fov / 2), K[0, 0] = K[1, 1] / aspect_ratio (NDC)
    p3 = cam.as_pytorch3d()
    fx, fy = np.asarray(p3["focal_length"])
    fov = 2 * math.degrees(math.atan(1 / fy))
    back = js.Camera.from_pytorch3d(p3["R"], p3["T"], (M, N), fov=fov, aspect_ratio=fy / fx)
    np.testing.assert_allclose(_pixels(back, pts), ref, rtol=0, atol=1e-9)
    batched = js.Camera.from_pytorch3d(np.asarray(p3["R"])[None], np.asarray(p3["T"])[None], (M, N), fov=fov,
                                       aspect_ratio=fy / fx)  # PyTorch3D's batch of one
    np.testing.assert_allclose(_pixels(batched, pts), ref, rtol=0, atol=1e-9)


def test_off_center_and_invalid_inputs_raise(rng):
    R, t = _rotation(rng), np.zeros(3)
    res = (24, 40)
    with pytest.raises(js.SceneError, match=r"principal point is at pixel \(21, 12\).*\(20, 12\)"):
        js.Camera.from_matrices(R, t, [[30, 0, 21], [0, 30, 12], [0, 0, 1]], res)
    with pytest.raises(js.SceneError, match="OpenCV"):
        js.Camera.from_matrices(R, t, [[30, 0, 19.5], [0, 30, 11.5], [0, 0, 1]], res)
    with pytest.raises(js.SceneError, match="no skew"):
        js.Camera.from_matrices(R, t, [[30, 2, 20], [0, 30, 12], [0, 0, 1]], res)
    with pytest.raises(js.SceneError, match="not a rotation"):
        js.Camera.from_matrices(2 * R, t, [[30, 0, 20], [0, 30, 12], [0, 0, 1]], res)
    with pytest.raises(js.SceneError, match="reflection"):
        js.Camera.from_matrices(-R, t, [[30, 0, 20], [0, 30, 12], [0, 0, 1]], res)
    cam = _camera(rng, dtype=np.float32)
    view, proj = (np.asarray(a) for a in cam.as_opengl(far=10.0))
    shifted = proj.copy()
    shifted[0, 2] = 0.1  # glFrustum with left != -right
    with pytest.raises(js.SceneError, match="off-center"):
        js.Camera.from_opengl(view, shifted, res)
    with pytest.raises(js.SceneError, match="transpose"):
        js.Camera.from_opengl(view, proj.T, res)
    p3 = cam.as_pytorch3d()
    with pytest.raises(js.SceneError, match="principal point"):
        js.Camera.from_pytorch3d(p3["R"], p3["T"], res, focal_length=1.0, principal_point=(0.1, 0.0))
    with pytest.raises(js.SceneError, match="exactly one"):
        js.Camera.from_pytorch3d(p3["R"], p3["T"], res)


def test_converted_cameras_render_the_same_image(x64):
    """A look-at camera, rebuilt from each convention, renders the same hard image (float64 rounding)."""
    scene = random_mesh(0)  # focal 1.5, sensor (1.6, 1.4): non-square pixels
    cam = scene.camera
    ref, ref_ids, _, _ = render_small(scene)
    R, t, K = cam.as_matrices()
    view, proj = cam.as_opengl(far=50.0)
    p3 = cam.as_pytorch3d()
    fx, fy = (float(v) for v in p3["focal_length"])
    others = {
        "matrices": js.Camera.from_matrices(R, t, K, RES, near=NEAR),
        "opengl": js.Camera.from_opengl(view, proj, RES),
        "pytorch3d": js.Camera.from_pytorch3d(p3["R"], p3["T"], RES, focal_length=p3["focal_length"], near=NEAR),
        "pytorch3d_fov": js.Camera.from_pytorch3d(p3["R"], p3["T"], RES, fov=2 * math.degrees(math.atan(1 / fy)),
                                                  aspect_ratio=fy / fx, near=NEAR),
    }
    for name, other in others.items():
        assert other.near == pytest.approx(NEAR) and other.resolution == RES, name
        img, ids, _, _ = render_small(scene.replace(camera=other.replace(near=NEAR)))
        np.testing.assert_array_equal(ids, ref_ids, err_msg=name)
        np.testing.assert_allclose(img, ref, rtol=0, atol=1e-10, err_msg=name)
