"""Cameras for landmarking: the Fibonacci sphere, roll about the view axis, canonical views.

Poses are 4x4 camera-to-world matrices in OpenGL convention (``pipeline.core.render``).
"""
from __future__ import annotations

import numpy as np

from ..core.render import fibonacci_sphere, framing_distance, look_at


def sphere_cameras(center, radius: float, n: int = 42, yfov: float = np.deg2rad(30.0),
                   margin: float = 1.05) -> np.ndarray:
    """(n, 4, 4) cameras on a Fibonacci sphere around ``center``, each looking at it from a
    distance where a sphere of ``radius`` fills the view."""
    center = np.asarray(center, float)
    dist = framing_distance(radius, yfov, margin)
    return np.stack([look_at(center + d * dist, center) for d in fibonacci_sphere(n)])


def roll(pose: np.ndarray, degrees: float) -> np.ndarray:
    """``pose`` rotated by ``degrees`` about its own viewing axis (the camera z axis).

    A positive roll turns the camera counter-clockwise, so the image content turns clockwise."""
    a = np.deg2rad(degrees)
    c, s = np.cos(a), np.sin(a)
    R = np.eye(4)
    R[:2, :2] = [[c, -s], [s, c]]
    return pose @ R


def orbit(pose: np.ndarray, target, yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> np.ndarray:
    """``pose`` moved on a sphere around ``target``: yaw about the camera's y axis, pitch about
    its x axis, still looking at ``target``."""
    from scipy.spatial.transform import Rotation

    target = np.asarray(target, float)
    R = pose[:3, :3]
    rot = Rotation.from_rotvec(R[:, 1] * np.deg2rad(yaw_deg)) * Rotation.from_rotvec(R[:, 0] * np.deg2rad(pitch_deg))
    M = rot.as_matrix()
    out = np.eye(4)
    out[:3, :3] = M @ R
    out[:3, 3] = target + M @ (pose[:3, 3] - target)
    return out


def frontal_camera(center, distance: float, direction=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """The base frame's canonical camera: on ``direction`` (default the face's +z) from ``center``."""
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    return look_at(np.asarray(center, float) + distance * d, center, up)


def robust_sphere(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (median) and radius (98th percentile distance) of a scan, blind to far junk:
    where the sphere cameras look from."""
    c = np.median(vertices, axis=0)
    r = float(np.percentile(np.linalg.norm(vertices - c, axis=1), 98))
    return c, r


def pose_to_scan(pose_base: np.ndarray, inv) -> np.ndarray:
    """A base-frame camera expressed in the scan frame through the inverse similarity ``inv``
    (``geometry.rigid.Similarity``; rigid part only: the scale moves the eye, the view is the same
    picture)."""
    out = np.eye(4)
    out[:3, :3] = inv.rotation @ pose_base[:3, :3]
    out[:3, 3] = inv.apply(pose_base[:3, 3][None])[0]
    return out
