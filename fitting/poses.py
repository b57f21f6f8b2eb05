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

__all__ = ["rotation_matrix", "correct_camera", "camera_correction", "pose_vertices"]


def rotation_matrix(omega):
    """Rodrigues: the rotation by ``|omega|`` radians about ``omega``; float [3] -> [3, 3].

    Finite value and gradient at ``omega = 0`` (series there, double ``where``).
    """
    th2 = jnp.sum(omega * omega)
    small = th2 < 1e-8
    safe = jnp.where(small, 1.0, th2)  # NaN shim: sqrt'(0) and 1/0 where the series is used
    th = jnp.sqrt(safe)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / safe)
    x, y, z = omega[0], omega[1], omega[2]
    zero = jnp.zeros_like(x)
    K = jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])
    return jnp.eye(3, dtype=omega.dtype) + a * K + b * (K @ K)


def correct_camera(camera: Camera, correction, distance) -> Camera:
    """The camera after a rigid correction ``[omega (rad), tau (distances)]`` (float [6]); see the module table."""
    R = rotation_matrix(correction[:3])
    shift = distance * correction[3:]
    return dataclasses.replace(camera, eye=camera.target + R @ (camera.eye - camera.target) + shift,
                               target=camera.target + shift, up=R @ camera.up)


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


def pose_vertices(verts, pose, center, radius):
    """Vertices after the object pose ``[omega (rad), t (radii)]`` (float [6]) about ``center``. [Vn, 3]."""
    R = rotation_matrix(pose[:3])
    return (verts - center) @ R.T + center + radius * pose[3:]
