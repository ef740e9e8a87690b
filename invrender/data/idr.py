"""IDR / DTU layout::

    root/image/NNNN.png|jpg     8-bit photos (sRGB)
    root/image_hdr/NNNN.exr     optional linear RGB (used by images="auto" when present)
    root/mask/NNNN.png          object masks (required)
    root/cameras.npz            world_mat_<n>: K [R | t] padded to 4x4 (OpenCV)
                                scale_mat_<n>: normalised -> world (unit sphere -> bounding sphere)
    root/gt/                    optional ground truth

View ``n`` is the number in a file name, whatever its zero padding (``7.png``, ``0007.png``,
``000007.png``); images, masks and camera keys are matched by it. The normalised projection is
``world_mat @ scale_mat``, split into ``K`` and ``c2w`` as IDR's ``load_K_Rt_from_P`` does.
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .common import (HDR_DIR, LDR, check_finite, make_viewset, number_files, read_images, read_masks,
                     resolve_images_mode, soft_warning)
from .normalize import compute_scale_mat, normalize_c2w
from .viewset import ViewSet, decompose_projection

CAMERAS = "cameras.npz"


def _read_cameras(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DatasetError(f"{path}: missing; the IDR/DTU layout needs cameras.npz with world_mat_<n> "
                           f"(K[R|t], 4x4) and scale_mat_<n> for every image n")
    if not zipfile.is_zipfile(path):
        raise DatasetError(f"{path}: not a numpy .npz archive; re-export it with numpy.savez")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DatasetError(f"{path}: unreadable camera file ({e}); re-export it with numpy.savez") from None


def _keyed(cams: dict[str, np.ndarray], prefix: str) -> dict[int, str]:
    """view number -> key for keys ``<prefix><n>``."""
    return {int(m.group(1)): k for k in cams if (m := re.fullmatch(prefix + r"(\d+)", k))}


def _matrix(cams, key: str, path: Path) -> np.ndarray:
    M = np.asarray(cams[key], np.float64)
    if M.shape not in ((4, 4), (3, 4)):
        raise DatasetError(f"{path} [{key}]: shape {M.shape}, expected 4x4 (or 3x4); fix this entry")
    check_finite(M, f"{path} [{key}]")
    return M


def _ids(views) -> str:
    views = list(views)
    return ", ".join(map(str, views[:5])) + (f", ... ({len(views)} in all)" if len(views) > 5 else "")


def load_idr(root: str | Path, images: str = "auto", mask_threshold: float = 0.5) -> ViewSet:
    """Load an IDR/DTU-layout dataset (module docstring) as a normalised :class:`ViewSet`."""
    root = Path(root)
    use_hdr = resolve_images_mode(images, (root / HDR_DIR).is_dir(), root)
    src_dir = root / (HDR_DIR if use_hdr else "image")
    if not src_dir.is_dir():
        raise DatasetError(f"{src_dir}: missing image folder; the IDR/DTU layout keeps its photos in "
                           f"image/NNNN.png (or linear ones in image_hdr/NNNN.exr)")
    cam_path = root / CAMERAS
    cams = _read_cameras(cam_path)
    world_keys = _keyed(cams, "world_mat_")
    scale_keys = _keyed(cams, "scale_mat_")
    files = number_files(src_dir, (".exr",) if use_hdr else LDR)
    if not files:
        raise DatasetError(f"{src_dir}: no images; add NNNN{'.exr' if use_hdr else '.png'} files")
    if not world_keys:
        raise DatasetError(f"{cam_path}: no world_mat_<n> keys (has: {', '.join(sorted(cams)) or 'nothing'}); "
                           f"add world_mat_<n> = K[R|t] for every image n")

    no_cam = sorted(set(files) - set(world_keys))
    if no_cam:
        n = no_cam[0]
        raise DatasetError(f"{files[n]}: image of view {n} has no camera (no world_mat_{n} in {cam_path}; "
                           f"views without a camera: {_ids(no_cam)}); add the camera or remove the image")
    no_img = sorted(set(world_keys) - set(files))
    if no_img:
        n = no_img[0]
        raise DatasetError(f"{cam_path} [world_mat_{n}]: camera for view {n} has no image in {src_dir} "
                           f"(views without an image: {_ids(no_img)}); add the image (e.g. {n:04d}.png) "
                           f"or remove world_mat_{n}/scale_mat_{n}")
    views = sorted(files)

    mask_dir = root / "mask"
    if not mask_dir.is_dir():
        raise DatasetError(f"{mask_dir}: missing; the IDR/DTU layout needs an object mask mask/NNNN.png "
                           f"for every image (white = object)")
    mask_files = number_files(mask_dir, LDR)
    no_mask = [n for n in views if n not in mask_files]
    if no_mask:
        n = no_mask[0]
        raise DatasetError(f"{mask_dir / (files[n].stem + '.png')}: missing mask for image {files[n].name} (view {n}; "
                           f"views without a mask: {_ids(no_mask)}); add the mask")
    extra = sorted(set(mask_files) - set(views))
    if extra:
        raise DatasetError(f"{mask_files[extra[0]]}: mask of view {extra[0]} has no image/camera "
                           f"({len(mask_files)} masks for {len(views)} images); remove it or add the view")

    # Cameras (cheap) before pixels: bad matrices fail fast.
    world = {n: _matrix(cams, world_keys[n], cam_path) for n in views}
    warns: list[str] = []
    with_scale = [n for n in views if n in scale_keys]
    if with_scale:
        n0 = with_scale[0]
        S = _matrix(cams, scale_keys[n0], cam_path)
        if S.shape != (4, 4) or abs(np.linalg.det(S[:3, :3])) < 1e-12 * max(np.abs(S).max(), 1e-300) ** 3:
            raise DatasetError(f"{cam_path} [{scale_keys[n0]}]: scale_mat must be an invertible 4x4 matrix; fix it")
        differ = [n for n in with_scale[1:]
                  if np.abs(_matrix(cams, scale_keys[n], cam_path) - S).max() > 1e-6 * np.abs(S).max()]
        if differ:
            warns.append(f"{cam_path}: scale_mat differs between views (e.g. scale_mat_{differ[0]} vs "
                         f"scale_mat_{n0}); using scale_mat_{n0} for all views")
    else:
        S = None

    Ks, c2ws = [], []
    for n in views:
        M = world[n][:3, :3]
        sv = np.linalg.svd(M, compute_uv=False)
        if sv[-1] <= 1e-10 * sv[0]:
            raise DatasetError(f"{cam_path} [{world_keys[n]}]: camera matrix is singular (its 3x3 part has "
                               f"singular values {sv}); fix or remove view {n}")
        P = world[n] if S is None else world[n] @ S
        K, c2w = decompose_projection(P)
        Ks.append(K)
        c2ws.append(c2w)
    K = np.stack(Ks)      # [n_views, 3, 3]
    c2w = np.stack(c2ws)  # [n_views, 4, 4]

    img_paths = [files[n] for n in views]
    imgs, _ = read_images(img_paths)                                            # [n_views, H, W, 3]
    masks, soft = read_masks([mask_files[n] for n in views], imgs.shape[1:3], mask_threshold, img_paths)
    if soft:
        warns.append(soft_warning(soft, mask_threshold))
    H, W = imgs.shape[1:3]
    outside = [i for i in range(len(views)) if not (-0.5 <= K[i, 0, 2] <= W - 0.5 and -0.5 <= K[i, 1, 2] <= H - 0.5)]
    if outside:  # images resized without their cameras: the principal point leaves the image
        i = outside[0]
        raise DatasetError(f"{cam_path} [{world_keys[views[i]]}]: principal point ({K[i, 0, 2]:.1f}, {K[i, 1, 2]:.1f}) "
                           f"lies outside the {W}x{H} (WxH) image {img_paths[i].name} ({len(outside)} views); "
                           f"the cameras are for images of another size: resize the images back, or scale "
                           f"world_mat_<n> to them")
    off = np.abs(K[:, :2, 2] - [(W - 1) / 2, (H - 1) / 2]) / [W, H]  # [n_views, 2], fractions of the size
    if off.max() > 0.3:  # DTU's is 0.03; a camera for twice the size puts it at the image's edge (0.5)
        i = int(np.argmax(off.max(1)))
        warns.append(f"{cam_path} [{world_keys[views[i]]}]: principal point ({K[i, 0, 2]:.1f}, {K[i, 1, 2]:.1f}) "
                     f"is {100 * off[i].max():.0f} % of the image size from the centre of the {W}x{H} image "
                     f"{img_paths[i].name}: are the cameras for images of another size?")
    if S is None:  # no scale_mat in the data: K and c2w above are in world units
        S, w = compute_scale_mat(K, c2w, masks, source=str(cam_path))
        warns += [f"{cam_path}: no scale_mat_<n>; normalisation computed from the masks"] + w
        c2w = normalize_c2w(c2w, S)
    return make_viewset(images=imgs, masks=masks, K=K, c2w=c2w, scale_mat=S, view_ids=views,
                        image_paths=img_paths, format="idr", root=root, warnings=warns)
