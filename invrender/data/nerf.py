"""NeRF-synthetic (Blender) layout::

    root/transforms_{train,val,test}.json   camera_angle_x, optional fl_x/fl_y/cx/cy/w/h (file or frame
                                            level), frames[i].file_path (extension optional, .png tried),
                                            frames[i].transform_matrix (camera-to-world, OpenGL/Blender
                                            axes: x right, y up, z backward)
    root/<file_path>.png                    RGBA: alpha is the mask; RGB (sRGB decoded) is composited over
                                            black with it, the background the model renders
    root/image_hdr/<stem>.exr               optional linear RGB

A plain ``transforms.json`` (instant-ngp) is read as the train split. ``cx``/``cy`` in the file
use the continuous convention of COLMAP / instant-ngp (image spans ``[0, W]``); they are moved
by -0.5 to invrender's pixel-centre convention. Without them the principal point is the image
centre ``((W-1)/2, (H-1)/2)``. The data has no scale_mat: it is computed from the masks.
The cameras must be pinholes: a non-zero distortion coefficient (``k1 k2 k3 k4 p1 p2``) or a
``camera_model`` such as ``OPENCV_FISHEYE`` is an error that asks for undistorted images.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .common import (HDR_DIR, LDR, alpha_masks, check_finite, check_rotation, hdr_paths_for,
                     ids_from_names, make_viewset, read_images, resolve_images_mode, soft_warning)
from .normalize import compute_scale_mat, normalize_c2w
from .viewset import ViewSet

SPLITS = ("train", "val", "test")
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips camera y and z: OpenGL/Blender <-> OpenCV


def split_files(root: Path, split: str) -> list[Path]:
    """The transforms JSON file(s) for *split* (``train``, ``val``, ``test`` or ``all``)."""
    present = [root / f"transforms_{s}.json" for s in SPLITS if (root / f"transforms_{s}.json").is_file()]
    if split == "all":
        files = present or ([root / "transforms.json"] if (root / "transforms.json").is_file() else [])
    elif split in SPLITS:
        p = root / f"transforms_{split}.json"
        files = [p] if p.is_file() else []
        if not files and split == "train" and (root / "transforms.json").is_file():
            files = [root / "transforms.json"]
    else:
        raise DatasetError(f"split={split!r}: use one of {', '.join(SPLITS)} or 'all'")
    if not files:
        raise DatasetError(f"{root / f'transforms_{split}.json'}: missing (present: "
                           f"{', '.join(p.name for p in present) or 'none'}); pick another split")
    return files


def _read_json(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: unreadable JSON ({e}); fix the file") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise DatasetError(f"{path}: needs a non-empty 'frames' list; fix the file")
    return meta


def _image_file(json_path: Path, i: int, frame: dict) -> Path:
    fp = frame.get("file_path")
    if not isinstance(fp, str):
        raise DatasetError(f"{json_path}: frames[{i}] has no 'file_path'; add it")
    base = json_path.parent / fp
    candidates = [base] if base.suffix.lower() in LDR + (".exr",) else []
    candidates += [base.with_name(base.name + s) for s in (".png", ".jpg", ".jpeg", ".exr")]
    for c in candidates:
        if c.is_file():
            return c
    raise DatasetError(f"{json_path}: frames[{i}] file_path {fp!r}: no image at {base} or {base}.png; "
                       f"fix file_path or add the image")


DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
"""Distortion coefficients of instant-ngp / nerfstudio ``transforms.json``: any non-zero one
is refused (the model is a pinhole)."""
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "SIMPLE_RADIAL", "RADIAL")
"""``camera_model`` values that are a pinhole when their distortion coefficients are 0."""


def _intrinsics(meta: dict, frame: dict, hw: tuple[int, int], where: str) -> np.ndarray:
    """``K`` ``[3, 3]`` from frame-level keys, falling back to file-level ones."""
    get = lambda k: frame.get(k, meta.get(k))  # noqa: E731
    H, W = hw
    for key, size in (("w", W), ("h", H)):
        if get(key) is not None and int(get(key)) != size:
            raise DatasetError(f"{where}: '{key}' is {get(key)} but the image is {W}x{H} (WxH); fix '{key}'")
    try:
        if get("fl_x") is not None:
            fx = float(get("fl_x"))
        elif get("camera_angle_x") is not None:
            fx = 0.5 * W / np.tan(0.5 * float(get("camera_angle_x")))
        else:
            raise DatasetError(f"{where}: no 'camera_angle_x' (or 'fl_x'); add the horizontal field of view")
        if get("fl_y") is not None:
            fy = float(get("fl_y"))
        elif get("camera_angle_y") is not None:
            fy = 0.5 * H / np.tan(0.5 * float(get("camera_angle_y")))
        else:
            fy = fx
        cx = float(get("cx")) - 0.5 if get("cx") is not None else (W - 1) / 2
        cy = float(get("cy")) - 0.5 if get("cy") is not None else (H - 1) / 2
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: bad intrinsics value ({e}); fix it") from None
    model = get("camera_model")
    if model is not None and str(model).upper() not in PINHOLE_MODELS:
        raise DatasetError(f"{where}: camera_model {model!r}: invrender models pinhole cameras only; undistort "
                           f"the images (e.g. COLMAP's image_undistorter) and write camera_model 'PINHOLE'")
    try:
        distortion = {k: float(get(k)) for k in DISTORTION_KEYS if get(k) is not None}
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: bad distortion value ({e}); fix it") from None
    if any(v != 0.0 for v in distortion.values()):
        raise DatasetError(f"{where}: lens distortion {distortion}: invrender models pinhole cameras only, and "
                           f"fitting distorted photos as pinholes misplaces their pixels; undistort the images "
                           f"(e.g. COLMAP's image_undistorter) and set the coefficients to 0")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    if not np.all(np.isfinite(K)) or fx <= 0 or fy <= 0:
        raise DatasetError(f"{where}: intrinsics are not finite and positive (fx={fx}, fy={fy}); "
                           f"fix camera_angle_x / fl_x / fl_y")
    return K


def load_nerf(root: str | Path, images: str = "auto", mask_threshold: float = 0.5,
              split: str = "train") -> ViewSet:
    """Load a NeRF-synthetic dataset (module docstring) as a normalised :class:`ViewSet`.

    *split*: ``train`` (default), ``val``, ``test`` or ``all`` (every split file, in that order).
    """
    root = Path(root)
    use_hdr = resolve_images_mode(images, (root / HDR_DIR).is_dir(), root)
    entries = []  # (json path, frame index, frame, meta, image path)
    for jp in split_files(root, split):
        meta = _read_json(jp)
        for i, fr in enumerate(meta["frames"]):
            if not isinstance(fr, dict):
                raise DatasetError(f"{jp}: frames[{i}] is not an object; fix the file")
            entries.append((jp, i, fr, meta, _image_file(jp, i, fr)))

    c2w_world = []
    for jp, i, fr, _, img in entries:
        where = f"{jp} frames[{i}] ({fr.get('file_path')})"
        try:
            M = np.asarray(fr["transform_matrix"], np.float64)
        except KeyError:
            raise DatasetError(f"{where}: no 'transform_matrix'; add the 4x4 camera-to-world") from None
        except (TypeError, ValueError):
            raise DatasetError(f"{where}: 'transform_matrix' is not a 4x4 number matrix; fix it") from None
        if M.shape != (4, 4):
            raise DatasetError(f"{where}: 'transform_matrix' has shape {M.shape}, expected 4x4; fix it")
        check_finite(M, where)
        M[:3, :3] = check_rotation(M[:3, :3], where)
        c2w_world.append(M @ GL_TO_CV)
    c2w_world = np.stack(c2w_world)  # [n_views, 4, 4] OpenCV axes, world units

    ldr_paths = [e[4] for e in entries]
    imgs, alphas = read_images(ldr_paths)                        # [n_views, H, W, 3]
    img_paths = ldr_paths
    if use_hdr:
        ldr_hw = imgs.shape[1:3]
        img_paths = hdr_paths_for(root, ldr_paths)
        imgs, _ = read_images(img_paths)
        if imgs.shape[1:3] != ldr_hw:
            raise DatasetError(f"{img_paths[0]}: HDR image size differs from {ldr_paths[0].name}; make them equal")
    hw = imgs.shape[1:3]
    K = np.stack([_intrinsics(meta, fr, hw, f"{jp} frames[{i}]") for jp, i, fr, meta, _ in entries])

    warns: list[str] = []
    have_alpha = [a is not None for a in alphas]
    if all(have_alpha):
        masks, soft = alpha_masks(alphas, ldr_paths, mask_threshold)   # [n_views, H, W]
        if soft:
            warns.append(soft_warning(soft, mask_threshold, "alpha"))
        if not use_hdr:  # PNG alpha is straight: composite over black, the background the model renders
            imgs = imgs * np.stack(alphas)[..., None].astype(imgs.dtype)
    elif not any(have_alpha):
        masks = np.ones((len(entries),) + hw, bool)
        warns.append(f"{ldr_paths[0].parent}: images have no alpha channel, so no masks: every pixel is "
                     f"treated as object; save RGBA images for masks")
    else:
        p = ldr_paths[have_alpha.index(False)]
        raise DatasetError(f"{p}: no alpha channel while other images have one; save it as RGBA")

    S, w = compute_scale_mat(K, c2w_world, masks, source=str(entries[0][0]))
    warns += w
    return make_viewset(images=imgs, masks=masks, K=K, c2w=normalize_c2w(c2w_world, S), scale_mat=S,
                        view_ids=ids_from_names(ldr_paths), image_paths=img_paths, format="nerf",
                        root=root, warnings=warns)
