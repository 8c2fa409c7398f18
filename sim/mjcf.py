"""Small MJCF writers for the primitive lab hardware: geoms, plates with holes, rings."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def vec(values: Sequence[float]) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def geom(name: str, kind: str, size: Sequence[float], pos: Sequence[float] = (0, 0, 0), **attrs: str) -> str:
    extra = "".join(f' {key}="{value}"' for key, value in attrs.items())
    return f'<geom name="{name}" type="{kind}" size="{vec(size)}" pos="{vec(pos)}"{extra}/>'


def plate_with_holes(
    prefix: str,
    hole_centers_y: Sequence[float],
    hole_half: float,
    half_x: float,
    half_y: float,
    height: float,
    rgba: str,
    **attrs: str,
) -> str:
    """A block of `height` standing on z=0 with square through-holes in a row along y.

    Built from boxes: two long side strips, then the pieces between the holes. The holes are open to
    the surface below, so whatever stands in them rests on the table (or a floor geom of the caller).
    """
    hz = height / 2
    strip_half_x = (half_x - hole_half) / 2
    parts = [
        geom(
            f"{prefix}_side_a",
            "box",
            (strip_half_x, half_y, hz),
            (-hole_half - strip_half_x, 0, hz),
            rgba=rgba,
            **attrs,
        ),
        geom(
            f"{prefix}_side_b", "box", (strip_half_x, half_y, hz), (hole_half + strip_half_x, 0, hz), rgba=rgba, **attrs
        ),
    ]
    edges = [-half_y]
    for center in sorted(hole_centers_y):
        edges += [center - hole_half, center + hole_half]
    edges.append(half_y)
    for index in range(0, len(edges), 2):
        low, high = edges[index], edges[index + 1]
        if high - low > 1e-6:
            parts.append(
                geom(
                    f"{prefix}_bridge{index // 2}",
                    "box",
                    (hole_half, (high - low) / 2, hz),
                    (0, (low + high) / 2, hz),
                    rgba=rgba,
                    **attrs,
                )
            )
    return "\n".join(parts)


def ring(
    prefix: str, radius: float, thickness: float, z_low: float, z_high: float, segments: int, rgba: str, **attrs: str
) -> str:
    """A thin cylindrical wall (inner radius `radius`) approximated by tangent boxes."""
    half_len = (radius + thickness) * np.tan(np.pi / segments)
    hz = (z_high - z_low) / 2
    parts = []
    for index in range(segments):
        angle = 2 * np.pi * index / segments
        center = (radius + thickness / 2) * np.array([np.cos(angle), np.sin(angle)])
        parts.append(
            geom(
                f"{prefix}{index}",
                "box",
                (thickness / 2, half_len, hz),
                (*center, z_low + hz),
                euler=f"0 0 {angle:.6f}",
                rgba=rgba,
                **attrs,
            )
        )
    return "\n".join(parts)
