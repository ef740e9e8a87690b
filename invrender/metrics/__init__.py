"""Metrics: geometry (Chamfer, normals, IoU) and images (PSNR, SSIM). numpy/scipy/skimage only."""

from __future__ import annotations

import numpy as np


def chamfer_l1(points_a: np.ndarray, points_b: np.ndarray) -> dict:
    """Symmetric Chamfer-L1 between point sets ``[Na, 3]`` and ``[Nb, 3]``: the mean of the two
    mean nearest-neighbour distances (accuracy a->b, completeness b->a), the quantity DTU and
    IDR report, without DTU's evaluation protocol (its observation-mask crop, 20 mm outlier cap
    and point-density downsampling): figures are not comparable to published DTU tables."""
    from scipy.spatial import cKDTree

    d_ab, _ = cKDTree(points_b).query(points_a, workers=-1)
    d_ba, _ = cKDTree(points_a).query(points_b, workers=-1)
    return {"chamfer_l1": float(0.5 * (d_ab.mean() + d_ba.mean())),
            "accuracy": float(d_ab.mean()), "completeness": float(d_ba.mean())}


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """*count* points uniformly on a triangle mesh (area-weighted, seeded)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts)


def psnr(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB of images in [0, 1] (optionally only over mask pixels)."""
    diff = (np.asarray(pred, np.float64) - np.asarray(target, np.float64)) ** 2
    if mask is not None:
        diff = diff[mask]
    mse = float(diff.mean()) if diff.size else float("nan")
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def ssim(pred: np.ndarray, target: np.ndarray) -> float:
    """SSIM of two RGB images in [0, 1] (scikit-image, Gaussian window as Wang et al.)."""
    from skimage.metrics import structural_similarity

    return float(structural_similarity(pred, target, channel_axis=-1, data_range=1.0,
                                       gaussian_weights=True, sigma=1.5, use_sample_covariance=False))


def normal_angle_deg(n_pred: np.ndarray, n_true: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit normals ``[..., 3]``."""
    a = n_pred / np.maximum(np.linalg.norm(n_pred, axis=-1, keepdims=True), 1e-12)
    b = n_true / np.maximum(np.linalg.norm(n_true, axis=-1, keepdims=True), 1e-12)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def outline_offset_px(coverage: np.ndarray, mask: np.ndarray) -> float:
    """Signed mean distance in pixels by which a rendered outline lies outside a mask's:
    (rendered area - mask area) / mask perimeter, positive when the render is larger.
    *coverage*: ``[H, W]`` the render's pixel coverage in [0, 1] (or a boolean hit mask);
    *mask*: ``[H, W]`` bool. The perimeter is scikit-image's Crofton estimate over 4
    directions (within 1 % for discs, 6 % short on an axis-aligned square), so a disc grown by
    d pixels reads d. IoU alone does not say which way a fit is off; this does."""
    from skimage.measure import perimeter_crofton

    m = np.asarray(mask, bool)
    length = float(perimeter_crofton(m, 4)) if m.any() else 0.0
    if length <= 0:
        return 0.0
    return float((np.asarray(coverage, np.float64).sum() - m.sum()) / length)


def channel_scale(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per-channel least-squares scale ``s`` minimising ``|s * pred - target|^2`` over the
    rows of ``[N, C]`` arrays (Stanford-ORB's alignment for albedo, which inverse rendering
    recovers only up to the light's scale)."""
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    return np.sum(pred * target, 0) / np.maximum(np.sum(pred * pred, 0), 1e-12)
