"""``ViewSet``: the one in-memory form of a multi-view capture, whatever its file layout.

Conventions (the only ones used inside invrender; loaders convert to them):

* Images are linear radiance, float32, ``[n_views, H, W, 3]``; masks are bool ``[n_views, H, W]``.
* Intrinsics ``K`` are OpenCV's: pixel ``(col, row)`` has its *centre* at integer coordinates
  ``(col, row)``, so the image spans ``[-0.5, W - 0.5]``; ``u = fx x/z + skew y/z + cx``.
* ``c2w`` is camera-to-world ``[n_views, 4, 4]`` with OpenCV camera axes: +x right, +y down,
  +z forward (viewing direction).
* World coordinates inside a ViewSet are *normalised*: the object lies inside the unit
  sphere. ``scale_mat`` maps normalised to dataset world coordinates
  (``p_world = scale_mat @ p_norm``), as IDR's ``scale_mat_i`` does.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class ViewSet:
    """A loaded, validated multi-view capture in invrender's conventions (module docstring)."""

    images: np.ndarray
    """Linear RGB, float32 ``[n_views, H, W, 3]``."""
    masks: np.ndarray
    """Object masks, bool ``[n_views, H, W]``."""
    K: np.ndarray
    """Intrinsics, float64 ``[n_views, 3, 3]`` (OpenCV pixel-centre convention)."""
    c2w: np.ndarray
    """Camera-to-world in normalised coordinates, float64 ``[n_views, 4, 4]`` (OpenCV axes)."""
    scale_mat: np.ndarray
    """Normalised -> dataset world coordinates, float64 ``[4, 4]``."""
    view_ids: list[int]
    """The dataset's own number for each view (from file names), in load order."""
    image_paths: list[Path]
    """File each image was read from."""
    format: str
    """Layout it was loaded from: ``idr``, ``nerf`` or ``llff``."""
    root: Path
    """Dataset directory."""
    gt_dir: Path | None = None
    """``gt/`` directory with ground truth (synthetic captures), else ``None``."""
    warnings: list[str] = field(default_factory=list)
    """Non-fatal problems found while loading (e.g. soft masks thresholded)."""
    K_files: np.ndarray | None = None
    """Intrinsics ``[n_views, 3, 3]`` at the files' own resolution when the views were
    resampled (:func:`invrender.data.resample.resample_viewset`); ``None``: ``K`` is."""
    factor: int | None = None
    """LLFF: the downsample factor of the ``images_<factor>/`` folder read (1: ``images/``);
    ``None`` for the other layouts."""

    @property
    def n_views(self) -> int:
        return int(self.images.shape[0])

    def view_name(self, pos: int) -> str:
        """The file stem of the view at load position *pos*: its dataset number, 4 digits
        (``0007``), as in ``image/0007.png`` and the maps invrender writes per view."""
        return f"{int(self.view_ids[pos]):04d}"

    @property
    def resolution(self) -> tuple[int, int]:
        """``(H, W)``."""
        return int(self.images.shape[1]), int(self.images.shape[2])

    @property
    def camera_centers(self) -> np.ndarray:
        """Camera centres in normalised coordinates ``[n_views, 3]``."""
        return self.c2w[:, :3, 3].copy()

    @property
    def w2c(self) -> np.ndarray:
        """World(normalised)-to-camera ``[n_views, 4, 4]``."""
        return np.linalg.inv(self.c2w)

    def project(self, p_norm: np.ndarray, view: int) -> tuple[np.ndarray, np.ndarray]:
        """Project normalised points ``[N, 3]`` into *view*: pixel coords ``[N, 2]`` (col, row)
        and camera depth ``[N]``."""
        return project_points(p_norm, self.K[view], self.w2c[view])

    def to_world(self, p_norm: np.ndarray) -> np.ndarray:
        """Normalised points ``[N, 3]`` -> dataset world coordinates."""
        return transform_points(self.scale_mat, p_norm)

    def to_normalized(self, p_world: np.ndarray) -> np.ndarray:
        """Dataset world points ``[N, 3]`` -> normalised coordinates."""
        return transform_points(np.linalg.inv(self.scale_mat), p_world)

    def in_frame(self, scale_mat: np.ndarray) -> "ViewSet":
        """The same cameras normalised by another ``scale_mat`` (``[4, 4]``, a similarity): the
        world is unchanged, only its normalised frame. A NeRF capture's splits, each normalised
        by its own masks, share one world this way."""
        from .normalize import normalize_c2w

        S = self.scale_mat
        s = np.cbrt(np.linalg.det(S[:3, :3]))
        c2w_world = self.c2w.copy()
        c2w_world[:, :3, :3] = (S[:3, :3] / s) @ self.c2w[:, :3, :3]
        c2w_world[:, :3, 3] = self.to_world(self.c2w[:, :3, 3])
        scale_mat = np.asarray(scale_mat, np.float64)
        return dataclasses.replace(self, c2w=normalize_c2w(c2w_world, scale_mat), scale_mat=scale_mat)

    def subset(self, indices) -> "ViewSet":
        """A ViewSet with only the views at *indices* (positions, not view ids)."""
        idx = list(indices)
        return ViewSet(
            images=self.images[idx], masks=self.masks[idx], K=self.K[idx], c2w=self.c2w[idx],
            scale_mat=self.scale_mat, view_ids=[self.view_ids[i] for i in idx],
            image_paths=[self.image_paths[i] for i in idx], format=self.format, root=self.root,
            gt_dir=self.gt_dir, warnings=list(self.warnings),
            K_files=None if self.K_files is None else self.K_files[idx], factor=self.factor,
        )


def transform_points(M: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine transform to points ``[N, 3]``."""
    p = np.asarray(p, np.float64)
    return p @ M[:3, :3].T + M[:3, 3]


def project_points(p: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of world points ``[N, 3]`` -> (pixels ``[N, 2]``, depth ``[N]``)."""
    p_cam = transform_points(w2c, p)
    z = p_cam[:, 2]
    uvw = p_cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 projection ``P = K [R | t]`` into ``K`` (3x3, positive diagonal, K[2,2]=1)
    and camera-to-world ``c2w`` (4x4, OpenCV axes). Same result as IDR's ``load_K_Rt_from_P``."""
    import scipy.linalg

    P = np.asarray(P, np.float64)[:3, :4]
    M = P[:, :3]
    # RQ decomposition M = K R with K upper triangular.
    K, R = scipy.linalg.rq(M)
    signs = np.sign(np.diag(K))
    signs[signs == 0] = 1.0
    D = np.diag(signs)
    K = K @ D
    R = D @ R
    if np.linalg.det(R) < 0:  # P was given up to a negative scale
        R = -R
        P = -P
    scale = K[2, 2]
    K = K / scale
    t = np.linalg.solve(K, P[:, 3] / scale)
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = t
    return K, np.linalg.inv(w2c)


def compose_projection(K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """``K [R | t]`` padded to 4x4 (IDR's ``world_mat``) from intrinsics and camera-to-world."""
    w2c = np.linalg.inv(c2w)
    P = np.eye(4)
    P[:3, :4] = K @ w2c[:3, :4]
    return P
