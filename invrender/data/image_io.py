"""Image I/O and colour: 8-bit sRGB PNG/JPEG, linear float EXR (OpenEXR, named channels).

Inside the package every image is linear radiance, float32, ``[H, W, C]``. sRGB exists only
here, at the file boundary, and goes through colour-science's sRGB transfer functions.
Writers go to a temporary file beside the target and rename it when complete, so a crash
never leaves a half-written image behind.
"""

from __future__ import annotations

import os
import warnings
from functools import lru_cache
from pathlib import Path
from typing import Mapping

import numpy as np

from ..config import atomic_path
from ..errors import DatasetError

LDR_SUFFIXES = (".png", ".jpg", ".jpeg")


def _colour():
    """colour-science, imported without its warning about the optional matplotlib."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1 EOTF via colour-science)."""
    colour = _colour()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(colour.cctf_decoding(np.asarray(x, np.float64), function="sRGB"), np.float32)


@lru_cache(maxsize=1)
def _srgb_lut_u8() -> np.ndarray:
    """Linear value of each 8-bit sRGB code, ``[256]`` (colour-science's EOTF)."""
    return srgb_to_linear(np.arange(256) / 255.0)


def srgb_u8_to_linear(codes: np.ndarray) -> np.ndarray:
    """8-bit sRGB codes (integers 0..255, any dtype) -> linear float32, by table lookup."""
    return _srgb_lut_u8()[np.asarray(codes, np.int64)]


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear values -> sRGB-encoded values, clipped to [0, 1] (colour-science)."""
    colour = _colour()

    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(colour.cctf_encoding(x, function="sRGB"), np.float32)


def quantize_u8(x_encoded: np.ndarray) -> np.ndarray:
    """Encoded values in [0, 1] -> uint8 with rounding."""
    return np.clip(np.rint(np.asarray(x_encoded) * 255.0), 0, 255).astype(np.uint8)


def read_ldr(path: str | os.PathLike) -> np.ndarray:
    """Read an 8/16-bit PNG or JPEG as encoded float in [0, 1], ``[H, W, C]`` (C = 1, 3 or 4).

    Truncated or unreadable files raise :class:`DatasetError` naming the file.
    """
    from PIL import Image, ImageFile

    ImageFile.LOAD_TRUNCATED_IMAGES = False
    path = Path(path)
    if _png_bit_depth(path) == 16:
        return _read_png16(path)
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode in ("I;16", "I;16B", "I"):
                arr = np.asarray(im, np.float32) / 65535.0
            else:
                if mode not in ("L", "LA", "RGB", "RGBA"):
                    im = im.convert("RGBA" if "A" in mode or "transparency" in im.info else "RGB")
                arr = np.asarray(im, np.float32) / 255.0
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise DatasetError(f"{path}: unreadable or truncated image ({e})") from None
    if arr.ndim == 2:
        arr = arr[..., None]
    return arr


def _png_bit_depth(path: Path) -> int | None:
    """The bit depth in a PNG's header (IHDR), None for other files and unreadable ones."""
    try:
        with open(path, "rb") as f:
            head = f.read(25)
    except OSError:
        return None
    if len(head) < 25 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return head[24]


def _read_png16(path: Path) -> np.ndarray:
    """A 16-bit PNG (grey, grey + alpha, RGB, RGBA) as float in [0, 1], ``[H, W, C]``, by pypng:
    Pillow keeps 16 bits for greyscale only and cuts 16-bit colour to its high byte."""
    import png

    try:
        width, height, rows, info = png.Reader(filename=str(path)).asDirect()
        arr = np.vstack([np.asarray(r, np.uint16) for r in rows])
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except (png.Error, OSError, ValueError) as e:
        raise DatasetError(f"{path}: unreadable or truncated image ({e})") from None
    return arr.reshape(height, width, info["planes"]).astype(np.float32) / float(2 ** info["bitdepth"] - 1)


def write_png(path: str | os.PathLike, linear: np.ndarray | None = None, *, encoded: np.ndarray | None = None) -> None:
    """Write an 8-bit PNG from linear values (sRGB-encoded here) or from already encoded values."""
    from PIL import Image

    if (linear is None) == (encoded is None):
        raise ValueError("write_png needs exactly one of linear= or encoded=")
    enc = linear_to_srgb(linear) if linear is not None else np.asarray(encoded)
    u8 = quantize_u8(enc)
    if u8.ndim == 3 and u8.shape[2] == 1:
        u8 = u8[..., 0]
    with atomic_path(path) as tmp:
        Image.fromarray(u8).save(tmp, format="PNG")


def write_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """Write a boolean mask ``[H, W]`` as an 8-bit PNG (0 / 255)."""
    write_png(path, encoded=np.asarray(mask, np.float32))


def read_mask(path: str | os.PathLike, threshold: float = 0.5) -> tuple[np.ndarray, bool]:
    """Read a mask PNG -> (bool ``[H, W]``, was_soft). Colour masks use their mean; an alpha
    channel, if present and not the same everywhere, is the mask (a mask saved as RGBA with
    alpha 255 throughout holds the mask in its colour)."""
    arr = read_ldr(path)
    if arr.shape[2] in (2, 4) and np.ptp(arr[..., -1]) > 0:
        m = arr[..., -1]
    else:
        m = arr[..., : (1 if arr.shape[2] in (1, 2) else 3)].mean(axis=2)
    soft = bool(np.any((m > 1.5 / 255.0) & (m < 253.5 / 255.0)))
    return m >= threshold, soft


def write_exr(path: str | os.PathLike, channels: Mapping[str, np.ndarray] | np.ndarray, half: bool = False) -> None:
    """Write a scanline EXR with named channels (ZIP compression).

    *channels* maps channel name -> ``[H, W]`` array, or is one array ``[H, W, C]`` with
    C in (1, 3, 4) written as Y / R,G,B / R,G,B,A.
    """
    import OpenEXR

    if isinstance(channels, np.ndarray):
        arr = channels if channels.ndim == 3 else channels[..., None]
        names = {1: ["Y"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}.get(arr.shape[2])
        if names is None:
            raise ValueError(f"cannot name {arr.shape[2]} channels; pass a dict of named channels")
        channels = {n: arr[..., i] for i, n in enumerate(names)}
    dtype = np.float16 if half else np.float32
    data = {name: np.ascontiguousarray(np.asarray(c, dtype)) for name, c in channels.items()}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, data) as f:
            f.write(str(tmp))


def read_exr_channels(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read every channel of an EXR as float32 ``[H, W]`` arrays keyed by name."""
    import OpenEXR

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: file not found")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            chans = f.channels()
            return {name: np.asarray(c.pixels, np.float32) for name, c in chans.items()}
    except DatasetError:
        raise
    except Exception as e:  # OpenEXR raises plain RuntimeError/OSError
        raise DatasetError(f"{path}: unreadable EXR ({e})") from None


def read_exr(path: str | os.PathLike, names: tuple[str, ...] = ("R", "G", "B")) -> np.ndarray:
    """Read the named channels of an EXR as ``[H, W, len(names)]`` float32 (matched by name)."""
    chans = read_exr_channels(path)
    missing = [n for n in names if n not in chans]
    if missing:
        if names == ("R", "G", "B") and "Y" in chans:
            return np.repeat(chans["Y"][..., None], 3, axis=2)
        raise DatasetError(f"{path}: missing EXR channel(s) {missing}; present: {sorted(chans)}")
    return np.stack([chans[n] for n in names], axis=-1)


def read_image_linear(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read an image as linear RGB float32 ``[H, W, 3]`` plus its alpha ``[H, W]`` (or None).

    PNG/JPEG are decoded from sRGB; EXR is already linear.
    """
    path = Path(path)
    if path.suffix.lower() == ".exr":
        chans = read_exr_channels(path)
        rgb = read_exr(path)
        return rgb, chans.get("A")
    arr = read_ldr(path)
    alpha = None
    if arr.shape[2] in (2, 4):
        alpha = arr[..., -1]
        arr = arr[..., :-1]
    if arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    codes = np.rint(arr * 255.0)
    if np.array_equal(codes / 255.0, arr.astype(np.float64)):  # 8-bit data: exact table lookup
        return srgb_u8_to_linear(codes), alpha
    return srgb_to_linear(arr), alpha
