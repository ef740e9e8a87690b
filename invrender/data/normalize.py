"""Normalisation for datasets without a ``scale_mat``: find the object's bounding sphere from
the cameras and masks (a coarse visual hull) and map it onto the unit sphere.

``scale_mat = translate(centre) @ scale(radius)`` maps normalised -> world, as IDR's does.
"""

from __future__ import annotations

import numpy as np

from ..errors import DatasetError


def axes_point(c2w: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to every optical axis; ``c2w`` ``[n, 4, 4]`` OpenCV -> ``[3]``."""
    o = c2w[:, :3, 3]                                             # [n, 3]
    d = c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]           # [n, 3, 3] projectors off each axis
    A = P.sum(0)
    b = np.einsum("nij,nj->i", P, o)
    return np.linalg.lstsq(A, b, rcond=1e-9)[0]


def scale_mat_from_sphere(centre: np.ndarray, radius: float) -> np.ndarray:
    """``translate(centre) @ scale(radius)`` ``[4, 4]``: the unit sphere -> the given sphere."""
    S = np.diag([radius, radius, radius, 1.0])
    S[:3, 3] = centre
    return S


def normalize_c2w(c2w_world: np.ndarray, scale_mat: np.ndarray) -> np.ndarray:
    """World camera-to-world ``[n, 4, 4]`` -> normalised, for a similarity ``scale_mat``
    (``s Q`` plus translation): centres mapped by ``scale_mat^-1``, rotations by ``Q^T``."""
    Sinv = np.linalg.inv(scale_mat)
    s = np.cbrt(np.linalg.det(scale_mat[:3, :3]))
    Q = scale_mat[:3, :3] / s
    out = c2w_world.copy()
    out[:, :3, :3] = Q.T @ c2w_world[:, :3, :3]
    out[:, :3, 3] = c2w_world[:, :3, 3] @ Sinv[:3, :3].T + Sinv[:3, 3]
    return out


def _carve(P, masks, lo, hi, n, max_miss, min_seen):
    """Voxel centres ``[M, 3]`` of an ``n^3`` grid in box [lo, hi] that fall inside the mask in all
    but *max_miss* of the views they project into and are seen by >= *min_seen* views.
    ``P`` ``[n_views, 3, 4]``: projections ``K [R | t]``."""
    H, W = masks.shape[1:]
    step = (hi - lo) / n
    axes = [lo[i] + step[i] * (np.arange(n) + 0.5) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)  # [n^3, 3]
    miss = np.zeros(len(pts), np.int16)
    seen = np.zeros(len(pts), np.int16)
    for v in range(len(P)):
        Pv = P[v].astype(np.float32)
        uvw = pts @ Pv[:, :3].T + Pv[:, 3]                        # [M, 3]
        z = uvw[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            col = np.floor(uvw[:, 0] / z + 0.5)                   # nearest pixel centre
            row = np.floor(uvw[:, 1] / z + 0.5)
        inside = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        hit = np.zeros(len(pts), bool)
        hit[inside] = masks[v][row[inside].astype(np.intp), col[inside].astype(np.intp)]
        seen += inside
        miss += inside & ~hit
        keep = miss <= max_miss
        if not keep.all():  # drop carved voxels now: later views are cheaper
            pts, miss, seen = pts[keep], miss[keep], seen[keep]
    return pts[seen >= min_seen].astype(np.float64), step


def estimate_bounding_sphere(K: np.ndarray, c2w: np.ndarray, masks: np.ndarray, *, grid: int = 64,
                             tolerance: float = 0.05, source: str = "dataset"
                             ) -> tuple[np.ndarray, float, list[str]]:
    """Bounding sphere of the object's visual hull -> (centre ``[3]``, radius, warnings).

    ``K`` ``[n, 3, 3]``, ``c2w`` ``[n, 4, 4]`` (OpenCV, any world units), ``masks`` bool
    ``[n, H, W]``. Voxels of a coarse ``(grid/2)^3`` box (around the point nearest all optical
    axes, sized by the view frustums there) survive when they fall inside the mask in all but
    ``tolerance * n`` of the views that see them (and at least half the views see them); a
    ``grid^3`` pass then refines the box around the survivors. Without masks (all True) it falls back to the axes point and the largest sphere
    that every view sees whole, with a warning.
    """
    n, H, W = masks.shape
    w2c = np.linalg.inv(c2w)
    p0 = axes_point(c2w)
    dist = np.linalg.norm(c2w[:, :3, 3] - p0, axis=1)             # [n]
    f = np.minimum(K[:, 0, 0], K[:, 1, 1])                        # [n]
    if masks.all():
        r = float(np.min(dist * np.sin(np.arctan(0.5 * min(H, W) / f))))
        return p0, r, [f"{source}: no masks (all foreground): object centre taken as the point nearest "
                       f"all optical axes and radius {r:.4g} from the camera distances; "
                       f"provide masks for a tight normalisation"]
    half = min(float(np.median(dist * 0.5 * np.hypot(H, W) / f)), 0.95 * float(dist.min()))
    lo, hi = p0 - half, p0 + half
    max_miss = int(tolerance * n)
    min_seen = max(1, (n + 1) // 2)
    P = K @ w2c[:, :3, :]                                         # [n, 3, 4]
    pts, step = _carve(P, masks, lo, hi, grid // 2, max_miss, min_seen)
    if len(pts):  # refine in the survivors' box, one coarse voxel bigger on each side
        pts, step = _carve(P, masks, pts.min(0) - step, pts.max(0) + step, grid, max_miss, min_seen)
    if len(pts) == 0:
        raise DatasetError(f"{source}: no point in space lies inside the masks of most views, so the cameras "
                           f"and masks disagree; check the camera convention/poses and that masks mark "
                           f"the object (white) and not the background")
    centre = 0.5 * (pts.min(0) + pts.max(0))
    radius = float(np.linalg.norm(pts - centre, axis=1).max() + 0.5 * np.linalg.norm(step))
    return centre, radius, []


def compute_scale_mat(K: np.ndarray, c2w: np.ndarray, masks: np.ndarray, *, margin: float = 0.1,
                      source: str = "dataset", **kw) -> tuple[np.ndarray, list[str]]:
    """``scale_mat`` ``[4, 4]`` (normalised -> world) putting the object's bounding sphere,
    enlarged by *margin*, onto the unit sphere; plus warnings. See :func:`estimate_bounding_sphere`."""
    centre, radius, warns = estimate_bounding_sphere(K, c2w, masks, source=source, **kw)
    return scale_mat_from_sphere(centre, radius * (1.0 + margin)), warns
