"""Colour transfer functions and EXR/PNG I/O."""

from __future__ import annotations

import numpy as np
import pytest

from invrender.data.image_io import (linear_to_srgb, read_exr, read_exr_channels, read_image_linear, read_ldr,
                                     srgb_to_linear, srgb_u8_to_linear, write_exr, write_png)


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
