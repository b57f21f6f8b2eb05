"""Camera constructors and conversions (jaxshade.conventions): R/t/K, OpenCV, field of view, OpenGL, PyTorch3D;
the principal point and radial distortion.

Each form is checked three ways: (1) its projection of random points, written
out from that convention's own definition (K x, OpenCV's projectPoints with
radial distortion, OpenGL clip -> NDC -> window, glFrustum, PyTorch3D's
row-vector view transform, NDC and screen mapping), equals jaxshade's pixel
coordinates, for off-center principal points; (2) the round trip through the
look-at form gives the matrices back; (3) the converted camera renders the same
image (hard path, float64, small shared-plan scene: one compile). A shifted
principal point shifts the rendered image; its soft-path gradient matches
finite differences; a camera without distortion traces none.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import NEAR, RES, make_scene, random_mesh, render_small

import jaxshade as js


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _camera(rng, res=(24, 40), dtype=np.float64, principal=(0.31, -0.17)):
    """A random look-at camera with non-square pixels (sensor aspect != resolution aspect) and an off-center
    principal point (``principal``, sensor units: (0.31, -0.17) is (7.3, -3.7) pixels from the center)."""
    eye = rng.uniform(-5, 5, 3)
    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    return js.Camera(eye=f(eye), target=f(eye + rng.normal(size=3)), up=f(rng.normal(size=3)), focal=f(1.3),
                     sensor=f((1.1, 1.7)), resolution=res, principal=f(principal))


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
    # FoVPerspectiveCameras (centered): K[1, 1] = 1 / tan(fov / 2), K[0, 0] = K[1, 1] / aspect_ratio (NDC)
    cam = cam.replace(principal=np.zeros(2))
    ref = _pixels(cam, pts)
    p3 = cam.as_pytorch3d()
    fx, fy = np.asarray(p3["focal_length"])
    fov = 2 * math.degrees(math.atan(1 / fy))
    back = js.Camera.from_pytorch3d(p3["R"], p3["T"], (M, N), fov=fov, aspect_ratio=fy / fx)
    np.testing.assert_allclose(_pixels(back, pts), ref, rtol=0, atol=1e-9)
    batched = js.Camera.from_pytorch3d(np.asarray(p3["R"])[None], np.asarray(p3["T"])[None], (M, N), fov=fov,
                                       aspect_ratio=fy / fx)  # PyTorch3D's batch of one
    np.testing.assert_allclose(_pixels(batched, pts), ref, rtol=0, atol=1e-9)


def test_invalid_inputs_raise(rng):
    """A principal point outside the image, skew, non-radial distortion and bad rotations are named errors."""
    R, t = _rotation(rng), np.zeros(3)
    res = (24, 40)
    for cx, cy in ((-0.5, 12), (40.5, 12), (20, -1), (20, 24.01)):
        with pytest.raises(js.SceneError, match=rf"principal point is at pixel \({cx:g}, {cy:g}\), outside"):
            js.Camera.from_matrices(R, t, [[30, 0, cx], [0, 30, cy], [0, 0, 1]], res)
    js.Camera.from_matrices(R, t, [[30, 0, 40], [0, 30, 0], [0, 0, 1]], res)  # on the border: inside
    with pytest.raises(js.SceneError, match="outside"):  # OpenCV: cx = -1 + 0.5 is still outside
        js.Camera.from_opencv(R, t, [[30, 0, -1], [0, 30, 12], [0, 0, 1]], res)
    with pytest.raises(js.SceneError, match="no skew"):
        js.Camera.from_matrices(R, t, [[30, 2, 20], [0, 30, 12], [0, 0, 1]], res)
    with pytest.raises(js.SceneError, match="no skew"):
        js.Camera.from_opencv(R, t, [[30, 2, 20], [0, 30, 12], [0, 0, 1]], res)
    with pytest.raises(js.SceneError, match="tangential"):
        js.Camera.from_opencv(R, t, [[30, 0, 20], [0, 30, 12], [0, 0, 1]], res, dist=(-0.1, 0.0, 1e-3, 0.0, 0.0))
    with pytest.raises(js.SceneError, match="not a rotation"):
        js.Camera.from_matrices(2 * R, t, [[30, 0, 20], [0, 30, 12], [0, 0, 1]], res)
    with pytest.raises(js.SceneError, match="reflection"):
        js.Camera.from_matrices(-R, t, [[30, 0, 20], [0, 30, 12], [0, 0, 1]], res)
    cam = _camera(rng, dtype=np.float32)
    view, proj = (np.asarray(a) for a in cam.as_opengl(far=10.0))
    shifted = proj.copy()
    shifted[0, 2] = 1.2  # glFrustum with l > 0: the axis passes left of the image
    with pytest.raises(js.SceneError, match="OpenGL frustum.*outside"):
        js.Camera.from_opengl(view, shifted, res)
    with pytest.raises(js.SceneError, match="transpose"):
        js.Camera.from_opengl(view, proj.T, res)
    p3 = cam.as_pytorch3d()
    with pytest.raises(js.SceneError, match=r"principal_point \(NDC\).*outside"):
        js.Camera.from_pytorch3d(p3["R"], p3["T"], res, focal_length=1.0, principal_point=(1.8, 0.0))
    with pytest.raises(js.SceneError, match="principal_point.*outside"):
        js.Camera.from_pytorch3d(p3["R"], p3["T"], res, focal_length=30.0, principal_point=(41.0, 3.0), in_ndc=False)
    with pytest.raises(js.SceneError, match="exactly one"):
        js.Camera.from_pytorch3d(p3["R"], p3["T"], res)
    with pytest.raises(js.SceneError, match=r"Camera.principal must be \(px, py\)"):
        cam.replace(principal=np.zeros(3, np.float32))
    distorted = cam.replace(distortion=np.float32([-0.1, 0.01]))
    for convert in (lambda: distorted.as_opengl(far=10.0), distorted.as_pytorch3d):
        with pytest.raises(js.SceneError, match="no lens distortion"):
            convert()


def test_scene_checks_principal_point_and_distortion():
    """validate_scene (which render runs first) rejects a principal point outside the image and a distortion
    that folds the image; the principal point on the border and a mild distortion pass."""
    scene = random_mesh(0, dtype=np.float32)
    cam = scene.camera  # 32 x 32 pixels, sensor (H, W) = (1.6, 1.4): a pixel is 0.04375 wide, 0.05 tall
    js.validate_scene(scene.replace(camera=cam.replace(principal=np.float32([0.7, -0.8]))))  # on the border
    with pytest.raises(js.SceneError, match=r"Camera.principal: the principal point is at pixel \(32.2286, 16\)"):
        js.validate_scene(scene.replace(camera=cam.replace(principal=np.float32([0.71, 0.0]))))
    with pytest.raises(js.SceneError, match="Camera.principal contains NaN"):
        js.validate_scene(scene.replace(camera=cam.replace(principal=np.float32([np.nan, 0.0]))))
    js.validate_scene(scene.replace(camera=cam.replace(distortion=np.float32([-0.2, 0.02]))))
    with pytest.raises(js.SceneError, match="folds the image"):  # 1 + 3 k1 r^2 < 0 from r = 0.58 on
        js.validate_scene(scene.replace(camera=cam.replace(distortion=np.float32([-1.0, 0.0]))))
    with pytest.raises(js.SceneError, match="folds the image"):
        js.render(scene.replace(camera=cam.replace(principal=np.float32([0.0, 0.0]),
                                                   distortion=np.float32([-1.0, 0.0]))))


def test_opencv_projection_and_round_trip(x64, rng):
    """cv2.projectPoints written out: x = X/Z, y = Y/Z, d = 1 + k1 r^2 + k2 r^4, u = fx x d + cx (pixel
    centers at integers), so jaxshade's pixel is (u + 0.5, v + 0.5)."""
    res = (24, 40)
    K = np.array([[31.0, 0, 13.25], [0, 27.0, 15.5], [0, 0, 1]])
    for dist in (None, (-0.12, 0.03), (-0.12, 0.03, 0.0, 0.0, 0.0)):
        R, t = _rotation(rng), rng.uniform(-2, 2, 3)
        cam = js.Camera.from_opencv(R, t, K, res, dist)
        assert (cam.distortion is None) == (dist is None)
        pc = np.concatenate([rng.uniform(-1, 1, (50, 2)), rng.uniform(1, 6, (50, 1))], axis=1)
        x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        k1, k2 = (0.0, 0.0) if dist is None else dist[:2]
        r2 = x * x + y * y
        d = 1 + k1 * r2 + k2 * r2 * r2
        uv = np.stack([K[0, 0] * x * d + K[0, 2], K[1, 1] * y * d + K[1, 2]], axis=1)
        np.testing.assert_allclose(_pixels(cam, (pc - t) @ R), uv + 0.5, rtol=0, atol=1e-9)
        assert float(cam.cx) == pytest.approx(13.75, abs=1e-12) and float(cam.cy) == pytest.approx(16.0, abs=1e-12)
        R2, t2, K2, d2 = (np.asarray(a) for a in cam.as_opencv())
        np.testing.assert_allclose(R2, R, rtol=0, atol=1e-14)
        np.testing.assert_allclose(t2, t, rtol=0, atol=1e-12)
        np.testing.assert_allclose(K2, K, rtol=1e-14, atol=1e-14)
        np.testing.assert_array_equal(d2, (k1, k2, 0, 0, 0))
        back = js.Camera.from_opencv(R2, t2, K2, res, None if dist is None else d2)
        for a, b in zip(back.as_opencv(), (R2, t2, K2, d2)):
            np.testing.assert_allclose(np.asarray(a), b, rtol=0, atol=1e-12)
        # jaxshade's own K is OpenCV's plus 0.5 on cx, cy
        np.testing.assert_allclose(np.asarray(cam.as_matrices()[2]), K + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]],
                                   rtol=1e-14, atol=1e-14)


def test_opengl_off_center_frustum(x64, rng):
    """glFrustum(l, r, b, t, n, f) with l != -r, b != -t: clip = P V X, NDC, viewport; from_opengl of it projects
    the same, as_opengl gives glFrustum's matrix back."""
    res = (24, 40)
    M, N = res
    n, f, l, r, b, t = 0.5, 30.0, -0.21, 0.38, -0.1, 0.17
    P = np.array([[2 * n / (r - l), 0, (r + l) / (r - l), 0], [0, 2 * n / (t - b), (t + b) / (t - b), 0],
                  [0, 0, -(f + n) / (f - n), -2 * f * n / (f - n)], [0, 0, -1, 0]])
    V = np.eye(4)
    V[:3, :3], V[:3, 3] = _rotation(rng), rng.uniform(-3, 3, 3)
    cam = js.Camera.from_opengl(V, P, res)
    assert cam.near == pytest.approx(n, rel=1e-12)
    eye_pts = np.concatenate([rng.uniform(-0.3, 0.3, (50, 2)), -rng.uniform(1, 6, (50, 1))], axis=1)  # -z: ahead
    pts = (eye_pts - V[:3, 3]) @ V[:3, :3]
    clip = np.concatenate([pts, np.ones((50, 1))], axis=1) @ (P @ V).T
    ndc = clip[:, :3] / clip[:, 3:]
    window = np.stack([(ndc[:, 0] + 1) * N / 2, (1 - ndc[:, 1]) * M / 2], axis=1)
    np.testing.assert_allclose(_pixels(cam, pts), window, rtol=0, atol=1e-9)
    # the axis (x_ndc = (r + l) / (r - l) at the frustum's center line x = 0) lands on (cx, cy)
    assert float(cam.cx) == pytest.approx((1 - (r + l) / (r - l)) * N / 2, abs=1e-12)
    assert float(cam.cy) == pytest.approx((1 + (t + b) / (t - b)) * M / 2, abs=1e-12)
    for a, want in zip(cam.as_opengl(far=f), (V, P)):
        np.testing.assert_allclose(np.asarray(a), want, rtol=0, atol=1e-12)


def test_shifted_principal_point_shifts_the_image(x64):
    """Moving the principal point by (3, -2) pixels moves the hard image by (3, -2) pixels: face ids equal
    exactly where both images see the same pixels, colors to float64 rounding."""
    scene = random_mesh(0)
    cam = scene.camera  # sensor (1.6, 1.4) on 32 x 32 pixels
    M, N = cam.resolution
    dx, dy = 3, -2
    H, W = (float(s) for s in np.asarray(cam.sensor))
    shifted = cam.replace(principal=np.array([dx * W / N, dy * H / M]))
    assert (float(shifted.cx), float(shifted.cy)) == pytest.approx((N / 2 + dx, M / 2 + dy), abs=1e-12)
    img, ids, _, depth = render_small(scene)
    img2, ids2, _, depth2 = render_small(scene.replace(camera=shifted))
    src = (slice(max(0, -dy), M - max(0, dy)), slice(max(0, -dx), N - max(0, dx)))
    dst = (slice(max(0, dy), M + min(0, dy)), slice(max(0, dx), N + min(0, dx)))
    assert (ids[src] >= 0).sum() > 100 and len(np.unique(ids[src])) > 8  # the overlap sees most of the mesh
    np.testing.assert_array_equal(ids2[dst], ids[src])
    np.testing.assert_allclose(img2[dst], img[src], rtol=0, atol=1e-10)
    np.testing.assert_allclose(depth2[dst], depth[src], rtol=1e-12, atol=0)
    assert not np.array_equal(ids2, ids)


@pytest.mark.parametrize("mode, field", [("edge", "principal"), ("blur", "principal"),
                                         pytest.param("edge", "distortion", marks=pytest.mark.slow)])
def test_soft_gradient_in_calibration(x64, mode, field):
    """d(weighted soft image)/d principal (and d/d distortion) against central finite differences (float64,
    eps = 1e-6), for the default (silhouette-edge) soft coverage (14-20 s) and the blur (7-10 s), one compile each
    (the distortion: slow, 22 s)."""
    scene = random_mesh(1)
    cam = scene.camera.replace(principal=np.array([0.13, -0.07]),
                               distortion=np.array([-0.2, 0.05]) if field == "distortion" else None)
    scene = scene.replace(camera=cam)
    W = np.random.default_rng(3).uniform(-1, 1, RES + (3,))
    soft = js.Soft(mode="blur", sigma=0.6) if mode == "blur" else js.Soft()
    plan = js.plan_raster(scene.mesh, cam, soft=soft, headroom=1.5, margin=2.0)

    def loss(p):
        sc = scene.replace(camera=cam.replace(**{field: p}))
        return jnp.sum(js.render(sc, coverage=soft, plan=plan) * W)

    run = jax.jit(jax.value_and_grad(loss))  # one program for the gradient and the differences
    p0 = jnp.asarray(getattr(cam, field))
    g = np.asarray(run(p0)[1])
    eps = 1e-6
    fd = [(float(run(p0.at[i].add(eps))[0]) - float(run(p0.at[i].add(-eps))[0])) / (2 * eps) for i in range(2)]
    assert np.all(np.abs(g) > 1e-2), g  # the image moves with the parameter
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6)


def test_no_distortion_traces_none(x64, rng):
    """Effects on demand: a camera without distortion has no distortion leaf and its projection has no
    radius (no reduce_sum); with one, both appear. The principal point is one add either way."""
    cam = _camera(rng)
    pts = jnp.asarray(rng.uniform(-1, 1, (5, 3)) + [0, 0, 3])

    def jaxpr(c):
        return jax.make_jaxpr(lambda c: js.camera_to_pixels(pts, c))(c)

    plain, bent = jaxpr(cam), jaxpr(cam.replace(distortion=np.array([-0.1, 0.01])))
    assert len(plain.jaxpr.invars) == 6 and len(bent.jaxpr.invars) == 7  # eye, target, up, focal, sensor, principal
    assert "reduce_sum" not in str(plain) and "reduce_sum" in str(bent)
    assert len(bent.eqns) > len(plain.eqns)


def test_distortion_moves_vertices_and_triangles_stay_straight(x64):
    """Radial distortion is applied to the projected vertices; edges are straight between them. Against
    per-pixel undistortion of a square (pixel center -> undistorted ray -> inside the square?), the chords'
    error falls with the square of the mesh's edge length: with 2 triangles (24-pixel sides bowed by 0.6 pixel)
    40 pixel centers up to 0.1 pixel inside the true outline are missed (all those the bow sweeps over), with an
    8 x 8 grid (3-pixel cells, sagitta ~0.01 pixel) only 8 centers within 0.02 pixel of it (where the outline
    crosses a row or column of centers)."""
    k1, half = -0.5, 0.31  # the square spans normalized coordinates [-0.31, 0.31]^2 at depth 3
    M, N = RES
    f = 2.0 * N / 1.5  # fx = fy in pixels of focal 2, sensor 1.5
    jj, ii = np.meshgrid(np.arange(N) + 0.5, np.arange(M) + 0.5)
    xd, yd = (jj - N / 2) / f, (ii - M / 2) / f
    x, y = xd.copy(), yd.copy()
    for _ in range(100):  # undistort: x = x_d / (1 + k1 r^2), r from the current estimate (a contraction here)
        d = 1 + k1 * (x * x + y * y)
        x, y = xd / d, yd / d
    d = 1 + k1 * (x * x + y * y)
    assert np.max(np.abs(x * d - xd)) < 1e-14 and np.max(np.abs(y * d - yd)) < 1e-14
    inside = (np.abs(x) < half) & (np.abs(y) < half)
    scenes = []
    for cells in (1, 8):
        g = np.linspace(-3 * half, 3 * half, cells + 1)
        X, Y = np.meshgrid(g, g)
        verts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
        idx = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
        a, b, c, e = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
        faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, e], -1).reshape(-1, 3)])
        scene = make_scene(verts, faces, eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), focal=2.0, sensor=(1.5, 1.5))
        scenes.append(scene.replace(camera=scene.camera.replace(distortion=np.array([k1, 0.0]))))
    plans = [js.plan_raster(sc.mesh, sc.camera, cull_backfaces=False) for sc in scenes]
    plan = plans[0].union(plans[1])
    # a pixel center's distance to the true outline, in pixels of the undistorted plane (an upper bound: the
    # distortion's radial scale 1 + 3 k1 r^2 is below 1 here)
    depth = np.abs(np.maximum(np.abs(x), np.abs(y)) - half) * f
    wrong = [(np.asarray(js.rasterize(sc.mesh, sc.camera, plan=plan).face_id) >= 0) != inside for sc in scenes]
    coarse, fine = (float(depth[w].max(initial=0.0)) for w in wrong)
    assert wrong[0].sum() >= 20 and coarse > 0.1, (wrong[0].sum(), coarse)
    assert fine < 0.02, (wrong[1].sum(), fine)  # measured: 8 pixels, 0.0105


def test_converted_cameras_render_the_same_image(x64):
    """An off-center look-at camera, rebuilt from each convention, renders the same hard image (float64
    rounding)."""
    scene = random_mesh(0)  # focal 1.5, sensor (1.6, 1.4): non-square pixels
    cam = scene.camera.replace(principal=np.array([-0.12, 0.09]))
    scene = scene.replace(camera=cam)
    ref, ref_ids, _, _ = render_small(scene)
    R, t, K = cam.as_matrices()
    view, proj = cam.as_opengl(far=50.0)
    p3 = cam.as_pytorch3d()
    cv = cam.as_opencv()  # (R, t, K, dist): dist is all zero, so the OpenCV camera has no distortion either
    others = {
        "matrices": js.Camera.from_matrices(R, t, K, RES, near=NEAR),
        "opencv": js.Camera.from_opencv(*cv[:3], RES, cv[3], near=NEAR),
        "opengl": js.Camera.from_opengl(view, proj, RES),
        "pytorch3d": js.Camera.from_pytorch3d(p3["R"], p3["T"], RES, focal_length=p3["focal_length"],
                                              principal_point=p3["principal_point"], near=NEAR),
    }
    for name, other in others.items():
        assert other.near == pytest.approx(NEAR) and other.resolution == RES, name
        img, ids, _, _ = render_small(scene.replace(camera=other.replace(near=NEAR)))
        np.testing.assert_array_equal(ids, ref_ids, err_msg=name)
        np.testing.assert_allclose(img, ref, rtol=0, atol=1e-10, err_msg=name)
