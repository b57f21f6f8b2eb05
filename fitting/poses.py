"""Rigid corrections of cameras and of the object's pose (:mod:`fitting.geometry`'s parameters).

``correct_camera`` applies a camera correction ``[omega (rad), tau (distances)]``, ``camera_correction`` finds
the one between two cameras, ``pose_vertices`` applies an object pose ``[omega (rad), t (radii)]``; see the
table in :mod:`fitting.geometry`.
"""
from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jaxshade import Camera

__all__ = ["rotation_matrix", "rotation_minus_identity", "corrected_view", "correct_camera", "camera_correction",
           "pose_vertices"]


def rotation_matrix(omega, *, xp=jnp):
    """Rodrigues: the rotation by ``|omega|`` radians about ``omega``; float [3] -> [3, 3].

    Finite value and gradient at ``omega = 0`` (series there, double ``where``). ``xp``: the array module
    (``numpy`` for the host's checks between steps: no device dispatch).
    """
    return xp.eye(3, dtype=omega.dtype) + rotation_minus_identity(omega, xp=xp)


def rotation_minus_identity(omega, *, xp=jnp):
    """``rotation_matrix(omega) - I`` ([3, 3]), exactly 0 at ``omega = 0``: a point moved by ``x + (R - I) x``
    is exactly ``x`` there (``R x`` rounds), so a correction of zero changes nothing, bit for bit."""
    th2 = xp.sum(omega * omega)
    small = th2 < 1e-8
    safe = xp.where(small, 1.0, th2)  # NaN shim: sqrt'(0) and 1/0 where the series is used
    th = xp.sqrt(safe)
    a = xp.where(small, 1.0 - th2 / 6.0, xp.sin(th) / th)
    b = xp.where(small, 0.5 - th2 / 24.0, (1.0 - xp.cos(th)) / safe)
    x, y, z = omega[0], omega[1], omega[2]
    zero = xp.zeros_like(x)
    K = xp.stack([xp.stack([zero, -z, y]), xp.stack([z, zero, -x]), xp.stack([-y, x, zero])])
    return a * K + b * (K @ K)


def corrected_view(eye, target, up, correction, distance, *, xp=jnp):
    """(eye, target, up) [3] each after a rigid correction ``[omega (rad), tau (distances)]`` (float [6]); a zero
    correction returns them unchanged, bit for bit."""
    Rm = rotation_minus_identity(correction[:3], xp=xp)
    shift = distance * correction[3:]
    return eye + Rm @ (eye - target) + shift, target + shift, up + Rm @ up


def correct_camera(camera: Camera, correction, distance) -> Camera:
    """The camera after a rigid correction ``[omega (rad), tau (distances)]`` (float [6]); see the module table."""
    eye, target, up = corrected_view(camera.eye, camera.target, camera.up, correction, distance)
    return dataclasses.replace(camera, eye=eye, target=target, up=up)


def camera_correction(start: Camera, truth: Camera) -> np.ndarray:
    """float64 [6]: the correction ``[omega, tau]`` that :func:`correct_camera` turns ``start`` into a camera
    with ``truth``'s eye and image (its look-at target on ``truth``'s optical axis, at ``start``'s distance).

    The rotation takes the start's look-at frame to the truth's (``R = F_truth F_start^T``, ``omega`` its
    rotation vector, angle below pi); ``tau = (eye_truth - target - R (eye - target)) / d``. What a camera fit
    of ``start`` should recover when ``truth`` rendered the targets (the benchmark's calibration).
    """
    from jaxshade.conventions import look_at

    R0 = np.asarray(look_at(start.eye, start.target, start.up)[0], np.float64)  # rows: the camera's axes
    R1 = np.asarray(look_at(truth.eye, truth.target, truth.up)[0], np.float64)
    R = R1.T @ R0
    angle = math.acos(float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    axis_sin = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # axis * sin(angle)
    omega = axis_sin * (angle / math.sin(angle) if angle > 1e-12 else 1.0)
    e0, t0 = np.asarray(start.eye, np.float64), np.asarray(start.target, np.float64)
    d = float(np.linalg.norm(e0 - t0))
    tau = (np.asarray(truth.eye, np.float64) - t0 - R @ (e0 - t0)) / d
    return np.concatenate([omega, tau])


def pose_vertices(verts, pose, center, radius, *, xp=jnp):
    """Vertices after the object pose ``[omega (rad), t (radii)]`` (float [6]) about ``center``. [Vn, 3]."""
    Rm = rotation_minus_identity(pose[:3], xp=xp)  # (a zero pose leaves the vertices exactly as they are)
    return verts + (verts - center) @ Rm.T + radius * pose[3:]
