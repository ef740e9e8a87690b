"""Colour transfer functions and EXR/PNG/Radiance HDR I/O."""

from __future__ import annotations

import numpy as np
import pytest

from invrender.data.image_io import (linear_to_srgb, read_envmap, read_exr, read_exr_channels, read_image_linear,
                                     read_ldr, read_rgbe, srgb_to_linear, srgb_u8_to_linear, write_exr, write_png)
from invrender.errors import DatasetError


def test_srgb_reference_values():
    # IEC 61966-2-1: 0.5 encoded -> 0.21404 linear; linear 0.0031308 is the knee
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.214041, abs=1e-5)
    assert linear_to_srgb(np.array([0.0031308]))[0] == pytest.approx(0.0031308 * 12.92, abs=1e-6)
    x = np.linspace(0, 1, 101)
    assert np.allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-6)
    assert np.array_equal(srgb_u8_to_linear(np.arange(256)), srgb_to_linear(np.arange(256) / 255.0))


def test_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    lin = rng.uniform(0, 1, (5, 7, 3)).astype(np.float32)
    write_png(tmp_path / "a.png", lin)
    back, alpha = read_image_linear(tmp_path / "a.png")
    assert alpha is None and back.shape == (5, 7, 3)
    # 8-bit quantisation in the encoded domain: half a code step
    assert np.abs(linear_to_srgb(back) - linear_to_srgb(lin)).max() <= 0.5 / 255 + 1e-6
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_exr_multichannel_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    chans = {"R": rng.normal(size=(4, 6)), "G": rng.normal(size=(4, 6)), "B": rng.normal(size=(4, 6)),
             "albedo.R": rng.uniform(size=(4, 6)), "depth": rng.uniform(1, 100, (4, 6))}
    write_exr(tmp_path / "m.exr", chans)
    back = read_exr_channels(tmp_path / "m.exr")
    assert set(back) == set(chans)
    for k in chans:
        assert np.array_equal(back[k], chans[k].astype(np.float32))
    rgb = read_exr(tmp_path / "m.exr")
    assert np.array_equal(rgb[..., 1], chans["G"].astype(np.float32))
    # OpenEXR's own reader sees the same named channels
    import OpenEXR

    with OpenEXR.File(str(tmp_path / "m.exr")) as f:
        assert "depth" in f.channels()


def test_truncated_png_is_reported(tmp_path):
    write_png(tmp_path / "t.png", np.full((16, 16, 3), 0.5, np.float32))
    data = (tmp_path / "t.png").read_bytes()
    (tmp_path / "t.png").write_bytes(data[: len(data) // 2])
    from invrender.errors import DatasetError

    with pytest.raises(DatasetError, match="t.png"):
        read_ldr(tmp_path / "t.png")


@pytest.mark.parametrize("planes, greyscale, alpha", [(1, True, False), (2, True, True), (3, False, False),
                                                      (4, False, True)])
def test_16_bit_pngs_keep_their_16_bits(tmp_path, planes, greyscale, alpha):
    """Every 16-bit PNG is read at 16 bits (Pillow cut RGB and RGBA to their high byte:
    100/65535 read as 0), and a truncated one is still a DatasetError naming it."""
    import png

    from invrender.errors import DatasetError

    rng = np.random.default_rng(planes)
    codes = rng.integers(0, 65536, (5, 7, planes)).astype(np.uint16)
    codes[0, 0] = 100  # under one 8-bit step
    with open(tmp_path / "a.png", "wb") as f:
        png.Writer(7, 5, greyscale=greyscale, alpha=alpha, bitdepth=16).write(f, codes.reshape(5, 7 * planes))
    back = read_ldr(tmp_path / "a.png")
    assert back.shape == (5, 7, planes) and back.dtype == np.float32
    np.testing.assert_allclose(back, codes / 65535.0, rtol=0, atol=1e-7)
    rgb, a = read_image_linear(tmp_path / "a.png")  # sRGB-decoded from the 16-bit codes
    np.testing.assert_allclose(linear_to_srgb(rgb), np.broadcast_to(codes[..., : planes - alpha] / 65535.0, rgb.shape),
                               atol=1e-5)
    assert (a is not None) == alpha
    data = (tmp_path / "a.png").read_bytes()
    (tmp_path / "t.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="t.png"):
        read_ldr(tmp_path / "t.png")


def test_a_mask_with_an_opaque_alpha_channel_is_read_from_its_colour(tmp_path):
    """Tools that save masks as RGBA with alpha 255 everywhere keep the mask in the colour: the
    constant alpha is not the mask (it made the whole image object); a varying alpha is."""
    from PIL import Image

    from invrender.data.image_io import read_mask

    mask = np.zeros((8, 8), bool)
    mask[2:4, 3:5] = True
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[..., :3] = mask[..., None] * 255
    rgba[..., 3] = 255
    Image.fromarray(rgba).save(tmp_path / "opaque.png")
    got, soft = read_mask(tmp_path / "opaque.png")
    assert np.array_equal(got, mask) and not soft
    rgba[..., :3] = 255  # white colour, the mask in the alpha
    rgba[..., 3] = mask * 255
    Image.fromarray(rgba).save(tmp_path / "alpha.png")
    assert np.array_equal(read_mask(tmp_path / "alpha.png")[0], mask)
    la = np.stack([mask * 255, np.full((8, 8), 255)], -1).astype(np.uint8)
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    assert np.array_equal(read_mask(tmp_path / "la.png")[0], mask)


def test_written_files_are_readable_as_plain_files_are_and_a_failed_write_keeps_the_old_one(tmp_path):
    """PNG, EXR and JSON go through a temporary file renamed into place (atomic); the file
    keeps the mode ``open`` gives (0o666 less the umask), not mkstemp's owner-only 0o600, so
    a run's envmap.exr, mesh.ply and maps can be shared like its other files."""
    import os

    from invrender.config import atomic_path, write_json

    old = os.umask(0o022)
    try:
        write_png(tmp_path / "a.png", linear=np.full((4, 4, 3), 0.5, np.float32))
        write_exr(tmp_path / "a.exr", {"Y": np.ones((4, 4), np.float32)})
        write_json(tmp_path / "sub" / "a.json", {"x": 1})
        (tmp_path / "plain.txt").write_text("x")
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.rglob("*.*")}
    assert modes == {"a.png": 0o644, "a.exr": 0o644, "a.json": 0o644, "plain.txt": 0o644}, modes
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "a.exr") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError
    assert read_exr(tmp_path / "a.exr", names=("Y",)).shape == (4, 4, 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.png", "plain.txt", "sub"]  # no leftovers


def _rgbe_file(path, pixels, res="-Y {h} +X {w}", header=b"FORMAT=32-bit_rle_rgbe\n"):
    """A flat (uncompressed) RGBE file of the uint8 quadruples *pixels* ``[H, W, 4]``."""
    h, w = pixels.shape[:2]
    path.write_bytes(b"#?RADIANCE\n" + header + b"\n" + res.format(h=h, w=w).encode() + b"\n"
                     + np.asarray(pixels, np.uint8).tobytes())
    return path


def test_radiance_hdr_is_decoded_by_the_format_and_as_mitsuba_reads_it(tmp_path):
    """Hand-made RGBE pixels (flat, and run-length encoded) decode to mantissa x 2^(e - 136),
    divided by the header's EXPOSURE (the format's rule; Mitsuba ignores it); a '+Y' file is
    bottom up; the files Mitsuba writes read back exactly as Mitsuba's own reader gives them,
    within RGBE's precision of what was written."""
    pixels = np.array([[[128, 64, 32, 129], [0, 0, 0, 0], [255, 1, 0, 140]],
                       [[128, 128, 128, 120], [10, 20, 30, 128], [200, 100, 0, 131]]], np.uint8)
    want = np.ldexp(pixels[..., :3].astype(np.float64), pixels[..., 3:4].astype(np.int32) - 136)
    want[pixels[..., 3] == 0] = 0.0
    np.testing.assert_array_equal(read_rgbe(_rgbe_file(tmp_path / "a.hdr", pixels)), want.astype(np.float32))
    assert read_rgbe(tmp_path / "a.hdr")[0, 0].tolist() == [1.0, 0.5, 0.25]
    exposed = _rgbe_file(tmp_path / "b.hdr", pixels, header=b"FORMAT=32-bit_rle_rgbe\nEXPOSURE=2.0\nEXPOSURE=2\n")
    np.testing.assert_allclose(read_envmap(exposed), want / 4.0, rtol=1e-6)
    np.testing.assert_array_equal(read_rgbe(_rgbe_file(tmp_path / "c.hdr", pixels, res="+Y {h} +X {w}")),
                                  want[::-1].astype(np.float32))
    crlf = tmp_path / "d.hdr"  # CR LF line ends, a comment line
    crlf.write_bytes(b"#?RADIANCE\r\n# made by hand\r\nFORMAT=32-bit_rle_rgbe\r\n\r\n-Y 2 +X 3\r\n" + pixels.tobytes())
    np.testing.assert_array_equal(read_rgbe(crlf), want.astype(np.float32))
    # run-length encoded by hand, 8 wide: per byte plane a run (n > 128) and literals
    planes = [bytes([128 + 5, 128, 3, 1, 2, 3]), bytes([8, *range(10, 18)]), bytes([128 + 8, 0]),
              bytes([128 + 4, 129, 128 + 4, 130])]
    (tmp_path / "e.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 1 +X 8\n\x02\x02\x00\x08"
                                     + b"".join(planes))
    rle = np.stack([[128] * 5 + [1, 2, 3], list(range(10, 18)), [0] * 8, [129] * 4 + [130] * 4], -1)
    np.testing.assert_array_equal(read_rgbe(tmp_path / "e.hdr")[0],
                                  np.ldexp(rle[:, :3].astype(np.float64), rle[:, 3:] - 136).astype(np.float32))
    # an EXR is known by its first bytes, whatever its name
    write_exr(tmp_path / "f.exr", want.astype(np.float32))
    (tmp_path / "f.exr").rename(tmp_path / "f.map")
    np.testing.assert_array_equal(read_envmap(tmp_path / "f.map"), want.astype(np.float32))

    from invrender.variant import set_variant

    mi = set_variant()
    rng = np.random.default_rng(3)
    for h, w in ((3, 5), (8, 32)):  # under 8 wide Mitsuba writes flat pixels, else run-length encoded
        x = np.exp(rng.normal(0.0, 2.0, (h, w, 3))).astype(np.float32)
        x[0, : w // 2] = 0.7  # runs
        mi.Bitmap(x).write(str(tmp_path / f"m{w}.hdr"))
        got = read_envmap(tmp_path / f"m{w}.hdr")
        np.testing.assert_array_equal(got, np.array(mi.Bitmap(str(tmp_path / f"m{w}.hdr")), np.float32))
        assert np.all(np.abs(got - x) <= x.max(-1, keepdims=True) / 128.0)
    assert (tmp_path / "m32.hdr").read_bytes().split(b"\n", 4)[4][:2] == b"\x02\x02"  # it was RLE


def test_unreadable_hdr_and_non_hdr_envmaps_name_the_file_and_the_fix(tmp_path):
    """A truncated, XYZE, column-major, zero-exposure or old-RLE Radiance file, and a PNG
    given as an environment, are DatasetErrors naming the file and what is read."""
    pixels = np.full((4, 10, 4), 128, np.uint8)
    good = _rgbe_file(tmp_path / "t.hdr", pixels).read_bytes()
    (tmp_path / "t.hdr").write_bytes(good[:-7])
    cases = {"t.hdr": "truncated at scanline 3",
             "x.hdr": _rgbe_file(tmp_path / "x.hdr", pixels, header=b"FORMAT=32-bit_rle_xyze\n") and "only 32-bit_rle_rgbe",
             "r.hdr": _rgbe_file(tmp_path / "r.hdr", pixels, res="+X {w} -Y {h}") and "'-Y H +X W'",
             "e.hdr": _rgbe_file(tmp_path / "e.hdr", pixels, header=b"EXPOSURE=0\n") and "must be positive",
             "o.hdr": _rgbe_file(tmp_path / "o.hdr", np.array([[[9, 9, 9, 130], [1, 1, 1, 3]]], np.uint8))
             and "old-style run-length"}
    (tmp_path / "s.png").write_bytes(b"")
    cases["s.png"] = "use an OpenEXR (.exr) or Radiance (.hdr)"
    for name, why in cases.items():
        with pytest.raises(DatasetError) as e:
            read_envmap(tmp_path / name)
        assert str(e.value).startswith(str(tmp_path / name)) and why in str(e.value), str(e.value)
