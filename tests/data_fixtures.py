"""Tiny fake datasets written with numpy: an analytic sphere seen by known cameras, saved in the
IDR, NeRF-synthetic and LLFF layouts. Used by tests/test_data_*.py."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

from invrender.data.image_io import linear_to_srgb, write_exr, write_mask, write_png  # noqa: E402
from invrender.data.viewset import compose_projection  # noqa: E402

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SPHERE_CENTRE = np.array([0.3, -0.2, 0.5])
SPHERE_RADIUS = 1.7
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class FakeScene:
    """Cameras (world units, OpenCV) and the sphere they see."""

    K: np.ndarray        # [n, 3, 3]
    c2w: np.ndarray      # [n, 4, 4]
    images: np.ndarray   # [n, H, W, 3] linear, in [0, 1]
    masks: np.ndarray    # [n, H, W] bool
    centre: np.ndarray   # [3]
    radius: float

    @property
    def n(self) -> int:
        return len(self.K)

    @property
    def hw(self) -> tuple[int, int]:
        return self.masks.shape[1], self.masks.shape[2]

    def scale_mat(self, margin: float = 1.1) -> np.ndarray:
        """The true normalisation: unit sphere -> the sphere enlarged by *margin*."""
        S = np.diag([self.radius * margin] * 3 + [1.0])
        S[:3, 3] = self.centre
        return S


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world ``[4, 4]`` at *eye* looking at *target* (x right, y down, z forward)."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    c2w[:3, 3] = eye
    return c2w


def render_sphere(K, c2w, hw, centre, radius) -> tuple[np.ndarray, np.ndarray]:
    """Ray-traced sphere at pixel centres -> (linear images ``[n, H, W, 3]``, masks ``[n, H, W]``)."""
    H, W = hw
    rows, cols = np.mgrid[0:H, 0:W].astype(float)
    pix = np.stack([cols, rows, np.ones_like(cols)], -1)                 # [H, W, 3]
    albedo = np.array([0.8, 0.5, 0.3])
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    images, masks = [], []
    for Kv, M in zip(K, c2w):
        d = pix @ np.linalg.inv(Kv).T @ M[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)                   # [H, W, 3]
        oc = M[:3, 3] - centre
        b = d @ oc
        disc = b ** 2 - (oc @ oc - radius ** 2)
        hit = disc > 0
        t = -b - np.sqrt(np.maximum(disc, 0))
        normal = (M[:3, 3] + t[..., None] * d - centre) / radius
        shade = 0.15 + 0.8 * np.clip(normal @ light, 0, 1)
        images.append(np.where(hit[..., None], shade[..., None] * albedo, 0.0))
        masks.append(hit)
    return np.asarray(images, np.float32), np.asarray(masks)


def make_scene(n=6, hw=(24, 32), f=(30.0, 30.0), c=None, distance=6.0, elevations=(20.0, -10.0),
               centre=SPHERE_CENTRE, radius=SPHERE_RADIUS) -> FakeScene:
    """*n* cameras on a ring around the sphere (elevations alternating), looking at its centre.
    ``c=None``: principal point at the image centre ``((W-1)/2, (H-1)/2)``."""
    H, W = hw
    cx, cy = c if c is not None else ((W - 1) / 2, (H - 1) / 2)
    K = np.tile(np.array([[f[0], 0, cx], [0, f[1], cy], [0, 0, 1.0]]), (n, 1, 1))
    c2w = []
    for i in range(n):
        a, e = 2 * np.pi * i / n, np.radians(elevations[i % len(elevations)])
        eye = centre + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        c2w.append(look_at(eye, centre))
    c2w = np.stack(c2w)
    images, masks = render_sphere(K, c2w, hw, centre, radius)
    return FakeScene(K=K, c2w=c2w, images=images, masks=masks, centre=np.asarray(centre, float), radius=radius)


def write_idr(root: Path, scene: FakeScene, ids=None, name="{:04d}", mask_name=None, hdr=False,
              gt=False, scale_mats=True) -> Path:
    """IDR/DTU layout: image/, mask/, cameras.npz (world_mat_<id>, scale_mat_<id>), optional
    image_hdr/ (``4 * images``) and gt/."""
    root = Path(root)
    ids = list(range(scene.n)) if ids is None else list(ids)
    mask_name = mask_name or name
    S = scene.scale_mat()
    cams = {}
    for i, vid in enumerate(ids):
        cams[f"world_mat_{vid}"] = compose_projection(scene.K[i], scene.c2w[i])
        cams[f"world_mat_inv_{vid}"] = np.linalg.inv(cams[f"world_mat_{vid}"])  # as in IDR's DTU files
        if scale_mats:
            cams[f"scale_mat_{vid}"] = S
            cams[f"scale_mat_inv_{vid}"] = np.linalg.inv(S)
        write_png(root / "image" / f"{name.format(vid)}.png", linear=scene.images[i])
        write_mask(root / "mask" / f"{mask_name.format(vid)}.png", scene.masks[i])
        if hdr:
            write_exr(root / "image_hdr" / f"{name.format(vid)}.exr", 4.0 * scene.images[i])
    np.savez(root / "cameras.npz", **cams)
    if gt:
        (root / "gt" / "albedo").mkdir(parents=True)
        (root / "gt" / "mesh.ply").write_text("ply\n")
    return root


def write_nerf(root: Path, scene: FakeScene, split="train", views=None, explicit=False) -> Path:
    """NeRF-synthetic layout: transforms_<split>.json and RGBA ``<split>/r_<i>.png`` (file_path
    without extension). Needs fx = fy and a centred principal point unless *explicit*
    (then fl_x, fl_y, cx, cy, w, h are written)."""
    root = Path(root)
    views = list(range(scene.n)) if views is None else list(views)
    H, W = scene.hw
    K0 = scene.K[0]
    meta = {"camera_angle_x": float(2 * np.arctan(0.5 * W / K0[0, 0])), "frames": []}
    if explicit:  # NeRF/COLMAP continuous pixel convention: +0.5
        meta.update(fl_x=K0[0, 0], fl_y=K0[1, 1], cx=K0[0, 2] + 0.5, cy=K0[1, 2] + 0.5, w=W, h=H)
    for i in views:
        rgba = np.concatenate([linear_to_srgb(scene.images[i]), scene.masks[i][..., None]], -1)
        write_png(root / split / f"r_{i}.png", encoded=rgba)
        meta["frames"].append({"file_path": f"./{split}/r_{i}", "transform_matrix": (scene.c2w[i] @ GL_TO_CV).tolist()})
    (root / f"transforms_{split}.json").write_text(json.dumps(meta, indent=1))
    return root


def write_llff(root: Path, scene: FakeScene, factor=2, masks=True) -> Path:
    """LLFF layout: poses_bounds.npy for full-resolution images *factor* times larger, with the
    actual images in images_<factor>/ and masks in masks_<factor>/ (``img_NNN.png``)."""
    root = Path(root)
    H, W = scene.hw
    rows = []
    for i in range(scene.n):
        R = scene.c2w[i, :3, :3]
        pose = np.stack([R[:, 1], R[:, 0], -R[:, 2], scene.c2w[i, :3, 3],
                         [H * factor, W * factor, scene.K[i, 0, 0] * factor]], axis=1)  # [3, 5]
        dist = np.linalg.norm(scene.c2w[i, :3, 3] - scene.centre)
        rows.append(np.concatenate([pose.ravel(), [dist - scene.radius, dist + scene.radius]]))
        write_png(root / f"images_{factor}" / f"img_{i:03d}.png", linear=scene.images[i])
        if masks:
            write_mask(root / f"masks_{factor}" / f"img_{i:03d}.png", scene.masks[i])
    np.save(root / "poses_bounds.npy", np.asarray(rows))
    return root
