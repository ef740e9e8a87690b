"""Helpers shared by the dataset loaders: file numbering, checked image/mask stacks, camera
checks, and assembling the final :class:`ViewSet`.

Every check raises :class:`DatasetError` naming the file (or key) and saying what to fix.
Loaders only read, and build the ViewSet at the very end, so a failure leaves nothing behind.
"""

from __future__ import annotations

import re
import warnings as _warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import DatasetError
from .image_io import LDR_SUFFIXES, read_image_linear, read_mask
from .viewset import ViewSet

LDR = LDR_SUFFIXES
IMAGE_MODES = ("auto", "ldr", "hdr")
HDR_DIR = "image_hdr"
GT_DIR = "gt"


def view_number(path: str | Path) -> int | None:
    """The view number in a file name: its last run of digits (``0007.png``, ``000007.png``,
    ``7.png``, ``DSC_0007.jpg`` are all view 7); ``None`` when the name has no digits."""
    digits = re.findall(r"\d+", Path(path).stem)
    return int(digits[-1]) if digits else None


def list_files(folder: Path, suffixes: Sequence[str]) -> list[Path]:
    """Files in *folder* with one of *suffixes* (case-insensitive), sorted by name; hidden
    files (e.g. half-written ``.tmp`` files) are skipped."""
    suffixes = tuple(s.lower() for s in suffixes)
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in suffixes)


def number_files(folder: Path, suffixes: Sequence[str]) -> dict[int, Path]:
    """Map view number -> file for the files in *folder* (see :func:`view_number`)."""
    out: dict[int, Path] = {}
    for p in list_files(folder, suffixes):
        n = view_number(p)
        if n is None:
            raise DatasetError(f"{p}: no view number in the file name; name files by view "
                               f"number (e.g. 0007{p.suffix}) or move this file out of {folder}")
        if n in out:
            raise DatasetError(f"{out[n]} and {p} are both view {n}; keep one of them")
        out[n] = p
    return out


def ids_from_names(paths: Sequence[Path]) -> list[int]:
    """View ids from file-name digits when every name has a number and they are unique,
    else the positions 0..n-1."""
    nums = [view_number(p) for p in paths]
    if None in nums or len(set(nums)) != len(nums):
        return list(range(len(paths)))
    return nums  # type: ignore[return-value]


def resolve_images_mode(images: str, hdr_available: bool, root: Path) -> bool:
    """``images`` option -> whether to read HDR (``image_hdr/*.exr``) images."""
    if images not in IMAGE_MODES:
        raise DatasetError(f"images={images!r}: use one of {', '.join(IMAGE_MODES)}")
    if images == "hdr" and not hdr_available:
        raise DatasetError(f"{root / HDR_DIR}: images='hdr' needs linear EXR images in this folder; "
                           f"add them or use images='ldr'")
    return images == "hdr" or (images == "auto" and hdr_available)


def read_images(paths: Sequence[Path]) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """Read linear RGB images of one size -> (``[n, H, W, 3]`` float32, alphas ``[H, W]`` or None)."""
    images = None
    alphas = []
    for i, p in enumerate(paths):
        rgb, a = read_image_linear(p)
        if images is None:
            images = np.empty((len(paths),) + rgb.shape, np.float32)  # [n_views, H, W, 3]
        elif rgb.shape != images.shape[1:]:
            raise DatasetError(f"{p}: image is {rgb.shape[1]}x{rgb.shape[0]} (WxH) but {paths[0].name} is "
                               f"{images.shape[2]}x{images.shape[1]}; all images must have the same size")
        if not np.all(np.isfinite(rgb)):
            raise DatasetError(f"{p}: image has NaN/inf pixels; re-export it")
        images[i] = rgb
        alphas.append(a)
    return images, alphas


def check_mask(mask: np.ndarray, path: Path, hw: tuple[int, int], image: Path | None = None) -> None:
    """Mask ``[H, W]`` must match the image size and have foreground."""
    if mask.shape != hw:
        of = f"its image {image.name}" if image is not None else "the image"
        raise DatasetError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]} (WxH) but {of} is "
                           f"{hw[1]}x{hw[0]}; resize the mask to the image size")
    if not mask.any():
        raise DatasetError(f"{path}: mask is empty (no foreground pixel); fix the mask or remove this view")


def read_masks(paths: Sequence[Path], hw: tuple[int, int], threshold: float,
               images: Sequence[Path] | None = None) -> tuple[np.ndarray, list[Path]]:
    """Read masks -> (bool ``[n, H, W]``, files that were soft)."""
    masks = np.empty((len(paths),) + hw, bool)  # [n_views, H, W]
    soft = []
    for i, p in enumerate(paths):
        m, was_soft = read_mask(p, threshold)
        check_mask(m, p, hw, images[i] if images is not None else None)
        masks[i] = m
        if was_soft:
            soft.append(p)
    return masks, soft


def alpha_masks(alphas: Sequence[np.ndarray], paths: Sequence[Path], threshold: float
                ) -> tuple[np.ndarray, list[Path]]:
    """Masks from alpha channels ``[H, W]`` in [0, 1] -> (bool ``[n, H, W]``, soft files)."""
    masks = np.stack([a >= threshold for a in alphas])  # [n_views, H, W]
    soft = [p for a, p in zip(alphas, paths) if np.any((a > 1.5 / 255) & (a < 253.5 / 255))]
    for m, p in zip(masks, paths):
        check_mask(m, p, m.shape)
    return masks, soft


def soft_warning(soft: Sequence[Path], threshold: float, what: str = "mask") -> str:
    """Warning text for soft masks (values strictly between 0 and 1)."""
    names = ", ".join(p.name for p in soft[:3]) + (f", ... ({len(soft)} files)" if len(soft) > 3 else "")
    return (f"soft {what} values (strictly between 0 and 1) in {names} in {soft[0].parent}; "
            f"thresholded at {threshold}")


def check_finite(M: np.ndarray, what: str) -> None:
    """Raise if a camera matrix has NaN/inf entries; *what* names the file and key."""
    if not np.all(np.isfinite(M)):
        raise DatasetError(f"{what}: camera matrix has NaN/inf entries; fix or remove this view")


def check_rotation(R: np.ndarray, what: str) -> np.ndarray:
    """A camera rotation ``[3, 3]`` -> the nearest proper rotation; raises if singular or
    far from orthonormal (a scale/shear in the pose)."""
    check_finite(R, what)
    s = np.linalg.svd(R, compute_uv=False)
    if s[-1] < 1e-6 * max(s[0], 1e-300):
        raise DatasetError(f"{what}: camera rotation is singular (singular values {s}); fix this pose")
    U, _, Vt = np.linalg.svd(R)
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0 or np.abs(R - Rn).max() > 1e-3:
        raise DatasetError(f"{what}: camera rotation is not a rotation (det {np.linalg.det(R):.4g}, "
                           f"singular values {np.round(s, 6)}); fix this pose")
    return Rn


def hdr_paths_for(root: Path, ldr_paths: Sequence[Path]) -> list[Path]:
    """``image_hdr/<stem>.exr`` for each LDR image (used by the NeRF and LLFF layouts). Two
    images with one stem (``train/r_0.png`` and ``test/r_0.png`` of a NeRF dataset loaded with
    ``split="all"``) would share one HDR file: that is an error."""
    out, seen = [], {}
    for p in ldr_paths:
        q = root / HDR_DIR / (p.stem + ".exr")
        if q in seen:
            raise DatasetError(f"{q}: the HDR image of both {seen[q]} and {p}, which share the name {p.stem!r}; "
                               f"load one split at a time, or use images='ldr'")
        seen[q] = p
        if not q.is_file():
            raise DatasetError(f"{q}: missing HDR image for {p.name}; add it or use images='ldr'")
        out.append(q)
    return out


def gt_dir(root: Path) -> Path | None:
    """``root/gt`` when it is a directory."""
    d = root / GT_DIR
    return d if d.is_dir() else None


def make_viewset(*, images: np.ndarray, masks: np.ndarray, K: np.ndarray, c2w: np.ndarray,
                 scale_mat: np.ndarray, view_ids: Sequence[int], image_paths: Sequence[Path],
                 format: str, root: Path, warnings: Sequence[str], factor: int | None = None) -> ViewSet:
    """Build the ViewSet and emit its warnings through :func:`warnings.warn`."""
    for w in warnings:
        _warnings.warn(w, stacklevel=3)
    return ViewSet(images=images, masks=masks, K=np.asarray(K, np.float64), c2w=np.asarray(c2w, np.float64),
                   scale_mat=np.asarray(scale_mat, np.float64), view_ids=[int(v) for v in view_ids],
                   image_paths=list(image_paths), format=format, root=root, gt_dir=gt_dir(root),
                   warnings=list(warnings), factor=factor)

