"""Datasets on disk -> :class:`ViewSet` (normalised, OpenCV cameras, linear images, bool masks).

Supported layouts (auto-detected by :func:`detect_format`): ``idr`` (IDR/DTU), ``nerf``
(NeRF-synthetic / Blender) and ``llff``. This package imports only numpy, scipy and image
libraries, never mitsuba or drjit.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import DatasetError
from .inspect import format_summary, summarize
from .viewset import ViewSet

__all__ = ["ViewSet", "load_dataset", "detect_format", "summarize", "format_summary", "FORMATS"]

FORMATS = ("idr", "nerf", "llff")
LAYOUTS = (
    "idr (IDR/DTU): cameras.npz (world_mat_<n>, scale_mat_<n>), image/NNNN.png, mask/NNNN.png; "
    "nerf (NeRF-synthetic): transforms_train.json (+ _val, _test) and the RGBA images it names; "
    "llff: poses_bounds.npy, images/ or images_<f>/, optional masks_<f>/"
)
_MARKERS = ("cameras.npz", "poses_bounds.npy", "transforms.json") + tuple(
    f"transforms_{s}.json" for s in ("train", "val", "test"))


def _root(path: str | Path) -> Path:
    p = Path(path)
    if p.is_file() and p.name in _MARKERS:
        return p.parent
    if not p.is_dir():
        raise DatasetError(f"{p}: no such dataset directory; give the folder that holds the dataset")
    return p


def detect_format(path: str | Path) -> str:
    """The layout of the dataset at *path*: ``"idr"``, ``"nerf"`` or ``"llff"``.

    Raises :class:`DatasetError` listing the supported layouts when none matches.
    """
    root = _root(path)
    if any((root / f"transforms_{s}.json").is_file() for s in ("train", "val", "test")) \
            or (root / "transforms.json").is_file():
        return "nerf"
    if (root / "poses_bounds.npy").is_file():
        return "llff"
    if (root / "cameras.npz").is_file() or (root / "image").is_dir() or (root / "image_hdr").is_dir():
        return "idr"
    raise DatasetError(f"{root}: unknown dataset layout (none of cameras.npz, transforms_train.json, "
                       f"poses_bounds.npy, image/ found). Supported: {LAYOUTS}")


def load_dataset(path: str | Path, images: str = "auto", mask_threshold: float = 0.5, *,
                 format: str | None = None, split: str = "train", factor: int | None = None) -> ViewSet:
    """Load a dataset directory as a validated, normalised :class:`ViewSet`.

    *images*: ``"auto"`` (linear ``image_hdr/*.exr`` when that folder exists, else the 8-bit
    photos), ``"ldr"`` or ``"hdr"``. *mask_threshold*: masks (or alpha) >= it are object; soft
    masks are thresholded with a warning. *format*: force a layout instead of detecting it.
    *split*: NeRF split (``train``, ``val``, ``test``, ``all``). *factor*: LLFF downsample
    factor (``None``: the smallest one with images and masks, else the smallest with images).
    Every problem raises :class:`DatasetError` naming the file.
    """
    root = _root(path)
    fmt = format or detect_format(root)
    if fmt == "idr":
        from .idr import load_idr
        return load_idr(root, images, mask_threshold)
    if fmt == "nerf":
        from .nerf import load_nerf
        return load_nerf(root, images, mask_threshold, split=split)
    if fmt == "llff":
        from .llff import load_llff
        return load_llff(root, images, mask_threshold, factor=factor)
    raise DatasetError(f"format={fmt!r}: use one of {', '.join(FORMATS)}")
