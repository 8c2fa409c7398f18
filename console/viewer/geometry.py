"""Triangle meshes of MuJoCo primitives (z is the axis of capsules and cylinders, as in MuJoCo)."""

from __future__ import annotations

import numpy as np


def uv_sphere(rings: int = 10, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere: vertices (V, 3) float32, faces (F, 3) uint32; ring 0 and `rings` are the poles."""
    theta = np.linspace(0, np.pi, rings + 1)
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")  # (rings+1, segments)
    vertices = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    faces = []
    for i in range(rings):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            c, d = a + segments, b + segments
            faces += [(a, c, b), (b, c, d)]
    return vertices.astype(np.float32), np.asarray(faces, np.uint32)


def capsule(radius: float, half_length: float) -> tuple[np.ndarray, np.ndarray]:
    """A sphere whose two halves are pushed apart along z: a capsule with no seams to stitch."""
    vertices, faces = uv_sphere(rings=12)
    out = vertices * radius
    out[:, 2] += np.where(vertices[:, 2] >= 0, half_length, -half_length)
    return out.astype(np.float32), faces


def cylinder(radius: float, half_length: float, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder along z."""
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(phi), radius * np.sin(phi)], -1)
    top = np.concatenate([ring, np.full((segments, 1), half_length)], 1)
    bottom = np.concatenate([ring, np.full((segments, 1), -half_length)], 1)
    vertices = np.concatenate([top, bottom, [[0, 0, half_length], [0, 0, -half_length]]])
    faces = []
    ct, cb = 2 * segments, 2 * segments + 1
    for j in range(segments):
        k = (j + 1) % segments
        faces += [(j, segments + j, k), (k, segments + j, segments + k), (ct, j, k), (cb, segments + k, segments + j)]
    return vertices.astype(np.float32), np.asarray(faces, np.uint32)


def ellipsoid(radii: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces = uv_sphere()
    return (vertices * np.asarray(radii, np.float32)).astype(np.float32), faces
