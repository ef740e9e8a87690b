"""Each synthetic effect changes the photos, and its gt/effect map is non-zero where the
effect acts (and matches its closed form for the camera effects)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.ndimage import binary_dilation, binary_erosion

from invrender.data.image_io import read_exr, read_mask
from invrender.synthetic.effects import EFFECTS, parse_effects, tone_curve, vignetting_map

N = 4


def _load(d):
    imgs = np.stack([read_exr(d / "image_hdr" / f"{i:04d}.exr") for i in range(N)])
    fx = np.stack([read_exr(d / "gt" / "effect" / f"{i:04d}.exr") for i in range(N)])
    masks = np.stack([read_mask(d / "mask" / f"{i:04d}.png")[0] for i in range(N)])
    meta = json.loads((d / "gt" / "scene.json").read_text())
    return imgs, fx, masks, meta


def _band(masks, width=1):
    out = []
    for m in masks:
        out.append(binary_dilation(m, iterations=width) & ~binary_erosion(m, iterations=width))
    return np.stack(out)


def test_clean_capture_has_zero_effect(effect_capture):
    _, fx, _, _ = _load(effect_capture("knot", None))
    assert np.all(fx == 0.0)


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_effect_changes_images_where_expected(name, effect_capture):
    scene = "bowl" if name in ("interreflection", "defocus") else "knot"
    clean, _, masks, _ = _load(effect_capture(scene, None))
    imgs, fx, masks_fx, meta = _load(effect_capture(scene, name))
    assert name in meta["effects"]
    # a medium's photos take more samples, so their noise stays the camera's
    assert meta["photo_spp"] == meta["spp"] * (4 if name == "subsurface" else 1)
    diff = np.abs(imgs - clean).mean()
    if name == "pose_error":  # same photos, other cameras written (checked below)
        assert diff == 0.0
    else:
        assert diff > 1e-3, f"{name} did not change the photos (mean |diff| {diff:.2e})"
    e = np.abs(fx).mean(-1)  # [N, H, W]
    assert e.max() > 1e-3, f"{name}: gt/effect is zero"
    inside, outside = e[masks], e[~binary_dilation(masks.reshape(-1, *masks.shape[2:]), iterations=2).reshape(masks.shape)]
    band = _band(masks, 1)
    interior = np.stack([binary_erosion(m, iterations=2) for m in masks])

    if name == "exposure":
        gains = np.array(meta["effect_params"]["exposure"]["gain"])
        for v in range(N):
            m = masks[v] & (clean[v].mean(-1) > 0.02)
            ratio = imgs[v][m].sum() / clean[v][m].sum()
            assert ratio == pytest.approx(gains[v], rel=1e-4)
            assert np.allclose(fx[v], clean[v] * (gains[v] - 1), atol=1e-5)
    elif name == "white_balance":
        gains = np.array(meta["effect_params"]["white_balance"]["rgb_gain"])
        for v in range(N):
            m = masks[v]
            assert np.allclose(imgs[v][m], clean[v][m] * gains[v], rtol=1e-4, atol=1e-6)
    elif name == "tone_curve":
        s = meta["effect_params"]["tone_curve"]["s"]
        assert np.allclose(imgs, tone_curve(clean, s), atol=1e-6)
        assert np.allclose(fx, tone_curve(clean, s) - clean, atol=1e-6)
    elif name == "vignetting":
        vmap = vignetting_map(32, 32, meta["effect_params"]["vignetting"]["k"])
        assert vmap[0, 0] < 0.6 and vmap[16, 16] > 0.99
        assert np.allclose(imgs, clean * vmap[None, :, :, None], atol=1e-6)
        # the loss of light grows with the distance from the centre
        rel = np.where(clean > 1e-3, -fx / np.maximum(clean, 1e-3), 0).mean(-1)
        assert rel[:, 0:8, :][masks[:, 0:8, :]].mean() > rel[:, 12:20, 12:20][masks[:, 12:20, 12:20]].mean() if masks[:, 0:8].any() else True
    elif name == "noise":
        # zero-mean, and its variance grows with the signal (shot noise)
        assert abs(fx[masks].mean()) < 0.01
        bright = clean > np.median(clean[masks])
        dark = (clean < np.median(clean[masks])) & masks[..., None]
        assert fx[bright & masks[..., None]].var() > fx[dark].var()
        assert outside.max() < 0.05  # read noise only off the object
    elif name == "pose_error":
        true = np.array(meta["c2w_true"])
        written = np.array(meta["c2w_written"])
        assert not np.allclose(true, written)
        cams = np.load(effect_capture(scene, name) / "cameras.npz")
        from invrender.data.viewset import compose_projection

        K = np.array(meta["intrinsics"])
        assert np.allclose(cams["world_mat_0"], compose_projection(K, written[0]))
        # the gap concentrates on the silhouette, and reaches outside the photo's mask
        # (the written camera sees the object where the photo has background)
        assert e[band].mean() > 1.3 * e[interior].mean()
        ring = np.stack([binary_dilation(m, iterations=2) & ~m for m in masks])
        assert e[ring].mean() > 1e-3
    elif name == "defocus":
        # a thin lens spreads light across the silhouette: the only scene effect that puts
        # light just outside the mask (pose error moves the mask instead)
        ring = np.stack([binary_dilation(m, iterations=2) & ~m for m in masks])
        assert e[ring].mean() > 1e-3 and e[band].mean() > 0.3 * e[interior].mean()
    elif name in ("interreflection", "near_light"):
        # adds light on the object, nothing off it
        assert fx[masks].mean() > 0.002
        assert outside.max() < 1e-3
    elif name in ("subsurface", "anisotropy"):
        assert inside.mean() > 5 * max(outside.mean(), 1e-6)
    if name in ("interreflection", "near_light", "anisotropy"):
        ring = np.stack([binary_dilation(m, iterations=2) & ~binary_dilation(m) for m in masks])
        assert e[ring].max() < 1e-3
    if name not in ("noise", "vignetting", "exposure", "white_balance", "tone_curve", "defocus", "pose_error"):
        assert inside.mean() > 0


def test_interreflection_concentrates_in_the_concavity(effect_capture):
    """In the bowl, extra bounces brighten the inside (the ball and the inner wall) the most."""
    d = effect_capture("bowl", "interreflection")
    _, fx, masks, meta = _load(d)
    e = fx.mean(-1)
    # view 3 looks down into the bowl (highest elevation of 4)
    top = e[3][masks[3]]
    assert np.percentile(top, 90) > 3 * np.percentile(top, 50) or top.mean() > 0.01


def test_parse_effects():
    assert parse_effects(["exposure", "noise=0.5"]) == {"exposure": EFFECTS["exposure"].default_strength, "noise": 0.5}
    from invrender.errors import SceneSpecError

    with pytest.raises(SceneSpecError, match="unknown effect 'blur'"):
        parse_effects(["blur"])
    with pytest.raises(SceneSpecError, match="strength must be a number"):
        parse_effects(["noise=lots"])
    with pytest.raises(SceneSpecError, match="must be > 0"):
        parse_effects(["noise=-1"])
    # given twice, an empty value, a strength of the wrong type: errors, not a silent choice
    with pytest.raises(SceneSpecError, match="noise given twice"):
        parse_effects(["noise=0.5", "noise=2"])
    with pytest.raises(SceneSpecError, match="give a strength after '='"):
        parse_effects(["noise="])
    for bad in ("lots", True, None):
        with pytest.raises(SceneSpecError, match="strength must be a number"):
            parse_effects({"noise": bad})
    assert parse_effects({"noise": "0.5"}) == {"noise": 0.5}
    # the meanings printed by `invrender effects` and written into gt/scene.json say what the code does
    assert "min(1, s)" in EFFECTS["anisotropy"].meaning and "round(s)" in EFFECTS["interreflection"].meaning
    assert "object.scale" in EFFECTS["subsurface"].meaning


def test_scene_files_with_values_no_capture_can_take_are_errors_naming_the_key():
    """They were NaN cameras, cameras inside the object, inward normals, a raw OverflowError or
    Mitsuba's error after the scene was built; each is now a one-line SceneSpecError."""
    from invrender.errors import SceneSpecError
    from invrender.synthetic.spec import scene_spec_from_dict

    assert scene_spec_from_dict({}).camera.fov_deg == 40.0  # the defaults pass
    for table, key, value, message in (
            ("camera", "views", float("inf"), "finite"), ("camera", "fov_deg", float("nan"), "finite"),
            ("camera", "fov_deg", 200.0, "in \\(0, 180\\)"), ("camera", "distance_factor", 0.3, "sin\\(fov_deg / 2\\)"),
            ("camera", "elevation_min_deg", 90.0, "elevation_max_deg"), ("object", "scale", -1.0, "> 0"),
            ("light", "intensity", -2.0, ">= 0"), ("render", "aov_spp", 0, ">= 1"), ("render", "seed", 50000, "32 bits"),
            ("material", "albedo_a", [0.5, 0.5], "three linear RGB")):
        with pytest.raises(SceneSpecError, match=f"\\[{table}\\]\\.?{key}.*{message}"):
            scene_spec_from_dict({table: {key: value}}, where="s.toml")


def test_near_light_adds_no_render_noise(tmp_path):
    """The near light is rendered apart from the environment, so its photos are as noisy as a
    clean capture's; in one scene with both emitters they were 1.35x as noisy (0.042 vs 0.031
    at 128², scripts/measure_capture_noise.py)."""
    from invrender import synth

    from conftest import TINY, tiny_spec

    def sigma(effects):
        a, b = tmp_path / "a", tmp_path / "b"
        for out, s in ((a, 1), (b, 2)):
            synth(tiny_spec("knot", views=2), out, effects=effects, seed=3, sampler_seed=s, quiet=True,
                  overwrite=True, **TINY)
        A = np.stack([read_exr(a / "image_hdr" / f"{i:04d}.exr")[..., :3] for i in range(2)])
        B = np.stack([read_exr(b / "image_hdr" / f"{i:04d}.exr")[..., :3] for i in range(2)])
        m = np.stack([read_mask(a / "mask" / f"{i:04d}.png")[0] for i in range(2)])
        far = ~np.stack([binary_dilation(mi, iterations=2) for mi in m])
        assert np.abs(A - B)[far].max() == 0.0  # same cameras, hidden emitters: background identical
        return float(np.sqrt(((A - B)[m] ** 2).mean() / 2))

    clean, near = sigma(None), sigma(["near_light"])
    assert clean > 0.0
    assert near < 1.15 * clean, (near, clean)
