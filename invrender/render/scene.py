"""Mitsuba scene-dict pieces shared by synthesis, rendering and tests."""

from __future__ import annotations

import math

import numpy as np

MI_TO_CV = np.diag([-1.0, -1.0, 1.0, 1.0])
"""Mitsuba camera axes (+x left, +y up, +z forward) -> OpenCV (+x right, +y down, +z forward);
its own inverse, so ``to_world_mitsuba = c2w_opencv @ MI_TO_CV``."""


def perspective_sensor(mi, K: np.ndarray, c2w_world: np.ndarray, width: int, height: int, spp: int = 16,
                       rfilter: str = "box") -> dict:
    """A Mitsuba ``perspective`` sensor dict for OpenCV intrinsics *K* (no skew) and
    camera-to-world *c2w_world* (OpenCV axes, dataset world coordinates)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(fx - fy) > 1e-6 * fx or abs(K[0, 1]) > 1e-9 * fx:
        raise ValueError("perspective_sensor: Mitsuba's perspective camera needs square pixels and no skew")
    fov = math.degrees(2.0 * math.atan(0.5 * width / fx))
    return {
        "type": "perspective", "fov": fov, "fov_axis": "x",
        # principal point offsets in units of the image size (Mitsuba's convention)
        "principal_point_offset_x": float((cx + 0.5) / width - 0.5),
        "principal_point_offset_y": float((cy + 0.5) / height - 0.5),
        "to_world": mi.ScalarTransform4f(np.asarray(c2w_world, np.float64) @ MI_TO_CV),
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": rfilter},
                 "pixel_format": "rgba"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def world_c2w(vs, view: int) -> np.ndarray:
    """Camera-to-world of a ViewSet view in the dataset's world coordinates."""
    out = np.array(vs.c2w[view], np.float64)  # rotation unchanged: scale_mat is scale + shift
    out[:3, 3] = vs.to_world(out[None, :3, 3])[0]
    return out
