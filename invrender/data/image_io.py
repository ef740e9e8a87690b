"""Image I/O and colour: 8-bit sRGB PNG/JPEG, linear float EXR (OpenEXR, named channels),
Radiance RGBE (``.hdr``) environment maps.

Inside the package every image is linear radiance, float32, ``[H, W, C]``. sRGB exists only
here, at the file boundary, and goes through colour-science's sRGB transfer functions.
Writers go to a temporary file beside the target and rename it when complete, so a crash
never leaves a half-written image behind.
"""

from __future__ import annotations

import os
import re
import warnings
from functools import lru_cache
from pathlib import Path
from typing import Mapping

import numpy as np

from ..config import atomic_path
from ..errors import DatasetError

LDR_SUFFIXES = (".png", ".jpg", ".jpeg")
EXR_MAGIC = b"\x76\x2f\x31\x01"
RGBE_MAGIC = b"#?"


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


def read_envmap(path: str | os.PathLike) -> np.ndarray:
    """A linear HDR image (an environment map) as RGB float32 ``[H, W, 3]``: OpenEXR through
    :func:`read_exr`, Radiance RGBE (``.hdr``, ``.pic``) through :func:`read_rgbe`, told apart
    by their first bytes (else by the suffix). Anything else is a :class:`DatasetError` that
    names the formats read."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except OSError as e:
        raise DatasetError(f"{path}: unreadable ({e})") from None
    suffix = path.suffix.lower()
    if head == EXR_MAGIC or (suffix == ".exr" and not head.startswith(RGBE_MAGIC)):
        return read_exr(path)
    if head.startswith(RGBE_MAGIC) or suffix in (".hdr", ".pic"):
        return read_rgbe(path)
    raise DatasetError(f"{path}: not an HDR image this reads ({suffix or 'no suffix'}); use an OpenEXR (.exr) "
                       f"or Radiance (.hdr) file of linear radiance (8-bit PNG/JPEG hold no light above 1)")


_RGBE_MAX_HEADER = 64 * 1024


def read_rgbe(path: str | os.PathLike) -> np.ndarray:
    """A Radiance RGBE picture (``.hdr``) as linear RGB float32 ``[H, W, 3]``.

    Greg Ward's format: a text header (``#?RADIANCE``, ``FORMAT=32-bit_rle_rgbe``, optional
    ``EXPOSURE=`` / ``COLORCORR=`` lines, which the stored values were multiplied by and are
    divided out here, as the format's specification says; Mitsuba and stb_image ignore them,
    and most maps have none or 1), a blank line, the resolution (``-Y H +X W``: top row first; ``+Y``
    is read bottom up and flipped), then per scanline either flat 4-byte pixels or the
    adaptive run-length encoding (a ``2 2 hi lo`` marker, then each of the 4 byte planes
    as runs). A channel is mantissa x 2^(exponent - 136), as Bruce Walter's ``rgbe.c``,
    stb_image and Mitsuba decode it (Radiance's ``colr_color`` adds half a step, which lights
    a black channel beside a bright one), and 0 where the exponent is 0. XYZE files and the old-style
    run-length encoding, which no current writer produces, are refused with a message."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except OSError as e:
        raise DatasetError(f"{path}: unreadable ({e})") from None

    def bad(why: str) -> DatasetError:
        return DatasetError(f"{path}: not a readable Radiance .hdr ({why}); re-save it as OpenEXR or RGBE")

    if not data.startswith(RGBE_MAGIC):
        raise bad("no '#?RADIANCE' signature")
    blank = re.search(rb"\r?\n\r?\n", data[:_RGBE_MAX_HEADER])  # some writers end lines with CR LF
    if blank is None:
        raise bad("no blank line ends the header")
    header = data[:blank.start()].decode("latin-1").splitlines()
    line_end = data.find(b"\n", blank.end())
    if line_end < 0:
        raise bad("no resolution line")
    scale = np.ones(3)
    for line in header[1:]:
        key, _, value = line.strip().partition("=")
        try:
            if key == "FORMAT" and value.strip() != "32-bit_rle_rgbe":
                raise bad(f"FORMAT={value.strip()}; only 32-bit_rle_rgbe (RGB) is read")
            if key == "EXPOSURE":
                scale *= float(value)
            elif key == "COLORCORR":
                scale *= np.array([float(v) for v in value.split()[:3]])
        except ValueError:
            raise bad(f"header line {line.strip()!r}") from None
    if not np.all(np.isfinite(scale) & (scale > 0)):
        raise bad(f"its EXPOSURE / COLORCORR multiply the pixels by {scale.tolist()}; they must be positive")
    res = data[blank.end():line_end].decode("latin-1").split()
    if len(res) != 4 or res[0] not in ("-Y", "+Y") or res[2] != "+X":
        raise bad(f"resolution line {' '.join(res)!r}; '-Y H +X W' or '+Y H +X W' is read")
    try:
        height, width = int(res[1]), int(res[3])
    except ValueError:
        raise bad(f"resolution line {' '.join(res)!r}") from None
    if height < 1 or width < 1 or height * width > (1 << 28):
        raise bad(f"size {width} x {height}")
    buf = np.frombuffer(data, np.uint8, offset=line_end + 1)
    pix = np.empty((height, width, 4), np.uint8)
    at = 0
    for y in range(height):
        head = buf[at:at + 4]
        if len(head) < 4:
            raise bad(f"truncated at scanline {y} of {height}")
        if 8 <= width < 32768 and head[0] == 2 and head[1] == 2 and not head[2] & 0x80:
            if (int(head[2]) << 8 | int(head[3])) != width:
                raise bad(f"scanline {y} is {int(head[2]) << 8 | int(head[3])} wide, not {width}")
            at += 4
            for c in range(4):
                x = 0
                while x < width:
                    if at >= len(buf):
                        raise bad(f"truncated at scanline {y} of {height}")
                    n = int(buf[at])
                    if n > 128:  # a run of n - 128 copies of the next byte
                        n -= 128
                        if x + n > width or at + 1 >= len(buf):
                            raise bad(f"a run overflows scanline {y}")
                        pix[y, x:x + n, c] = buf[at + 1]
                        at += 2
                    else:  # n literal bytes
                        if n == 0 or x + n > width or at + 1 + n > len(buf):
                            raise bad(f"a literal run overflows scanline {y}")
                        pix[y, x:x + n, c] = buf[at + 1:at + 1 + n]
                        at += 1 + n
                    x += n
        else:  # flat pixels
            row = buf[at:at + 4 * width]
            if len(row) < 4 * width:
                raise bad(f"truncated at scanline {y} of {height}")
            row = row.reshape(width, 4)
            if np.any((row[:, 0] == 1) & (row[:, 1] == 1) & (row[:, 2] == 1)):
                raise bad("old-style run-length encoding")
            pix[y] = row
            at += 4 * width
    e = pix[..., 3:4].astype(np.int32)
    rgb = np.where(e > 0, np.ldexp(pix[..., :3].astype(np.float64), e - 136), 0.0) / scale
    if res[0] == "+Y":
        rgb = rgb[::-1]
    return np.ascontiguousarray(rgb, np.float32)
