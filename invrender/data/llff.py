"""LLFF layout::

    root/poses_bounds.npy     [N, 17]: per view a 3x5 matrix (row-major) [R | t | hwf] then (near, far)
    root/images/ or images_<f>/   photos, sorted file names = pose rows in order
    root/masks/  or masks_<f>/    optional masks with the same stems (.png)

``R``'s columns are the camera's (down, right, backwards) axes in world coordinates, ``t`` its
centre; ``hwf`` = (H, W, focal) of the *full-resolution* images, so for ``images_<f>`` H, W and
focal divide by ``f`` (checked against the files). OpenCV axes are (right, down, forward) =
``(R[:, 1], R[:, 0], -R[:, 2])``. Principal point: the image centre. The data has no
scale_mat: it is computed from the masks.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .common import (HDR_DIR, LDR, check_finite, check_rotation, hdr_paths_for, ids_from_names,
                     list_files, make_viewset, read_images, read_masks, resolve_images_mode, soft_warning)
from .normalize import compute_scale_mat, normalize_c2w
from .viewset import ViewSet

POSES = "poses_bounds.npy"


def image_folders(root: Path) -> dict[int, Path]:
    """Downsample factor -> image folder (``images`` is factor 1), for folders holding images."""
    out = {}
    for d in root.iterdir():
        m = re.fullmatch(r"images(?:_(\d+))?", d.name)
        if m and d.is_dir() and list_files(d, LDR):
            out[int(m.group(1) or 1)] = d
    return dict(sorted(out.items()))


def _mask_folder(root: Path, factor: int) -> Path | None:
    names = ["masks", "masks_1"] if factor == 1 else [f"masks_{factor}"]
    return next((root / n for n in names if (root / n).is_dir()), None)


def _read_poses(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing; the LLFF layout needs poses_bounds.npy [N, 17]")
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise DatasetError(f"{path}: unreadable ({e}); re-save it with numpy.save") from None
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise DatasetError(f"{path}: shape {arr.shape}, expected [N, 17] (3x5 pose + near, far per view)")
    return arr.astype(np.float64)


def load_llff(root: str | Path, images: str = "auto", mask_threshold: float = 0.5,
              factor: int | None = None) -> ViewSet:
    """Load an LLFF dataset (module docstring) as a normalised :class:`ViewSet`.

    *factor*: use ``images_<factor>/`` (1: ``images/``); ``None`` picks the smallest factor
    with images and masks (``masks_<factor>/``), else the smallest with images.
    """
    root = Path(root)
    pb_path = root / POSES
    arr = _read_poses(pb_path)
    n = len(arr)
    folders = image_folders(root)
    if not folders:
        raise DatasetError(f"{root}: no images/ or images_<f>/ folder with images; add the photos")
    if factor is None:  # the usual layout has images/, images_4/, images_8/ and masks at one factor
        factor = next((f for f in folders if _mask_folder(root, f) is not None), next(iter(folders)))
    if factor not in folders:
        raise DatasetError(f"{root / f'images_{factor}'}: no such image folder (factor={factor}); "
                           f"available factors: {', '.join(map(str, folders))}")
    img_dir = folders[factor]
    ldr_paths = list_files(img_dir, LDR)
    if len(ldr_paths) != n:
        raise DatasetError(f"{pb_path} has {n} poses but {img_dir} has {len(ldr_paths)} images; "
                           f"they must match one to one (sorted file names = pose rows)")

    poses = arr[:, :15].reshape(n, 3, 5)   # [n_views, 3, 5]: [R | t | hwf]
    bounds = arr[:, 15:17]                 # [n_views, 2]: near, far
    c2w_world = np.tile(np.eye(4), (n, 1, 1))
    for i, p in enumerate(ldr_paths):
        where = f"{pb_path} row {i} ({p.name})"
        check_finite(arr[i], where)
        R = np.stack([poses[i, :, 1], poses[i, :, 0], -poses[i, :, 2]], axis=1)  # [right, down, forward]
        c2w_world[i, :3, :3] = check_rotation(R, where)
        c2w_world[i, :3, 3] = poses[i, :, 3]

    use_hdr = resolve_images_mode(images, (root / HDR_DIR).is_dir(), root)
    img_paths = hdr_paths_for(root, ldr_paths) if use_hdr else ldr_paths
    imgs, _ = read_images(img_paths)      # [n_views, H, W, 3]
    H, W = imgs.shape[1:3]
    Hf, Wf, focal = poses[:, 0, 4], poses[:, 1, 4], poses[:, 2, 4]   # full resolution, [n_views]
    bad = np.flatnonzero((np.abs(Hf / factor - H) > 1) | (np.abs(Wf / factor - W) > 1) | (focal <= 0))
    if len(bad):
        i = bad[0]
        raise DatasetError(f"{img_paths[i]}: image is {W}x{H} (WxH) but {POSES} row {i} gives full-resolution "
                           f"{Wf[i]:g}x{Hf[i]:g}, focal {focal[i]:g}, i.e. {Wf[i] / factor:g}x{Hf[i] / factor:g} "
                           f"at factor {factor}; use the images_<f> folder that matches the poses")
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = focal * W / Wf
    K[:, 1, 1] = focal * H / Hf
    K[:, 0, 2] = (W - 1) / 2
    K[:, 1, 2] = (H - 1) / 2
    K[:, 2, 2] = 1.0

    warns: list[str] = []
    mask_dir = _mask_folder(root, factor)
    if mask_dir is None:
        masks = np.ones((n, H, W), bool)
        warns.append(f"{root}: no masks_{factor}/ folder, so no masks: every pixel is treated as object")
    else:
        mask_files = list_files(mask_dir, LDR)
        by_stem = {}
        for q in sorted(mask_files, key=lambda q: q.suffix.lower() != ".png"):  # prefer .png
            by_stem.setdefault(q.stem, q)
        missing = [p for p in ldr_paths if p.stem not in by_stem]
        if missing:
            raise DatasetError(f"{mask_dir / (missing[0].stem + '.png')}: missing mask for {missing[0].name} "
                               f"({len(missing)} images without a mask); add it")
        if len(by_stem) != n:
            extra = sorted(set(by_stem) - {p.stem for p in ldr_paths})
            raise DatasetError(f"{by_stem[extra[0]]}: mask with no image in {img_dir} ({len(by_stem)} masks "
                               f"for {n} images); remove it")
        masks, soft = read_masks([by_stem[p.stem] for p in ldr_paths], (H, W), mask_threshold, ldr_paths)
        if soft:
            warns.append(soft_warning(soft, mask_threshold))

    S, w = compute_scale_mat(K, c2w_world, masks, source=str(pb_path))
    warns += w
    # The depth bounds check the camera convention: the object centre should lie between them.
    depth = np.einsum("nj,nj->n", S[:3, 3] - c2w_world[:, :3, 3], c2w_world[:, :3, 2])  # [n_views]
    outside = (depth < 0.5 * bounds[:, 0]) | (depth > 1.5 * bounds[:, 1])
    if outside.mean() > 0.1:
        warns.append(f"{pb_path}: the object centre lies outside the near/far bounds in {outside.sum()} of {n} "
                     f"views; the poses or bounds may use another convention")
    return make_viewset(images=imgs, masks=masks, K=K, c2w=normalize_c2w(c2w_world, S), scale_mat=S,
                        view_ids=ids_from_names(ldr_paths), image_paths=img_paths, format="llff",
                        root=root, warnings=warns, factor=factor)
