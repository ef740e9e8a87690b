"""Sim-to-real diagnosis: the noise estimator, each image-space extension recovering an
effect injected into a model's own render, ``none`` on a clean capture, and the command on
a fitted run."""

from __future__ import annotations

import json

import numpy as np
import pytest


def FAKE_K(size: int) -> np.ndarray:
    """The fake views' pinhole intrinsics: a 37 degree field of view, centred."""
    return np.array([[1.5 * size, 0.0, (size - 1) / 2], [0.0, 1.5 * size, (size - 1) / 2], [0.0, 0.0, 1.0]])


def fake_buffers(n_views: int = 6, size: int = 48, seed: int = 0, offsets=None):
    """A lit sphere-like disc in front of a background: model buffers with exact G-buffers.
    *offsets*: ``[n_views, 2]`` pixels by which each view sees the disc off the image centre
    (default: centred in every view; the hit points are the disc's own coordinates)."""
    from invrender.diagnose.buffers import ModelBuffers

    rng = np.random.default_rng(seed)
    yy0, xx0 = np.mgrid[0:size, 0:size] + 0.5
    offsets = np.zeros((n_views, 2)) if offsets is None else np.asarray(offsets, float)
    cov, normal, shading, p_norm = [], [], [], []
    c = size / 2
    for v in range(n_views):
        xx, yy = xx0 - offsets[v, 0], yy0 - offsets[v, 1]
        r = np.hypot(xx - c, yy - c) / (0.36 * size)
        cov.append(np.clip((1.0 - r) * 0.36 * size + 0.5, 0, 1))
        nz = np.sqrt(np.clip(1 - r**2, 0, 1))
        normal.append(np.stack([(xx - c) / (0.36 * size), (yy - c) / (0.36 * size), -nz], -1) * (r < 1)[..., None])
        ang = 2 * np.pi * v / n_views
        light = np.array([np.cos(ang), -0.6, -np.sin(ang) - 0.5])
        light /= np.linalg.norm(light)
        diff = np.clip(-(normal[v] @ -light), 0, None) * 0.6 + 0.15
        stripes = 0.5 + 0.4 * np.sin((xx + 3 * v) / 3.0)
        albedo = np.stack([0.3 + 0.5 * stripes, 0.4 * np.ones_like(stripes), 0.7 - 0.4 * stripes], -1)
        shading.append(albedo * diff[..., None])
        p_norm.append(np.stack([(xx - c) / size, (yy - c) / size, np.zeros_like(xx)], -1))
    cov = np.stack(cov).astype(np.float32)
    hit = cov > 0.5
    normal = np.stack(normal).astype(np.float32)
    radiance = (np.stack(shading) * hit[..., None]).astype(np.float32)
    bg = (0.2 + 0.1 * np.sin(xx0 / 5.0)[..., None] * np.array([1.0, 0.8, 0.6]))
    background = np.broadcast_to(bg, (n_views, size, size, 3)).astype(np.float32).copy()
    view_dir = np.broadcast_to(np.array([0, 0, 1.0], np.float32), (n_views, size, size, 3)).copy()
    zeros = np.zeros((n_views, size, size), np.float32)
    buf = ModelBuffers(
        photo=np.zeros_like(radiance), mask=cov >= 0.5, radiance=radiance, radiance_unshadowed=radiance,
        diffuse=radiance, specular=np.zeros_like(radiance), coverage=cov, hit=hit,
        p_norm=np.stack(p_norm).astype(np.float32),
        normal=normal, view_dir=view_dir, depth=zeros + 2.0, albedo=np.full_like(radiance, 0.5), roughness=zeros + 0.5,
        metallic=zeros, ambient_occlusion=zeros + 1.0, background=background, view_ids=list(range(n_views)),
        train=[1, 2, 3, 5], held=[0, 4], K=np.tile(FAKE_K(size), (n_views, 1, 1)), c2w=np.tile(np.eye(4), (n_views, 1, 1)),
        hdr=True)
    photo = buf.composite()
    photo = photo + rng.normal(size=photo.shape).astype(np.float32) * 0.005 * np.sqrt(photo)
    import dataclasses

    return dataclasses.replace(buf, photo=np.maximum(photo, 0)), rng


RIG_OFFSETS = [(6, 0), (-6, 4), (0, -6), (5, 5), (-5, -4), (4, -6)]
"""Pixels by which each of the 6 fake views sees the disc off the image centre."""

IMAGE_EFFECTS = ("exposure", "white_balance", "tone_curve", "vignetting", "noise", "pose_error", "defocus", "subsurface")


def inject(buf, rng, effect: str):
    """The photos with *effect* applied to the model's own image (and 0.5 % noise)."""
    from scipy import ndimage

    from invrender.synthetic.effects import tone_curve, vignetting_map

    clean = buf.composite()
    obj = buf.coverage[..., None] * buf.radiance
    v_ = buf.n_views
    if effect == "exposure":
        img = clean * (2.0 ** rng.uniform(-0.5, 0.5, v_))[:, None, None, None]
    elif effect == "white_balance":
        img = clean * np.exp(rng.uniform(-0.25, 0.25, (v_, 1, 1, 3)))
    elif effect == "tone_curve":
        img = tone_curve(clean, 1.5)
    elif effect == "vignetting":
        img = clean * vignetting_map(*clean.shape[1:3], 1.5)[None, ..., None]
    elif effect == "noise":
        img = clean + rng.normal(size=clean.shape) * np.sqrt(0.006 * clean)
    elif effect == "pose_error":  # the camera is off: the photo and its mask move together
        moved = np.stack([ndimage.shift(buf.coverage[v], (1.2, -0.9), order=1, mode="nearest") for v in range(v_)])
        img = np.stack([ndimage.shift(obj[v], (1.2, -0.9, 0), order=1, mode="nearest")
                        + (1 - moved[v])[..., None] * buf.background[v] for v in range(v_)])
        img = img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0))
        return with_photo(buf, img, mask=moved >= 0.5)
    elif effect == "defocus":
        o = ndimage.gaussian_filter(obj, (0, 1.5, 1.5, 0))
        cv = ndimage.gaussian_filter(buf.coverage, (0, 1.5, 1.5))
        img = o + (1 - cv[..., None]) * buf.background
    elif effect == "subsurface":
        h = buf.hit.astype(np.float32)
        sm = ndimage.gaussian_filter(buf.radiance * h[..., None], (0, 2.5, 2.5, 0)) / np.maximum(
            ndimage.gaussian_filter(h, (0, 2.5, 2.5))[..., None], 1e-3)
        img = buf.composite(0.3 * buf.radiance + 0.7 * np.where(h[..., None] > 0, sm, buf.radiance))
    else:
        img = clean
    img = img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0))
    return with_photo(buf, img)


def top_iou(a, b):
    """The validation's localisation score: IoU of the top 10 % of two maps."""
    ta, tb = a >= np.quantile(a, 0.9), b >= np.quantile(b, 0.9)
    return (ta & tb).sum() / (ta | tb).sum()


def with_photo(buf, img, mask=None):
    """*buf* against photos *img* (and their *mask*, default the model's), with the background
    plate made from them (as the loaders do)."""
    import dataclasses

    from invrender.diagnose.buffers import background_plate

    img = np.maximum(img, 0).astype(np.float32)
    mask = buf.mask if mask is None else mask
    return dataclasses.replace(buf, photo=img, mask=mask, background=background_plate(img, mask | (buf.coverage > 0)))


def _cfg():
    from invrender.diagnose import DiagnoseConfig

    return DiagnoseConfig(effects=tuple(e for e in DiagnoseConfig().effects if e not in ("interreflection", "anisotropy")),
                          pixel_filter_sigma=0.0)


def test_noise_estimate_recovers_read_and_shot():
    from invrender.diagnose.where import fit_noise

    rng = np.random.default_rng(1)
    x = np.broadcast_to(np.linspace(0.05, 0.8, 64)[None, None, :, None], (4, 64, 64, 3)).astype(np.float32)
    noise = rng.normal(size=x.shape) * np.sqrt(2e-4 + 0.004 * x)
    nm = fit_noise(noise + 0.3 * np.sin(np.arange(64) / 9.0)[None, :, None, None], x, np.ones(x.shape[:3], bool))
    assert nm.read == pytest.approx(2e-4, rel=0.3)
    assert nm.shot == pytest.approx(0.004, rel=0.15)


def test_noise_estimate_ignores_structure_that_is_not_white():
    """Texture the model misses (here band-limited, 2-3 px) is not counted as noise: alone it
    gives almost none, added to white noise it leaves the estimate close to the noise."""
    from scipy import ndimage

    from invrender.diagnose.where import fit_noise

    rng = np.random.default_rng(2)
    x = np.broadcast_to(np.linspace(0.05, 0.8, 64)[None, None, :, None], (4, 64, 64, 3)).astype(np.float32)
    texture = ndimage.gaussian_filter(rng.normal(size=x.shape), (0, 1.2, 1.2, 0)) * 0.2
    ones = np.ones(x.shape[:3], bool)
    alone = fit_noise(texture, x, ones)
    assert np.sqrt(alone.variance(np.array([0.4]))[0]) < 0.2 * texture.std()
    noise = rng.normal(size=x.shape) * np.sqrt(0.004 * x)
    both = fit_noise(noise + texture, x, ones)
    assert both.variance(np.array([0.4]))[0] == pytest.approx(0.004 * 0.4, rel=0.3)


def test_noise_hidden_by_the_residuals_structure_is_reported_as_such():
    """A residual whose structure grows under 2 x 2 averaging more than white noise shrinks
    (a polished metal's reflections, blurred by the model) hides weak noise: no bin is
    measurable, and the floor status says so (gap closed a lower bound) instead of calling the
    photos noise-free. Strong noise under the same structure is measured."""
    from scipy import ndimage

    from invrender.diagnose.report import _noise_section
    from invrender.diagnose.where import FLOOR_STATUS, fit_noise, floor_status

    rng = np.random.default_rng(3)
    x = np.broadcast_to(np.linspace(0.05, 0.8, 64)[None, None, :, None], (4, 64, 64, 3)).astype(np.float32)
    ones = np.ones(x.shape[:3], bool)
    structure = ndimage.gaussian_filter(rng.normal(size=x.shape), (0, 1.5, 1.5, 0))
    structure *= 0.05 / structure.std()
    hidden = fit_noise(structure + 0.002 * rng.normal(size=x.shape), x, ones)
    assert hidden.profile.measured_bins() == 0 and hidden.profile.masked_by_structure()
    assert floor_status(hidden) == "masked_by_structure" and "lower bound" in FLOOR_STATUS["masked_by_structure"]
    prof = hidden.profile
    summary = {"read_variance": hidden.read, "shot_variance_per_unit": hidden.shot, "floor_status": floor_status(hidden),
               "profile": {"intensity": prof.intensity.tolist(), "white_variance": prof.variance.tolist(),
                           "floor_variance": [0.0] * len(prof.intensity)}}
    assert "structure" in _noise_section(summary)
    seen = fit_noise(structure + 0.02 * rng.normal(size=x.shape), x, ones)
    assert floor_status(seen) == "measured" and seen.profile.measured_bins() >= 10


@pytest.mark.parametrize("effect", IMAGE_EFFECTS)
def test_injected_effect_is_found(effect, tmp_path):
    """Each image-space effect, applied to the model's own image, is named, closes most of
    the held-out gap and is localised where it changes the image."""
    from invrender.diagnose.core import analyse

    buf, rng = fake_buffers()
    rep = analyse(inject(buf, rng, effect), tmp_path, _cfg(), quiet=True)
    assert rep["verdict"]["effect"] == effect, [(r["name"], round(r["gap_closed"], 3), r["supported"]) for r in rep["effects"]]
    row = next(r for r in rep["effects"] if r["name"] == effect)
    assert row["gap_closed"] > 0.6
    assert row["heldout_psnr_after"] > row["heldout_psnr_before"]
    shrinks = [r["shrink"] for r in rep["effects"] if not r.get("skipped")]
    assert shrinks == sorted(shrinks, reverse=True)
    if effect == "pose_error":  # the report points to the refined cameras
        assert (tmp_path / "pose_error" / "cameras.npz").exists()
        assert "pose_error/cameras.npz</code>: put it beside the photos" in (tmp_path / "report.html").read_text()


def test_the_exposure_verdict_is_fine_tuned_through_its_gains(tmp_path):
    """Per-view exposures corrupt the material a fit shares between the views. The verdict's
    brief fine-tune refits the material to the photos with the extension's gains taken out
    (here a stand-in refit that knows the true material, and checks what it is given): the
    extension, refitted on that model, closes more of the held-out gap, and the frozen
    figures are kept beside."""
    import dataclasses

    from invrender.diagnose import DiagnoseConfig
    from invrender.diagnose.core import analyse

    buf, rng = fake_buffers()
    gains = 2.0 ** rng.uniform(-0.5, 0.5, buf.n_views)
    photos = buf.composite() * gains[:, None, None, None]
    photos = photos + rng.normal(size=photos.shape) * 0.005 * np.sqrt(np.maximum(photos, 0))
    wrong = 1.0 + 0.1 * np.sin(buf.p_norm[..., :1] * 9.0)  # the material the fit got wrong
    fitted = dataclasses.replace(buf, radiance=(buf.radiance * wrong).astype(np.float32))
    given = {}

    def refit(corrected, workdir):
        given["photos"], given["workdir"] = corrected, workdir
        assert workdir.is_dir() and workdir.parent == tmp_path / "ft"
        return with_photo(buf, photos)

    cfg = DiagnoseConfig(effects=("exposure", "white_balance", "vignetting", "noise"), pixel_filter_sigma=0.0)
    frozen = analyse(with_photo(fitted, photos), tmp_path / "frozen", cfg, quiet=True)
    rep = analyse(with_photo(fitted, photos), tmp_path / "ft", cfg, quiet=True, refit_material=refit)
    assert frozen["verdict"]["effect"] == rep["verdict"]["effect"] == "exposure", [(r["name"], round(r["gap_closed"], 3), r.get("beyond_scale_gap_closed")) for r in frozen["effects"]]
    row = next(r for r in rep["effects"] if r["name"] == "exposure")
    before = next(r for r in frozen["effects"] if r["name"] == "exposure")
    ft = row["fine_tune"]
    assert ft["steps"] == cfg.finetune_steps and ft["frozen"]["gap_closed"] == pytest.approx(before["gap_closed"])
    print(f"exposure: frozen {before['gap_closed']:.3f}, fine-tuned {row['gap_closed']:.3f}, "
          f"the refit model alone {ft['model_alone_gap_closed']:.3f}")
    assert row["gap_closed"] > before["gap_closed"] + 0.1 and row["gap_closed"] > 0.9
    assert rep["verdict"]["gap_closed"] == pytest.approx(row["gap_closed"])
    assert not given["workdir"].exists()  # the fine-tuned copy is removed
    assert "material and light fine-tuned for" in (tmp_path / "ft" / "report.html").read_text()
    # what the refit was given: the photos with the fitted gains taken out, one exposure for every view
    inside = buf.coverage >= 1
    level = [np.median(given["photos"][v][inside[v]] / fitted.radiance[v][inside[v]]) for v in range(buf.n_views)]
    print(f"per-view exposure spread: photos {np.ptp(np.log2(gains)):.2f} stops, given to the refit {np.ptp(np.log2(level)):.2f}")
    assert np.ptp(np.log2(level)) < 0.25 * np.ptp(np.log2(gains))
    # no fine-tune when the verdict is not one of cfg.finetune_effects, or with finetune_steps 0
    off = analyse(with_photo(fitted, photos), tmp_path / "off", dataclasses.replace(cfg, finetune_steps=0), quiet=True,
                  refit_material=refit)
    assert "fine_tune" not in next(r for r in off["effects"] if r["name"] == "exposure")


def test_a_subsurface_verdict_is_fine_tuned_with_the_diffused_light_taken_out(tmp_path):
    """A fit to photos of a translucent object takes part of the diffused look into its
    albedo, and the extension on top counts it twice. A ``subsurface`` verdict on the run's
    own photos is fine-tuned like an exposure one: the refit is given the photos with the
    extension's change taken out (here a stand-in refit that returns the model as it was),
    and the row keeps its frozen figures beside the refitted ones."""
    from invrender.diagnose.core import analyse

    buf, rng = fake_buffers()
    photos = inject(buf, rng, "subsurface")
    given = {}

    def refit(corrected, workdir):
        given["photos"] = corrected
        return photos

    rep = analyse(photos, tmp_path, _cfg(), quiet=True, refit_material=refit)
    assert rep["verdict"]["effect"] == "subsurface", [(r["name"], round(r["gap_closed"], 3)) for r in rep["effects"]]
    row = next(r for r in rep["effects"] if r["name"] == "subsurface")
    assert row["fine_tune"]["steps"] == _cfg().finetune_steps
    assert row["gap_closed"] == pytest.approx(row["fine_tune"]["frozen"]["gap_closed"], abs=1e-6)  # the same model
    inside = buf.coverage >= 1
    model = buf.composite()
    left = np.abs(given["photos"] - model)[inside].mean()
    print(f"|photo - model| inside the object: {np.abs(photos.photo - model)[inside].mean():.4f}, given to the refit {left:.4f}")
    assert left < 0.5 * np.abs(photos.photo - model)[inside].mean()


def test_defocus_finds_the_focus_plane_behind_the_visible_surface():
    """A thin lens focused on the object's centre blurs by sigma = k |1 - z_f / z|: sharp
    where the surface is at z_f, more blurred in front of it. The camera sees only the near
    side, so z_f lies behind most visible points; the extension must find that focus (and
    k), not assume the visible depths' median, which fits such a capture no better than a
    uniform blur."""
    import dataclasses

    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    buf, rng = fake_buffers()
    yy, xx = np.mgrid[0:48, 0:48] + 0.5
    # the disc's surface recedes from 1.6 (left) to 2.5 (right); the camera 2.4 from the centre
    depth = np.broadcast_to(1.6 + 0.9 * xx / 48.0, buf.depth.shape).astype(np.float32)
    c2w = np.tile(np.eye(4), (buf.n_views, 1, 1))
    c2w[:, 2, 3] = -2.4
    buf = dataclasses.replace(buf, depth=depth, c2w=c2w)
    k, z_f = 5.0, 2.4
    sigma = k * np.abs(1.0 - z_f / depth)  # 0 at the right, 2 px at the left
    obj = buf.coverage[..., None] * buf.radiance
    levels = np.linspace(0.0, 2.2, 23)  # the truth by a finer blur stack than the extension's
    from scipy import ndimage

    blurred = [(ndimage.gaussian_filter(obj, (0, s, s, 0)), ndimage.gaussian_filter(buf.coverage, (0, s, s)))
               for s in levels]
    nearest = np.clip(np.rint(sigma / 0.1).astype(int), 0, len(levels) - 1)
    o = np.zeros_like(obj)
    cv = np.zeros_like(buf.coverage)
    for i in range(len(levels)):
        sel = nearest == i
        o[sel], cv[sel] = blurred[i][0][sel], blurred[i][1][sel]
    img = o + (1 - cv[..., None]) * buf.background
    photos = with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0)))
    ctx = Context(photos, make_split(photos), 0.005, 0.0)
    defocus = LIBRARY["defocus"]
    err, s0, s1, rule, _, _, _ = defocus._fit(ctx)
    assert rule == "centre" and s0 <= 0.25 and s1 == pytest.approx(k, abs=1.5), (rule, s0, s1)
    # the lens at the visible depths' median, fitted the same way, explains less
    median = defocus.focus_candidates(ctx)["depth fraction 0.5"]
    at = np.nonzero(ctx.split.train_mask())
    coc = np.abs(1.0 - median[:, None, None] / depth)[at]
    best_median = min(float(np.abs(photos.photo[at] - (ob + (1 - cb[..., None]) * photos.background[at])).mean())
                      for s in (0.0, 0.25, 0.5, 1.0) for c in (0.0, 2.0, 4.0, 8.0)
                      for ob, cb in [defocus._blend(ctx, s + c * coc, at)])
    assert err < 0.9 * best_median


def test_pose_error_is_a_motion_the_outline_and_the_shading_agree_on():
    """The pose signature is the motion that the warp of the model's outline onto the
    photo's mask and the warp of the whole image agree on. A shading the model gets wrong in
    a way a warp would align (here: shifted inside a fixed outline) moves no outline; an
    outline off on its own (a mask drawn off the object, a fit's outline error) moves no
    shading; neither is a pose error, while the same shift of the photo and its mask (a
    camera off) is. A fit grown all round (its outline outside the mask's) is an offset of
    the outline, not a motion."""
    from scipy import ndimage

    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    def ctx_of(b):
        return Context(b, make_split(b), 0.005, 0.0)

    pose = LIBRARY["pose_error"]
    buf, rng = fake_buffers(offsets=RIG_OFFSETS)
    shade = np.stack([ndimage.shift(buf.radiance[v], (1.2, -0.9, 0), order=1, mode="nearest") for v in range(buf.n_views)])
    img = buf.composite(np.where(buf.hit[..., None], shade, buf.radiance))
    shaded = with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(img))
    sig = pose.signature(ctx_of(shaded))
    assert sig.stats["image_warp_median_shift_px"] > pose.SHIFT_PX  # a whole-image warp follows the shading
    assert sig.score < 0.1 and not sig.supported
    off_mask = np.stack([ndimage.shift(buf.coverage[v], (1.2, -0.9), order=1) for v in range(buf.n_views)]) >= 0.5
    img = buf.composite()
    outline = pose.signature(ctx_of(with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(img), mask=off_mask)))
    assert outline.stats["outline_median_shift_px"] > pose.SHIFT_PX  # the outline's warp follows the mask
    assert outline.score < 0.1 and not outline.supported
    moved = pose.signature(ctx_of(inject(buf, rng, "pose_error")))
    assert moved.supported and moved.score == pytest.approx(np.hypot(1.2, 0.9), rel=0.15)
    # the model's outline 1 px outside the photo's in every view, the disc off the image
    # centre by up to 8 px: an offset of the outline, not a pose error (an affine warp about
    # the image centre alone would take it for a scale and a shift)
    thin = np.stack([ndimage.binary_erosion(m) for m in buf.mask])
    fat = pose.signature(ctx_of(with_photo(buf, buf.composite(), mask=thin)))
    assert fat.stats["outline_offset_px"] == pytest.approx(1.0, abs=0.2)
    assert fat.score < 0.1 and not fat.supported


def test_a_fit_that_refined_its_training_poses_shows_its_pose_error_in_the_held_out_views():
    """A run fitted with ``--train-cameras`` is rendered through the poses it fitted to its
    training views, which therefore line up; only its held-out views (written poses) can
    show that the capture's cameras are off, and the signature reads those."""
    import dataclasses

    from scipy import ndimage

    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    buf, rng = fake_buffers(offsets=RIG_OFFSETS)
    obj = buf.coverage[..., None] * buf.radiance
    img, cov = buf.composite().copy(), buf.coverage.copy()
    for v in buf.held:  # only the held-out views' cameras are off
        cov[v] = ndimage.shift(buf.coverage[v], (1.2, -0.9), order=1, mode="nearest")
        img[v] = ndimage.shift(obj[v], (1.2, -0.9, 0), order=1, mode="nearest") + (1 - cov[v])[..., None] * buf.background[v]
    photos = with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0)), mask=cov >= 0.5)
    pose = LIBRARY["pose_error"]
    written = pose.signature(Context(photos, make_split(photos), 0.005, 0.0))
    assert not written.supported  # 2 of 6 views: the median over all of them does not move
    refined = dataclasses.replace(photos, poses_fitted=True)
    sig = pose.signature(Context(refined, make_split(refined), 0.005, 0.0))
    assert sig.supported and sig.score == pytest.approx(np.hypot(1.2, 0.9), rel=0.15)


def _look_at(centre) -> np.ndarray:
    """``[4, 4]`` camera-to-world (OpenCV axes) at *centre*, looking at the origin."""
    z = -np.asarray(centre, float) / np.linalg.norm(centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    c2w[:3, 3] = centre
    return c2w


def _sphere_view(K, c2w, size, texture_error: float = 0.0):
    """A textured unit sphere at the origin seen by *c2w*: (coverage from 2 x 2 rays, hit,
    depth along the ray, radiance at pixel centres filled over partly covered pixels), the
    way ``render_buffers`` renders a model. *texture_error*: the amplitude of a fine
    pattern on the surface, a fit's own texture error."""
    from invrender.diagnose.buffers import _fill_nearest

    yy, xx = np.mgrid[0:size, 0:size].astype(float)

    def trace(col, row):
        d = np.stack([col, row, np.ones_like(col)], -1) @ np.linalg.inv(K).T
        d = d / np.linalg.norm(d, axis=-1, keepdims=True) @ c2w[:3, :3].T
        o = c2w[:3, 3]
        b = d @ o
        disc = b * b - (o @ o - 1.0)
        t = -b - np.sqrt(np.maximum(disc, 0))
        return disc > 0, t, o + t[..., None] * d

    hit, t, p = trace(xx, yy)
    cov = np.mean([trace(xx + dx, yy + dy)[0] for dx in (-0.25, 0.25) for dy in (-0.25, 0.25)], 0)
    texture = 0.35 + 0.25 * np.sin(7 * p[..., 0]) * np.cos(6 * p[..., 1]) + 0.1 * p[..., 2]
    texture = texture + texture_error * np.sin(41 * p[..., 0] + 3) * np.sin(37 * p[..., 1]) * np.sin(43 * p[..., 2] + 1)
    rad = np.stack([texture, 0.8 * texture + 0.05, 0.5 * texture + 0.1], -1) * hit[..., None]
    rad = _fill_nearest(rad[None], hit[None])[0]
    return cov.astype(np.float32), hit, np.where(hit, t, 0.0).astype(np.float32), rad.astype(np.float32)


def _over_background(view) -> np.ndarray:
    """``[H, W, 3]`` a :func:`_sphere_view` over the 0.1 background, as a photo shows it."""
    cov, _, _, rad = view
    return cov[..., None] * rad + (1 - cov[..., None]) * 0.1


def _moved_sphere_capture(texture_error: float = 0.0, size: int = 56, n: int = 6):
    """A context whose model is :func:`_sphere_view` seen by the written cameras (with
    *texture_error*) and whose photos the clean sphere seen by cameras moved (0.06 units at
    3) and turned (0.4 degrees), over a 0.1 background, with noise 0.003: ``(ctx, shot views,
    written c2w, moved c2w)``."""
    import dataclasses

    from invrender.diagnose.effects import Context
    from invrender.diagnose.where import make_split
    from scipy.spatial.transform import Rotation

    K = FAKE_K(size)
    rng = np.random.default_rng(3)
    c2w = np.stack([_look_at(3.0 * np.array([np.sin(a), 0.3, -np.cos(a)]) / np.linalg.norm([np.sin(a), 0.3, -np.cos(a)]))
                    for a in np.linspace(0, 2 * np.pi, n, endpoint=False)])
    moved_c2w = c2w.copy()
    for v in range(n):
        moved_c2w[v, :3, :3] = c2w[v, :3, :3] @ Rotation.from_rotvec(rng.normal(size=3) * np.radians(0.4) / np.sqrt(3)).as_matrix()
        moved_c2w[v, :3, 3] += rng.normal(size=3) * 0.06 / np.sqrt(3)
    model = [_sphere_view(K, c2w[v], size, texture_error) for v in range(n)]
    shot = [_sphere_view(K, moved_c2w[v], size) for v in range(n)]
    buf, _ = fake_buffers(n_views=n, size=size)
    cov, hit, depth, rad = (np.stack([m[i] for m in model]) for i in range(4))
    photo = np.stack([_over_background(s) for s in shot])
    photo = photo + rng.normal(size=photo.shape) * 0.003
    buf = dataclasses.replace(buf, coverage=cov, hit=hit, depth=depth, radiance=rad, radiance_unshadowed=rad,
                              diffuse=rad, mask=np.stack([s[0] for s in shot]) >= 0.5,
                              background=np.full((n, size, size, 3), 0.1, np.float32),
                              photo=photo.astype(np.float32), K=np.tile(K, (n, 1, 1)), c2w=c2w)
    return Context(buf, make_split(buf), 0.003, 0.0), shot, c2w, moved_c2w


def test_camera_refinement_recovers_the_cameras_with_their_parallax(tmp_path):
    """The pose extension refines each camera with the model held fixed. Photos of a
    textured sphere taken from cameras moved (0.06 units at 3) and turned (0.4 degrees):
    the refined cameras image the sphere's surface within 0.4 px of where the true ones do
    (the written ones: 0.6-2.5 px), and match the held-out pixels closer than the
    signature's affine warp (0.79 of its gap above the noise when written), which has no
    parallax (the sphere's front moves 1.4 times as far as its rim when the camera moves
    sideways). A sideways move and a turn differ only by that parallax, so the test scores
    the image motion, not the two apart. The refined cameras are written as the capture's
    ``cameras.npz`` would hold them."""
    import dataclasses

    from invrender.data.viewset import project_points
    from invrender.diagnose.effects import LIBRARY, refit_gain

    ctx, shot, c2w, moved_c2w = _moved_sphere_capture()
    buf, K, n = ctx.buf, ctx.buf.K[0], ctx.buf.n_views
    pose = LIBRARY["pose_error"]
    _, _, cams, _ = pose.refine_cameras(ctx)
    refined = pose.refined_c2w(buf, cams)
    # written as an IDR cameras.npz in the capture's world frame, read back by the loader's rule
    from invrender.data.viewset import decompose_projection
    from invrender.diagnose.core import write_refined_cameras

    scale_mat = np.diag([2.0, 2.0, 2.0, 1.0])
    scale_mat[:3, 3] = (0.5, -1.0, 3.0)
    write_refined_cameras(tmp_path / "cameras.npz", dataclasses.replace(buf, scale_mat=scale_mat), cams)
    with np.load(tmp_path / "cameras.npz") as npz:
        for v in range(n):
            K_v, c2w_v = decompose_projection(npz[f"world_mat_{v}"] @ npz[f"scale_mat_{v}"])
            np.testing.assert_allclose(K_v, K, atol=1e-6)
            np.testing.assert_allclose(c2w_v, refined[v], atol=1e-6)
    # diagnosed at a quarter of the files' size (fit --downscale 4): the files' intrinsics
    from invrender.data.resample import scale_intrinsics

    files_K = scale_intrinsics(np.tile(K, (n, 1, 1)), 4.0, 4.0)
    write_refined_cameras(tmp_path / "full.npz", dataclasses.replace(buf, K_files=files_K), cams)
    with np.load(tmp_path / "full.npz") as npz:
        K_v, c2w_v = decompose_projection(npz["world_mat_0"] @ npz["scale_mat_0"])
        np.testing.assert_allclose(K_v, files_K[0], atol=1e-6)
        np.testing.assert_allclose(c2w_v, refined[0], atol=1e-6)
    for v in range(n):
        _, hit_v, t_v, _ = shot[v]
        yy, xx = np.nonzero(hit_v)
        d = np.stack([xx, yy, np.ones_like(xx)], -1) @ np.linalg.inv(K).T
        p_world = (d / np.linalg.norm(d, axis=-1, keepdims=True) * t_v[yy, xx][:, None]) @ moved_c2w[v, :3, :3].T \
            + moved_c2w[v, :3, 3]
        truth = project_points(p_world, K, np.linalg.inv(moved_c2w[v]))[0]

        def off(cam):
            return float(np.linalg.norm(project_points(p_world, K, np.linalg.inv(cam))[0] - truth, axis=1).mean())

        assert off(c2w[v]) > 0.5 and off(refined[v]) < 0.4, (v, off(c2w[v]), off(refined[v]), cams[v])
    scored = ctx.split.eval_mask()
    rigid = pose.extend(ctx).prediction
    obj_a, cov_a, _, _ = pose._fit(ctx)
    affine = ctx.image(refit_gain(ctx, obj_a, cov_a)[0], cov_a)

    floor = 0.003 * np.sqrt(2 / np.pi)  # E|noise|

    def gap(pred):
        return float(np.abs(buf.photo - pred)[scored].mean()) - floor

    assert gap(rigid) < 0.85 * gap(affine) and gap(affine) < 0.3 * gap(ctx.base), (gap(rigid), gap(affine), gap(ctx.base))


def test_a_pose_error_is_mapped_where_the_photos_change_not_where_the_model_does():
    """A fit made under wrong cameras takes their error in as texture of its own, which
    moves with any motion of its image. Here the model carries a fine pattern (0.06) that
    the photos lack. The pose extension maps the photo's change under the inverse of the
    camera correction (``PoseError.photo_change``): it finds the effect (the photos less the
    clean sphere seen by the written cameras) at a top-10 % IoU of 0.73-0.84 per view; the
    model's change under the correction (``change_beyond_gain``, the map before) at
    0.42-0.49. With no texture error both maps find it alike (0.72-0.84 and 0.63-0.83)."""
    from invrender.diagnose.effects import LIBRARY
    from invrender.diagnose.effects.base import change_beyond_gain

    ctx, shot, c2w, _ = _moved_sphere_capture(texture_error=0.06)
    buf = ctx.buf
    pose = LIBRARY["pose_error"]
    ext = pose.extend(ctx)
    model_change = change_beyond_gain(ctx, ext.prediction, np.array(ext.params["rgb_gain"]))
    photo_iou, model_iou = [], []
    for v in range(buf.n_views):
        written = _over_background(_sphere_view(buf.K[v], c2w[v], buf.coverage.shape[1]))
        effect = np.abs(_over_background(shot[v]) - written).mean(-1)
        photo_iou.append(top_iou(ext.where[v], effect))
        model_iou.append(top_iou(model_change[v], effect))
    assert min(photo_iou) > 0.6 and max(model_iou) < 0.55 and min(np.subtract(photo_iou, model_iou)) > 0.15, \
        (np.round(photo_iou, 3), np.round(model_iou, 3))


def test_the_pose_map_can_be_made_from_cameras_refined_elsewhere():
    """The ``pose_error`` refit refines the cameras on a new model; its map is then made from
    those cameras (``PoseError.warps_to``, the inverse of ``camera_correction``). Given the
    true cameras of the moved-sphere capture, the corrections it finds carry each written
    camera onto them exactly, and the photo's change under them finds the effect at least as
    well as under the frozen model's own refinement (top-10 % IoU per view)."""
    from invrender.camera.pinhole import apply_pose_corrections
    from invrender.diagnose.effects import LIBRARY

    ctx, shot, c2w, moved = _moved_sphere_capture(texture_error=0.06)
    buf, pose = ctx.buf, LIBRARY["pose_error"]
    warps = pose.warps_to(ctx, moved)
    corrections = [pose.camera_correction(ctx, v, warps[v]) for v in range(buf.n_views)]
    back = apply_pose_corrections(c2w, [om for om, _ in corrections],
                                  [c2w[v, :3, :3] @ tau for v, (_, tau) in enumerate(corrections)])
    np.testing.assert_allclose(back, moved, atol=1e-9)
    true_map, frozen_map = pose.photo_change(ctx, warps=warps), pose.photo_change(ctx)
    true_iou, frozen_iou = [], []
    for v in range(buf.n_views):
        effect = np.abs(_over_background(shot[v]) - _over_background(_sphere_view(buf.K[v], c2w[v], buf.coverage.shape[1]))).mean(-1)
        true_iou.append(top_iou(true_map[v], effect))
        frozen_iou.append(top_iou(frozen_map[v], effect))
    print("IoU under the true cameras", np.round(true_iou, 3), "under the frozen refinement", np.round(frozen_iou, 3))
    assert min(true_iou) > 0.7 and np.mean(true_iou) >= np.mean(frozen_iou) - 0.01


def test_the_pose_error_verdict_is_scored_on_the_captures_fitted_again_with_refined_poses(tmp_path):
    """A fit made through mis-posed views is a compromise between them (here: the model
    carries a fine pattern the photos lack). A ``pose_error`` verdict is scored again on the
    captures fitted again with their training poses refined (*refit_poses*; here a stand-in
    that gives the sphere without the pattern, and checks where it is asked to work): its
    cameras, refined on that model, close more of the held-out gap; the frozen figures are
    kept beside, and the material refit of the other verdicts is not asked for, nor needed:
    the refit runs with the material fine-tune off."""
    import dataclasses

    from invrender.diagnose import DiagnoseConfig
    from invrender.diagnose.core import analyse

    ctx, _, c2w, _ = _moved_sphere_capture(texture_error=0.06)
    fitted = ctx.buf
    clean = np.stack([_sphere_view(fitted.K[v], c2w[v], fitted.coverage.shape[1])[3] for v in range(fitted.n_views)])
    refined = dataclasses.replace(fitted, radiance=clean, radiance_unshadowed=clean, diffuse=clean)
    asked = []

    def refit_poses(workdir):
        asked.append(workdir)
        assert workdir.is_dir() and workdir.parent in (tmp_path / "ft", tmp_path / "ft0")
        return refined

    def refit_material(photos, workdir):
        raise AssertionError("a pose_error verdict fits its material again after its poses, in refit_poses")

    cfg = DiagnoseConfig(effects=("pose_error", "exposure", "defocus"), pixel_filter_sigma=0.0, model_limits=False)
    frozen = analyse(fitted, tmp_path / "frozen", cfg, quiet=True)
    rep = analyse(fitted, tmp_path / "ft", cfg, quiet=True, refit_material=refit_material, refit_poses=refit_poses)
    assert frozen["verdict"]["effect"] == rep["verdict"]["effect"] == "pose_error", \
        [(r["name"], round(r["gap_closed"], 3)) for r in frozen["effects"]]
    row = next(r for r in rep["effects"] if r["name"] == "pose_error")
    before = next(r for r in frozen["effects"] if r["name"] == "pose_error")
    ft = row["fine_tune"]
    print(f"pose_error: frozen {before['gap_closed']:.3f}, fine-tuned {row['gap_closed']:.3f}, "
          f"the refit model alone {ft['model_alone_gap_closed']:.3f}")
    assert ft["geometry_steps"] == cfg.pose_refit_steps and ft["steps"] == cfg.pose_refit_material_steps
    assert ft["frozen"]["gap_closed"] == pytest.approx(before["gap_closed"])
    assert row["gap_closed"] > before["gap_closed"] + 0.1
    assert rep["verdict"]["gap_closed"] == pytest.approx(row["gap_closed"])
    assert len(asked) == 1 and not asked[0].exists()  # the fine-tuned copies are removed
    # the cameras written are those refined on the fine-tuned model, as the row gives them
    from invrender.data.viewset import decompose_projection
    from invrender.diagnose.effects import LIBRARY

    assert row["params"]["cameras_file"] == "pose_error/cameras.npz"
    expected = LIBRARY["pose_error"].refined_c2w(refined, row["params"]["cameras"])
    with np.load(tmp_path / "ft" / "pose_error" / "cameras.npz") as npz:
        for v in range(fitted.n_views):
            np.testing.assert_allclose(decompose_projection(npz[f"world_mat_{v}"] @ npz[f"scale_mat_{v}"])[1],
                                       expected[v], atol=1e-5)
    assert not np.allclose(row["params"]["cameras"][0]["omega"], before["params"]["cameras"][0]["omega"])
    # the map: the photo's change under the cameras refined on the refit model
    from invrender.data.image_io import read_exr
    from invrender.diagnose.core import make_context

    frozen_ctx = make_context(fitted, cfg)
    expected = LIBRARY["pose_error"].remapped(frozen_ctx, LIBRARY["pose_error"].extend(frozen_ctx), refined,
                                              LIBRARY["pose_error"].extend(make_context(refined, cfg))).where
    for v in range(fitted.n_views):
        got = read_exr(tmp_path / "ft" / "where" / f"{v:04d}.exr", names=("Y",))[..., 0]
        np.testing.assert_allclose(got, np.where(frozen_ctx.split.domain[v], expected[v], 0.0), atol=1e-6)
    assert "refined on the refit model" in rep["where"]["map_source"] and \
        frozen["where"]["map_source"].startswith("pose_error: |the photo as the written camera")
    assert not np.allclose(read_exr(tmp_path / "frozen" / "where" / "0000.exr", names=("Y",))[..., 0],
                           read_exr(tmp_path / "ft" / "where" / "0000.exr", names=("Y",))[..., 0], atol=1e-4)
    assert "fitted again from scratch with the training poses refined (1500 geometry and 300 material steps" in \
        (tmp_path / "ft" / "report.html").read_text()
    no_material = analyse(fitted, tmp_path / "ft0", dataclasses.replace(cfg, finetune_steps=0), quiet=True,
                          refit_material=refit_material, refit_poses=refit_poses)
    assert "fine_tune" in next(r for r in no_material["effects"] if r["name"] == "pose_error") and len(asked) == 2
    off = analyse(fitted, tmp_path / "off", dataclasses.replace(cfg, pose_refit_steps=0), quiet=True,
                  refit_material=refit_material, refit_poses=refit_poses)
    assert "fine_tune" not in next(r for r in off["effects"] if r["name"] == "pose_error") and len(asked) == 2


def test_vignetting_is_a_falloff_in_the_image_not_on_the_object(tmp_path):
    """The same radial darkening, once attached to the image (a lens: a point is darker when
    imaged far out) and once to the object (darker towards the disc's rim in every view, as a
    model's own error or a baked albedo would be), seen by a rig that images the disc at
    different positions. Both fit a radial gain in the image; only the first darkens the same
    surface points as they move out (the surface-relative slope), and only it is supported."""
    from invrender.diagnose.core import analyse
    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    buf, rng = fake_buffers(offsets=RIG_OFFSETS)
    size = buf.hit.shape[1]
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    r2_image = ((xx - size / 2) ** 2 + (yy - size / 2) ** 2) / (2 * (size / 2) ** 2)
    rho2 = (buf.p_norm[..., 0] ** 2 + buf.p_norm[..., 1] ** 2) / (2 * 0.5 ** 2)  # the same scale, on the disc
    stats = {}
    for name, gain in (("image", 1.0 - 1.2 * r2_image[None]), ("object", 1.0 - 1.2 * rho2)):
        img = buf.composite(buf.radiance * gain[..., None])
        img = img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0))
        b = with_photo(buf, img)
        stats[name] = LIBRARY["vignetting"].signature(Context(b, make_split(b), 0.07, 0.003))
        if name == "image":
            rep = analyse(b, tmp_path / name, _cfg(), quiet=True)
            assert rep["verdict"]["effect"] == "vignetting", [(r["name"], round(r["gap_closed"], 3)) for r in rep["effects"]]
            assert stats[name].supported
    # both give the image-space radial fit a falloff; the surface-relative slope tells them
    # apart, and gates the second out
    assert stats["image"].stats["falloff_at_object_edge"] > 0.03 and stats["object"].stats["falloff_at_object_edge"] > 0.03
    assert stats["image"].stats["relative_slope_t"] < -10
    assert abs(stats["object"].stats["relative_slope_t"]) < 2
    assert not stats["object"].supported


def test_a_vignetting_is_mapped_by_its_falloff_not_the_brightness_the_fit_got_wrong(tmp_path):
    """A fit to vignetted photos takes the mean fall-off into its albedo, so its object is
    darker than the photos at the image centre and the extension's radial gain starts above
    1 there. The map of where the effect lies is the fall-off alone: it grows outwards as the
    true change does, with no ring where the gain crosses 1 (full-mode `knot` vignetting 1x:
    IoU 0.35 with the gain in the map, 0.83 without)."""
    from invrender.data.image_io import read_exr
    from invrender.diagnose.core import analyse

    buf, rng = fake_buffers(offsets=RIG_OFFSETS)
    size = buf.hit.shape[1]
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    falloff = 1.0 - 1.2 * ((xx - size / 2) ** 2 + (yy - size / 2) ** 2) / (2 * (size / 2) ** 2)
    photo_obj = buf.radiance * falloff[None, ..., None] / 0.8  # the model: the mean fall-off (0.8) absorbed
    img = buf.composite(photo_obj)
    img = img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0))
    rep = analyse(with_photo(buf, img), tmp_path, _cfg(), quiet=True)
    assert rep["verdict"]["effect"] == "vignetting", [(r["name"], round(r["gap_closed"], 3)) for r in rep["effects"]]
    row = next(r for r in rep["effects"] if r["name"] == "vignetting")
    assert min(row["params"]["rgb_gain"]) > 1.1, row["params"]
    true_change = np.abs(buf.coverage[..., None] * photo_obj * (1.0 - 1.0 / falloff[None, ..., None])).mean(-1)
    ious = [top_iou(read_exr(tmp_path / "where" / f"{vid:04d}.exr", ("Y",))[..., 0], true_change[buf.view_ids.index(vid)])
            for vid in rep["gap"]["heldout_views"]]
    print(f"top-10 % IoU of the map against the fall-off's change: {np.mean(ious):.2f}")
    assert np.mean(ious) > 0.85  # 1.00; with the gain in the map 0.65


def test_vignetting_against_own_captures_reads_the_slope_the_captures_add(tmp_path):
    """Other captures of the object, read against the run's own (``Context.own``). The model
    misses a brightening that its own photos show where a point is imaged further out (a model
    error whose within-point radial slope is positive, as the clean synthetic `bowl` fits'
    are), and the diagnosed photos add a lens falloff to it. Against the model the slope is
    the sum of the two and the gate turns it down; against the own photos the model's error
    cancels and the falloff is read alone, the same across the points as within them. A
    second capture with no falloff reads none."""
    from invrender.diagnose.core import OwnCapture, analyse
    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    buf, rng = fake_buffers(offsets=RIG_OFFSETS)
    size = buf.hit.shape[1]
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    r2_image = (((xx - size / 2) ** 2 + (yy - size / 2) ** 2) / (2 * (size / 2) ** 2))[None, ..., None]
    error = 1.0 + 0.8 * r2_image  # what the model misses, in every capture of the object

    def capture(gain):
        img = buf.composite(buf.radiance * error * gain)
        return with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0)))

    own = capture(1.0)
    vignetted, clean = capture(1.0 - 0.5 * r2_image), capture(1.0)
    vig = LIBRARY["vignetting"]
    alone = vig.signature(Context(vignetted, make_split(vignetted), 0.07, 0.003))
    paired = vig.signature(Context(vignetted, make_split(vignetted), 0.07, 0.003, own=own))
    other = vig.signature(Context(clean, make_split(clean), 0.07, 0.003, own=own))
    # the model's error outweighs the falloff against the model, not against the own photos
    assert alone.stats["relative_slope_t"] > 2 and not alone.supported, alone.stats
    assert paired.stats["gate"] == "paired" and paired.stats["paired_slope_t"] < -10 and paired.supported, paired.stats
    assert paired.stats["paired_slope_r2"] == pytest.approx(-0.5, abs=0.1)
    # a lens darkens every point alike: the slope across the points is the slope within them
    assert paired.stats["paired_pooled_slope_r2"] == pytest.approx(paired.stats["paired_slope_r2"], rel=0.1)
    assert paired.stats["paired_falloff_at_object_edge"] > vig.FALLOFF
    # the agreement rule, at the scene measurements' ratios (docs/benchmarks.md, twenty-sixth
    # session): vignetting 0.99, surface effects 0.26 and 8.5; a brightening is no falloff
    assert vig._agrees(-1.100, -1.107) and not vig._agrees(-0.135, -0.513) and not vig._agrees(-1.041, -0.122)
    assert not vig._agrees(0.5, 0.5)
    assert abs(other.stats["paired_slope_t"]) < 2 and not other.supported, other.stats
    assert alone.stats["gate"] == "relative" and "paired_slope_t" not in alone.stats
    rep = analyse(vignetted, tmp_path, _cfg(), quiet=True, own=OwnCapture("own", own, [0, 4]))
    assert rep["verdict"]["effect"] == "vignetting", [(r["name"], round(r["gap_closed"], 3)) for r in rep["effects"]]


def test_clean_capture_answers_none_and_report_schema(tmp_path):
    from invrender.data.image_io import read_exr, read_exr_channels
    from invrender.diagnose.core import analyse

    buf, _ = fake_buffers()
    rep = analyse(buf, tmp_path, _cfg(), quiet=True)
    assert rep["verdict"]["effect"] == "none"
    on_disk = json.loads((tmp_path / "report.json").read_text())
    assert set(on_disk) >= {"gap", "where", "effects", "verdict"}
    assert set(on_disk["gap"]) >= {"psnr", "l1", "per_view_l1"} and len(on_disk["gap"]["per_view_l1"]) == buf.n_views
    assert all(set(r) >= {"name", "residual_share", "area_share"} for r in on_disk["where"]["regions"])
    shares = {r["name"]: r for r in on_disk["where"]["regions"]}
    # the silhouette band, the interior and the pixels off the object partition the analysed ones
    parts = ("silhouette_band", "interior", "off_object")
    assert sum(shares[k]["area_share"] for k in parts) == pytest.approx(1.0)
    assert sum(shares[k]["residual_share"] for k in parts) == pytest.approx(1.0)
    # per view and per channel too, as shares of the residual against shares of the pixels:
    # the views partition the analysed pixels, and they are ranked by concentration
    views = on_disk["where"]["views"]
    assert sorted(r["view_id"] for r in views) == list(buf.view_ids)
    assert sum(r["residual_share"] for r in views) == pytest.approx(1.0)
    assert sum(r["area_share"] for r in views) == pytest.approx(1.0)
    conc = [r["concentration"] for r in views]
    assert conc == sorted(conc, reverse=True) and conc[0] > conc[-1]
    per_view = on_disk["gap"]["per_view_l1"]
    top = views[0]["view_id"]  # the most concentrated view has the largest mean residual
    assert per_view[list(buf.view_ids).index(top)] == pytest.approx(max(per_view))
    assert sum(r["residual_share"] for r in on_disk["where"]["channels"]) == pytest.approx(1.0)
    # strict JSON (no NaN / Infinity tokens), and each heatmap on its own scale
    json.loads((tmp_path / "report.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in report.json"))
    from invrender.config import finite_or_none

    assert finite_or_none({"a": [float("nan"), 1.5], "b": float("-inf"), "c": "x"}) == {"a": [None, 1.5], "b": None,
                                                                                          "c": "x"}
    scales = on_disk["where"]["heatmap_scale"]
    assert scales["where"] > 0 and scales["residual"] > 0
    for r in on_disk["effects"]:
        if not r.get("skipped"):
            assert set(r) >= {"name", "signature", "l1_before", "l1_after", "heldout_psnr_before",
                              "heldout_psnr_after", "gap_closed", "params"}
    assert [r["name"] for r in on_disk["effects"] if r.get("skipped")] == []  # pathtraced ones not requested
    html = (tmp_path / "report.html").read_text()
    assert "data:image/png;base64," in html and "<table>" in html
    assert "view_" in html and "channel_R" in html and "99th percentile" in html
    # with no verdict the where-map is the residual's local mean (where.local_mean) inside the domain
    from invrender.diagnose.where import abs_residual, local_mean

    assert on_disk["where"]["map_source"].startswith("|photo - model|, its local mean")
    for v in range(buf.n_views):
        w = read_exr(tmp_path / "where" / f"{v:04d}.exr", names=("Y",))
        assert w.shape == (48, 48, 1) and (w >= 0).all()
        assert (tmp_path / "residual" / f"{v:04d}.png").exists()
        ch = read_exr_channels(tmp_path / "residual" / f"{v:04d}.exr")
        domain = ch["domain"][None] > 0.5
        res = np.stack([ch["R"], ch["G"], ch["B"]], -1)[None]
        np.testing.assert_allclose(w[None, ..., 0], local_mean(abs_residual(res, 0 * res), domain)[0:1],
                                   rtol=1e-4, atol=1e-7)
    # the residual maps re-measure the report's held-out gap on the pixels they mark as scored

    tot = n = 0.0
    for vid in on_disk["gap"]["heldout_views"]:
        ch = read_exr_channels(tmp_path / "residual" / f"{vid:04d}.exr")
        scored = ch["scored"] > 0.5
        assert scored.any() and not (scored & (ch["domain"] < 0.5)).any()
        tot += float(np.abs(np.stack([ch["R"], ch["G"], ch["B"]], -1)).mean(-1)[scored].sum())
        n += float(scored.sum())
    assert tot / n == pytest.approx(on_disk["gap"]["heldout_l1"], rel=1e-4)


def test_effects_past_the_budget_are_skipped_rows_with_the_schemas_fields(tmp_path):
    """A budget spent before an effect is reached skips it: its row keeps every field of the
    schema (unmeasured ones null), it comes after every measured row, and the verdict is none."""
    import dataclasses

    from invrender.diagnose.core import analyse

    buf, _ = fake_buffers()
    rep = analyse(buf, tmp_path, dataclasses.replace(_cfg(), budget_minutes=0.0), quiet=True)
    assert rep["effects"] and all(r["skipped"] == "budget" for r in rep["effects"])
    for r in rep["effects"]:
        assert set(r) >= {"name", "signature", "l1_before", "l1_after", "heldout_psnr_before", "heldout_psnr_after",
                          "gap_closed", "params"}
        assert r["l1_after"] is None and r["l1_before"] == pytest.approx(rep["scale_refit"]["l1_before"])
    assert rep["verdict"]["effect"] == "none"
    from invrender.diagnose.core import _row_order

    rows = [{"name": "a", "shrink": -0.01}, {"name": "b", "skipped": "budget", "shrink": 0.0}, {"name": "c", "shrink": 0.02}]
    assert [r["name"] for r in sorted(rows, key=_row_order)] == ["c", "a", "b"]


class _Memoriser:
    """An 'extension' that predicts the photos wherever it may fit (every training pixel and
    the fit blocks of held-out views) and the model elsewhere: it has learnt nothing, so it
    must close nothing on the pixels that score it."""

    name, needs, nests = "memoriser", None, None

    def signature(self, ctx):
        from invrender.diagnose.effects import Signature

        return Signature(1.0, True)

    def extend(self, ctx):
        from invrender.diagnose.effects import Extension

        seen = ctx.split.train_mask() | ctx.split.fit_mask(range(ctx.buf.n_views))
        return Extension(np.where(seen[..., None], ctx.buf.photo, ctx.base), {})


@pytest.mark.parametrize("effect", ["exposure", "noise"])
def test_other_photos_are_scored_on_every_view_by_cross_fitting(effect, tmp_path, monkeypatch):
    """Photos the run was not fitted to (``independent``) are all held out of its fit: every
    view is scored, each by the extension fitted on the other half of the views, so an
    extension that only memorises what it was fitted on closes nothing, and a real effect is
    scored on more pixels (a smaller standard error) than on the run's own held-out views."""
    import dataclasses

    from invrender.diagnose.core import analyse
    from invrender.diagnose.effects import LIBRARY

    monkeypatch.setitem(LIBRARY, "memoriser", _Memoriser())
    cfg = dataclasses.replace(_cfg(), effects=("exposure", "white_balance", "vignetting", "noise", "memoriser"))
    buf, rng = fake_buffers()
    photos = inject(buf, rng, effect)
    own = analyse(photos, tmp_path / "own", cfg, quiet=True)
    other = analyse(dataclasses.replace(photos, independent=True), tmp_path / "other", cfg, quiet=True)
    assert own["gap"]["heldout_views"] == [0, 4]
    assert other["gap"]["heldout_views"] == list(range(buf.n_views)) and "cross-fitting" in other["gap"]["scoring"]
    for rep in (own, other):
        assert rep["verdict"]["effect"] == effect, [(r["name"], round(r["gap_closed"], 3)) for r in rep["effects"]]
        memo = next(r for r in rep["effects"] if r["name"] == "memoriser")
        assert abs(memo["shrink"]) < 1e-9 and memo["l1_after"] == pytest.approx(memo["l1_before"])
    row_own, row_other = (next(r for r in rep["effects"] if r["name"] == effect) for rep in (own, other))
    assert row_other["gap_closed"] > 0.6
    if effect == "exposure":  # noise explains variance, scored without a paired SE
        assert row_other["shrink_se"] < 0.8 * row_own["shrink_se"]


def test_a_capture_off_by_an_overall_scale_answers_none(tmp_path):
    """Photos 30 % brighter than the model everywhere (a stronger light, a lighter material):
    every extension's own light/material scale refit closes that gap, so none is shown
    beyond the ``scale_refit`` reference and the verdict is ``none``."""
    from invrender.diagnose.core import analyse

    buf, rng = fake_buffers()
    img = buf.composite() * 1.3
    rep = analyse(with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(img)), tmp_path, _cfg(), quiet=True)
    assert rep["scale_refit"]["gap_closed"] > 0.8 and rep["scale_refit"]["rgb_gain"] == pytest.approx([1.3] * 3, abs=0.02)
    assert rep["verdict"]["effect"] == "none", [(r["name"], round(r["gap_closed"], 3), r["beyond_scale_gap_closed"],
                                                r["supported"]) for r in rep["effects"]]
    for r in rep["effects"]:
        if r["beyond_scale_gap_closed"] is not None:
            assert r["beyond_scale_gap_closed"] < 0.05, r["name"]


def test_a_response_curve_the_fit_absorbed_shows_in_the_shape_of_the_noise(tmp_path):
    """A fit to photos through a compressive response has absorbed the curve's mean
    (f(rho E) = rho' E: here the model's radiance is f(x)); what it cannot absorb is the
    sensor noise shaped by the curve's slope, amplified in the darks and flattened in the
    highlights. Those photos answer ``tone_curve``; shot noise, which grows with the
    intensity as a linear sensor's does, answers ``noise``."""
    import dataclasses

    from invrender.diagnose.core import analyse
    from invrender.synthetic.effects import tone_curve

    buf, rng = fake_buffers()
    x = buf.radiance
    absorbed = dataclasses.replace(buf, radiance=tone_curve(x, 1.5), radiance_unshadowed=tone_curve(x, 1.5),
                                   diffuse=tone_curve(x, 1.5))
    bg = (1.0 - buf.coverage[..., None]) * buf.background
    sensor = rng.normal(size=x.shape) * np.sqrt(0.008 * x)
    through_curve = buf.coverage[..., None] * tone_curve(np.maximum(x + sensor, 0), 1.5) + bg
    rep = analyse(with_photo(absorbed, through_curve), tmp_path / "curve", _cfg(), quiet=True)
    row = next(r for r in rep["effects"] if r["name"] == "tone_curve")
    lo, hi = row["signature_stats"]["noise_log_slopes_dark_bright"]
    assert row["signature_stats"]["noise_shaped_by_response"] and hi < 0.5 < lo - hi, (lo, hi)
    assert row["signature"] < 0.03  # the mean alone does not show the curve
    assert rep["noise"]["log_slopes_dark_bright"] == pytest.approx([lo, hi])
    assert "<h2>Noise</h2>" in (tmp_path / "curve" / "report.html").read_text()
    assert rep["verdict"]["effect"] == "tone_curve", [(r["name"], round(r["gap_closed"], 3), r["supported"])
                                                      for r in rep["effects"]]

    y = absorbed.composite()
    linear = y + rng.normal(size=y.shape) * np.sqrt(0.012 * np.maximum(y, 0))
    rep = analyse(with_photo(absorbed, linear), tmp_path / "linear", _cfg(), quiet=True)
    row = next(r for r in rep["effects"] if r["name"] == "tone_curve")
    assert not row["signature_stats"]["noise_shaped_by_response"], row["signature_stats"]["noise_log_slopes_dark_bright"]
    assert rep["verdict"]["effect"] == "noise", [(r["name"], round(r["gap_closed"], 3), r["supported"])
                                                 for r in rep["effects"]]


def test_noise_where_map_follows_the_noise_not_the_models_smooth_error(tmp_path):
    """Shot noise on photos that also hold an error of the model that is smooth at the pixel
    scale (one side 40 % brighter): the ``noise`` verdict's map is E|noise| given the
    residual, which puts its top pixels on the noisy ones rather than on the brighter side,
    where |photo - model| puts them."""
    from invrender.data.image_io import read_exr
    from invrender.diagnose.core import analyse

    buf, rng = fake_buffers()
    clean = buf.composite()
    half = (np.arange(48)[None, None, :, None] < 20) * buf.hit[..., None]
    noise = rng.normal(size=clean.shape) * np.sqrt(0.015 * clean)
    photo = clean * (1 + 0.4 * half) + noise
    rep = analyse(with_photo(buf, photo), tmp_path, _cfg(), quiet=True)
    assert rep["verdict"]["effect"] == "noise", [(r["name"], round(r["gap_closed"], 3)) for r in rep["effects"]]
    assert "expected |effect|" in rep["where"]["map_source"]

    ious, base_ious = [], []
    for v in range(buf.n_views):
        w = read_exr(tmp_path / "where" / f"{v:04d}.exr", names=("Y",))[..., 0]
        gt = np.abs(noise[v]).mean(-1) * (buf.coverage[v] > 0)
        ious.append(top_iou(w, gt))
        base_ious.append(top_iou(np.abs(photo[v] - clean[v]).mean(-1) * (buf.coverage[v] > 0), gt))
    assert np.mean(ious) > np.mean(base_ious) + 0.2, (np.mean(ious), np.mean(base_ious))


def test_noise_where_map_marks_a_weak_extra_noise_where_it_is_strongest():
    """Extra shot noise (variance 0.002 x) beside a floor that grows like Monte Carlo noise,
    (0.05 x)^2: the extra noise is fitted as a sensor's, read + shot x, so the map ranks the
    bright pixels first. The difference of the measured and the floor's curves (the rule
    before) is positive only in a window of dark mid-tones here, and its map's top 10 %
    matched the extra noise's at IoU 0.11; a map that is only the object's coverage scores
    0.23."""
    from invrender.diagnose.core import make_context
    from invrender.diagnose.effects import Noise, extra_noise, measured_noise

    buf, rng = fake_buffers()
    clean = buf.composite()
    x = np.maximum(clean, 0)
    n_extra = rng.normal(size=clean.shape) * np.sqrt(0.002 * x)
    ctx = make_context(with_photo(buf, clean + rng.normal(size=clean.shape) * 0.05 * x + n_extra), _cfg())
    extra = extra_noise(ctx, measured_noise(ctx))
    assert extra.read >= 0 and extra.shot > 0
    where = Noise.expected_extra_noise(ctx, extra)
    gt = np.abs(n_extra).mean(-1) * (buf.coverage > 0)

    iou = np.mean([top_iou(where[v], gt[v]) for v in range(buf.n_views)])
    coverage_only = np.mean([top_iou((buf.coverage[v] > 0).astype(float), gt[v]) for v in range(buf.n_views)])
    assert iou > coverage_only + 0.04 and iou > 0.27, (iou, coverage_only)


def test_noise_where_map_uses_a_floor_that_lies_along_the_pixels_colour():
    """A floor like an RGB path tracer's Monte Carlo noise, one random factor per pixel that
    scales all three channels (so it lies along the pixel's colour), plus extra sensor noise,
    independent per channel: the floor's share along the colour is measured well above 1/3
    (where a floor the same in every direction measures), and the map that uses it finds the
    extra noise better than one that takes the floor to be the same in every direction. (The
    share is measured less the fitted extra noise, which falls short of the true extra noise
    here, so it comes out at 0.70, not 1.)"""
    from invrender.diagnose.core import make_context
    from invrender.diagnose.effects import Noise, extra_noise, floor_share_along_colour, measured_noise

    buf, rng = fake_buffers()
    clean = buf.composite()
    x = np.maximum(clean, 0)
    floor = rng.normal(size=clean.shape[:3])[..., None] * 0.08 * x  # along the colour
    n_extra = rng.normal(size=clean.shape) * np.sqrt(0.002 * x)
    ctx = make_context(with_photo(buf, clean + floor + n_extra), _cfg())
    extra = extra_noise(ctx, measured_noise(ctx))
    share = floor_share_along_colour(ctx, extra)
    assert share > 0.6, share
    gt = np.abs(n_extra).mean(-1) * (buf.coverage > 0)
    iou = {s: np.mean([top_iou(m, g) for m, g in zip(Noise.expected_extra_noise(ctx, extra, s), gt)])
           for s in (share, 1.0 / 3.0)}
    assert iou[share] > iou[1.0 / 3.0] + 0.03, iou
    # a floor the same in every direction
    iso = make_context(with_photo(buf, clean + rng.normal(size=clean.shape) * 0.08 * x / np.sqrt(3)), _cfg())
    assert floor_share_along_colour(iso, extra_noise(iso, measured_noise(iso))) < 0.45


def colour_aligned_noise(rng, x, shot):
    """Noise like an RGB path tracer's: one random factor per pixel for all three channels of
    radiance *x* (``[..., 3]``), so it lies along the pixel's colour, with variance about
    ``shot`` x per channel."""
    lum = np.maximum(x.mean(-1, keepdims=True), 1e-3)
    return rng.normal(size=x.shape[:-1])[..., None] * np.sqrt(shot / lum) * x


def test_extra_noise_is_read_across_the_colour_when_the_scenes_floor_is_below_the_nominal():
    """A scene whose own floor (along each pixel's colour) is 0.7 of the nominal capture's,
    with extra sensor noise of variance 0.002 x: the extra noise is measured across the
    colour, within 20 % (the measured noise less the nominal's, the estimate before, gave
    0.63 of it here: it counts noise up to the nominal as floor)."""
    from invrender.diagnose.core import make_context
    from invrender.diagnose.effects import extra_noise, measured_noise, nominal_variance

    buf, rng = fake_buffers()
    clean = buf.composite()
    x = np.maximum(clean, 0)
    ctx0 = make_context(with_photo(buf, clean), _cfg())
    x_med = float(np.median(ctx0.base[buf.hit]))
    nominal_shot = float(nominal_variance(ctx0, np.array([x_med]))[0]) / x_med
    photo = clean + colour_aligned_noise(rng, x, 0.7 * nominal_shot) + rng.normal(size=clean.shape) * np.sqrt(0.002 * x)
    ctx = make_context(with_photo(buf, photo), _cfg())
    extra = extra_noise(ctx, measured_noise(ctx))
    assert 0.0016 < extra.variance(np.array([x_med]))[0] / x_med < 0.0023, extra


def test_noise_signature_counts_extra_noise_that_is_the_same_in_every_colour_direction():
    """Photos whose pixel-scale noise is only 1.14 times the nominal capture's (under the 25 %
    margin for the model's error and the renderer's Monte Carlo noise, which lie along each
    pixel's colour): when a third of it is a sensor's, independent per channel, the signature
    supports ``noise``; when all of it lies along the colour, as an RGB path tracer's does, it
    does not."""
    from invrender.diagnose.core import make_context
    from invrender.diagnose.effects import Noise, colour_split, nominal_variance

    buf, rng = fake_buffers()
    clean = buf.composite()
    x = np.maximum(clean, 0)
    ctx0 = make_context(with_photo(buf, clean), _cfg())
    x_med = float(np.median(ctx0.base[buf.hit]))
    nominal = float(nominal_variance(ctx0, np.array([x_med]))[0])

    mixed = make_context(with_photo(buf, clean + colour_aligned_noise(rng, x, 0.85 * nominal / x_med)
                                    + rng.normal(size=clean.shape) * np.sqrt(0.45 * nominal * x / x_med)), _cfg())
    aligned = make_context(with_photo(buf, clean + colour_aligned_noise(rng, x, 1.3 * nominal / x_med)), _cfg())
    sig_mixed, sig_aligned = Noise().signature(mixed), Noise().signature(aligned)
    for sig in (sig_mixed, sig_aligned):
        assert 1.0 < sig.score < Noise.RATIO, sig.stats
    assert sig_mixed.stats["isotropic_share"] > 0.25 and sig_mixed.supported, sig_mixed.stats
    assert sig_aligned.stats["isotropic_share"] < 0.1 and not sig_aligned.supported, sig_aligned.stats
    # a camera's noise, the same in every direction
    camera = make_context(with_photo(buf, clean + rng.normal(size=clean.shape) * np.sqrt(nominal * x / x_med)), _cfg())
    assert colour_split(camera).isotropic_share > 0.85, colour_split(camera)


def test_report_outside_a_git_checkout(tmp_path, monkeypatch):
    """An installed package has no git hash: the report says so instead of failing."""
    import invrender.diagnose.core as core

    monkeypatch.setattr(core, "git_hash", lambda: None)
    buf, _ = fake_buffers()
    rep = core.analyse(buf, tmp_path, _cfg(), quiet=True)
    assert rep["git"] is None and "not a git checkout" in (tmp_path / "report.html").read_text()


def test_where_ranks_the_region_that_holds_the_gap(tmp_path):
    """A residual confined to the silhouette band makes the band the most concentrated region."""
    from invrender.diagnose.core import analyse
    from invrender.diagnose.where import silhouette_distance

    buf, _ = fake_buffers()
    band = (silhouette_distance(buf.mask) <= 1.0)[..., None]
    buf = with_photo(buf, buf.photo + 0.2 * band)
    rep = analyse(buf, tmp_path, _cfg(), quiet=True)
    ranked = [r["name"] for r in rep["where"]["regions"]]
    band = rep["where"]["regions"][ranked.index("silhouette_band")]
    assert band["residual_share"] > 2 * band["area_share"]
    assert ranked.index("silhouette_band") < ranked.index("interior") and ranked.index("silhouette_band") <= 1


def test_the_residual_where_map_is_its_local_mean_which_finds_a_faint_patch_in_noise():
    """The ``none`` verdict's map: the per-pixel |residual| is mostly independent noise; its
    local mean inside the analysed pixels finds a faint patch the raw map scatters, keeps a
    constant residual constant up to the domain's edge, and is 0 outside it."""
    import sys

    from conftest import REPO
    from invrender.diagnose.where import local_mean

    sys.path.insert(0, str(REPO / "scripts"))
    from validate_diagnosis import top_iou

    rng = np.random.default_rng(3)
    domain = np.zeros((4, 64, 64), bool)
    domain[:, 8:56, 8:56] = True
    yy, xx = np.mgrid[:64, :64]
    patch = np.broadcast_to(np.exp(-((yy - 27) ** 2 + (xx - 31) ** 2) / (2 * 8.0 ** 2)), (4, 64, 64))
    err = np.where(domain, np.abs(1.5 * patch + rng.normal(0, 1, patch.shape)), 0.0)
    raw = np.mean([top_iou(err[v], patch[v]) for v in range(4)])
    smooth = local_mean(err, domain)
    assert np.mean([top_iou(smooth[v], patch[v]) for v in range(4)]) > raw + 0.2
    np.testing.assert_allclose(local_mean(np.full(domain.shape, 0.3), domain)[domain], 0.3, rtol=1e-6)
    assert (smooth[~domain] == 0).all()


def _exposed_copy(capture, dest, seed: int):
    """A copy of *capture* whose 16 photos each have a random exposure of up to ±0.8 stops."""
    import shutil

    from invrender.data.image_io import read_exr, write_exr

    shutil.copytree(capture, dest)
    gains = 2.0 ** np.random.default_rng(seed).uniform(-0.8, 0.8, 16)
    for i, p in enumerate(sorted((dest / "image_hdr").glob("*.exr"))):
        write_exr(p, read_exr(p) * gains[i])
    return dest


def test_diagnose_command_on_a_fitted_run(blob_material_run, blob_capture, tmp_path):
    """End to end on the tiny fitted blob: photos with strong per-view exposure are diagnosed
    as ``exposure``; every output file is written."""
    import shutil

    from invrender.cli import main

    run, _ = blob_material_run
    data = _exposed_copy(blob_capture, tmp_path / "exposed", seed=3)
    out = tmp_path / "diag"
    assert main(["diagnose", str(run), str(data), "--out", str(out), "--quiet",
                 "--effects", "exposure,white_balance,vignetting,interreflection,pose_error"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["verdict"]["effect"] == "exposure"
    assert rep["training_poses"] == "written"  # fitted without --train-cameras
    assert rep["stages"] == {"geometry": "complete", "material": "complete"}
    # a copy of the capture is another capture: the fit saw none of its photos, every view scores
    assert rep["gap"]["heldout_views"] == list(range(16)) and "cross-fitting" in rep["gap"]["scoring"]
    row = next(r for r in rep["effects"] if r["name"] == "exposure")
    assert row["gap_closed"] > 0.3 and row["heldout_psnr_after"] > row["heldout_psnr_before"] + 1.0
    # against the run's own photos, the exposure is what this copy adds to the model's error: a
    # share of the gap well above 0, read on the pixels the gap is scored on (every view's eval
    # blocks, as written in the residual maps) and on the run's held-out views alone
    own = rep["gap"]["own_capture"]
    assert own["dataset"] == str(blob_capture) and own["heldout_views"] == [0, 8]
    assert own["l1"] > own["l1_own"] and own["share"] > 0.3 and own["share_heldout"] > 0.3
    from invrender.data.image_io import read_exr_channels

    scored = [read_exr_channels(out / "residual" / f"{v:04d}.exr")["scored"] > 0.5 for v in range(16)]
    assert own["pixels"] == sum(int(m.sum()) for m in scored)
    assert own["heldout"]["pixels"] == int(scored[0].sum() + scored[8].sum())
    assert own["l1"] == pytest.approx(rep["gap"]["heldout_l1"], rel=1e-6)
    assert own["floor_l1"] == pytest.approx(rep["gap"]["floor_l1"], rel=1e-6)
    # the model's own light-resolution limit is measured beside the effects, and a light
    # shared by the views explains less of a per-view exposure than the exposure does
    lr = rep["model_limits"]["light_resolution"]
    assert lr["lobes"] == 1024 and lr["pixels_scored"] > 100 and np.isfinite(lr["l1_after"])
    assert lr["gap_closed"] < row["gap_closed"]
    # and whether the light is near (the default radii); no room explains a per-view exposure
    lp = rep["model_limits"]["light_parallax"]
    assert [r["radius"] for r in lp["radii"]] == [2.0, 4.0, 8.0] and lp["pixels_scored"] == lr["pixels_scored"]
    assert lp["best_gap_closed"] < row["gap_closed"]
    assert next(r for r in rep["effects"] if r["name"] == "interreflection").get("skipped") is None
    assert len(list((out / "where").glob("*.exr"))) == 16 and (out / "report.html").exists()
    # the camera refinement's cameras, a cameras.npz the loader reads in place of the capture's
    from invrender.data import load_dataset

    pose = next(r for r in rep["effects"] if r["name"] == "pose_error")
    assert pose["params"]["cameras_file"] == "pose_error/cameras.npz" and len(pose["params"]["cameras"]) == 16
    refined = tmp_path / "refined"
    shutil.copytree(data, refined)
    shutil.copy(out / "pose_error" / "cameras.npz", refined / "cameras.npz")
    written, corrected = load_dataset(data), load_dataset(refined)
    np.testing.assert_allclose(corrected.K, written.K, atol=1e-6)
    np.testing.assert_allclose(corrected.scale_mat, written.scale_mat)
    moved = np.linalg.norm(corrected.c2w[:, :3, 3] - written.c2w[:, :3, 3], axis=1)
    tau = np.array([c["tau_world"] for c in pose["params"]["cameras"]])
    np.testing.assert_allclose(moved, np.linalg.norm(tau, axis=1), atol=1e-6)
    # an exposure moves no camera's image by a pixel (the view's gain is profiled out of the
    # refinement; without that the cameras moved by up to 0.78 units, a quarter of their distance).
    # What they still move is the tiny model's own error, which varies with the fit (its
    # gradients add in a varying order on 2 threads): the largest move was 0.11, 0.13 and
    # 0.23 units on three fits of this fixture, at median motions under 1 px (at most 0.44 px
    # on the first two)
    motion = [c["median_motion_px"] for c in pose["params"]["cameras"]]
    assert max(motion) < 1.0 and moved.max() < 0.35, (moved.round(3), motion)


def test_shared_renders_render_once_per_camera_set_and_diagnose_as_a_fresh_render(blob_material_run, blob_capture,
                                                                                  tmp_path):
    """Captures of the object through the same cameras reuse one render of the model; the
    diagnosis with it is the one a fresh render gives; other cameras are rendered anew."""
    import shutil

    from invrender.diagnose.core import DiagnoseConfig, SharedRenders, diagnose

    run, _ = blob_material_run
    data = _exposed_copy(blob_capture, tmp_path / "exposed", seed=5)
    cfg = DiagnoseConfig(effects=("exposure", "white_balance"), parallax_radii=())
    shared = SharedRenders(run, cfg)
    own, other = shared.inputs(blob_capture), shared.inputs(data)
    assert own["layers"] is None  # neither effect needs the path-traced layers
    assert own["buffers"].radiance is other["buffers"].radiance  # rendered once
    assert not np.allclose(own["buffers"].photo, other["buffers"].photo)
    fresh = diagnose(run, data, tmp_path / "fresh", cfg, quiet=True)
    reused = diagnose(run, data, tmp_path / "reused", cfg, quiet=True, **other)
    assert reused["verdict"] == fresh["verdict"] and fresh["verdict"]["effect"] == "exposure"
    assert reused["gap"]["heldout_l1"] == pytest.approx(fresh["gap"]["heldout_l1"], rel=1e-6)
    moved = tmp_path / "moved"
    shutil.copytree(blob_capture, moved)
    cams = dict(np.load(moved / "cameras.npz"))
    cams["world_mat_0"] = cams["world_mat_0"].copy()
    cams["world_mat_0"][0, 3] += 2.0  # view 0's camera shifted: its image moves
    np.savez(moved / "cameras.npz", **cams)
    assert shared.inputs(moved)["buffers"].radiance is not other["buffers"].radiance
    # against the run's own photos: renders for other cameras cannot be compared with them (a
    # copy of the run's photos with other cameras is still its own capture: the exposed copy)
    from invrender.diagnose.core import own_capture_gap, prepare

    assert prepare(run, moved, cfg, **shared.inputs(moved)).own is None
    moved_other = tmp_path / "moved_other"
    shutil.copytree(data, moved_other)
    np.savez(moved_other / "cameras.npz", **cams)
    prep = prepare(run, moved_other, cfg, **shared.inputs(moved_other))
    assert prep.own.buffers is None and "cameras" in prep.own.reason
    assert own_capture_gap(prep.context(cfg), prep.own)["share"] is None
    assert prepare(run, blob_capture, cfg, **own).own is None  # the run's own captures: nothing to compare


def test_pixel_footprint_filters_radiance_and_keeps_the_area_sampled_coverage():
    """The footprint integrates the radiance over a Gaussian inside the object (a constant
    radiance stays constant up to the silhouette) and leaves the coverage, already an area
    sample, unchanged: the model's silhouette is not blurred a second time."""
    import dataclasses

    from scipy import ndimage

    from invrender.diagnose.buffers import pixel_filtered

    buf, _ = fake_buffers()
    out = pixel_filtered(buf, 0.5)
    np.testing.assert_array_equal(out.coverage, buf.coverage)
    inner = np.stack([ndimage.binary_erosion(c >= 1.0, iterations=3) for c in buf.coverage])
    blurred = ndimage.gaussian_filter(buf.radiance, (0, 0.5, 0.5, 0), mode="nearest")
    np.testing.assert_allclose(out.radiance[inner], blurred[inner], atol=1e-5)
    flat = dataclasses.replace(buf, radiance=np.where(buf.coverage[..., None] > 0, 0.3, 0.0).astype(np.float32))
    edge = buf.coverage > 0
    np.testing.assert_allclose(pixel_filtered(flat, 0.5).radiance[edge], 0.3, rtol=1e-5)
    assert pixel_filtered(buf, 0.0) is buf


def test_view_direction_r2_separates_camera_gains_from_view_dependent_looks():
    """Per-view values drawn at random (a camera's exposure) are not predicted by the
    direction the view sees the object from; a smooth function of that direction is."""
    from types import SimpleNamespace

    from invrender.diagnose.effects import view_direction_r2

    rng = np.random.default_rng(4)
    n = 24
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    d = np.stack([np.cos(az), np.full(n, 0.4), np.sin(az)], -1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    view_dir = np.broadcast_to(d[:, None, None, :], (n, 4, 4, 3)).astype(np.float32)
    ctx = SimpleNamespace(buf=SimpleNamespace(n_views=n, view_dir=view_dir, hit=np.ones((n, 4, 4), bool)), cache={})
    assert view_direction_r2(ctx, rng.normal(0, 0.3, n)) < 0.2
    assert view_direction_r2(ctx, 0.3 * d[:, 0] + rng.normal(0, 0.02, n)) > 0.9
    few = SimpleNamespace(buf=SimpleNamespace(n_views=6, view_dir=view_dir[:6], hit=np.ones((6, 4, 4), bool)), cache={})
    assert np.isnan(view_direction_r2(few, rng.normal(size=6)))


def test_view_direction_r2_holds_looks_that_differ_between_above_and_the_side():
    """A look that is the same from above and below but differs from the side (a bowl's
    inside) is no linear function of the view direction; the degree-2 fit predicts it, and
    random gains stay unpredicted with its 9 coefficients."""
    from types import SimpleNamespace

    from invrender.diagnose.effects import view_direction_r2
    from invrender.diagnose.effects.base import _direction_basis, _loo_r2

    rng = np.random.default_rng(5)
    n = 32
    k = np.arange(n) + 0.5
    y = 1 - 2 * k / n
    az = k * np.pi * (3 - np.sqrt(5))  # golden-angle spiral over the sphere
    d = np.stack([np.sqrt(1 - y**2) * np.cos(az), y, np.sqrt(1 - y**2) * np.sin(az)], -1)
    view_dir = np.broadcast_to(d[:, None, None, :], (n, 4, 4, 3)).astype(np.float32)
    ctx = SimpleNamespace(buf=SimpleNamespace(n_views=n, view_dir=view_dir, hit=np.ones((n, 4, 4), bool)), cache={})
    above_vs_side = 0.3 * d[:, 1] ** 2 + rng.normal(0, 0.02, n)
    assert _loo_r2(_direction_basis(d, 1), above_vs_side) < 0.2
    assert view_direction_r2(ctx, above_vs_side) > 0.8
    assert max(view_direction_r2(ctx, rng.normal(0, 0.3, n)) for _ in range(20)) < 0.3


def test_tone_curve_that_leaves_gains_following_the_viewpoint_is_not_supported():
    """A camera's response is the same in every view: photos whose brightness still follows
    the side they are taken from once the fitted curve is applied (a translucent object seen
    from its lit side) do not support a tone curve; the same curve with no such gains does."""
    import dataclasses

    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split
    from invrender.synthetic.effects import tone_curve

    buf, rng = fake_buffers(n_views=12)
    az = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    d = np.stack([np.cos(az), np.full(12, 0.3), np.sin(az)], -1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    buf = dataclasses.replace(buf, view_dir=np.broadcast_to(d[:, None, None, :], buf.view_dir.shape).astype(np.float32).copy(),
                              train=[v for v in range(12) if v % 4], held=[0, 4, 8])
    clean = buf.composite()
    side = (2.0 ** (0.3 * d[:, 0]))[:, None, None, None]

    def signature(img):
        b = with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0)))
        return LIBRARY["tone_curve"].signature(Context(b, make_split(b), 0.07, 0.003))

    camera = signature(tone_curve(clean, 1.5))
    assert camera.supported and camera.stats["per_view_stops_std_after_curve"] < 0.05, camera.stats
    look = signature(tone_curve(clean, 1.5) * side)
    assert look.score > 0.03 and not look.supported, look.stats
    assert look.stats["gain_after_curve_view_direction_r2"] > 0.5


def test_light_outside_the_silhouette_tells_a_blurred_image_from_diffusion_under_the_surface():
    """A blur of the image puts the object's light outside its silhouette, light diffusing
    under the surface does not; where the outline is blurred, a diffusion no wider than
    that blur does not support `subsurface`."""
    from scipy import ndimage

    import dataclasses

    from invrender.diagnose.effects import LIBRARY, Context, light_outside_silhouette
    from invrender.diagnose.where import make_split

    buf, rng = fake_buffers(n_views=16)
    buf = dataclasses.replace(buf, train=[v for v in range(16) if v % 4], held=[0, 4, 8, 12])
    obj = buf.coverage[..., None] * buf.radiance

    def blurred(sigma):
        o = ndimage.gaussian_filter(obj, (0, sigma, sigma, 0))
        cv = ndimage.gaussian_filter(buf.coverage, (0, sigma, sigma))
        img = o + (1 - cv[..., None]) * buf.background
        return with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0)))

    def ctx_of(b):
        return Context(b, make_split(b), 0.07, 0.003)

    for sharp in (buf, inject(buf, rng, "subsurface")):
        assert not light_outside_silhouette(ctx_of(sharp))["significant"]
    lens = ctx_of(blurred(1.0))
    spill = light_outside_silhouette(lens)
    assert spill["significant"] and spill["views_positive"] == 12 and spill["fraction"] > 0.02, spill
    assert 0.6 < spill["edge_sigma_px"] < 2.0, spill
    sig = LIBRARY["subsurface"].signature(lens)
    assert sig.score > 0.15 and not sig.supported, sig.stats
    assert LIBRARY["subsurface"].signature(ctx_of(inject(buf, rng, "subsurface"))).supported


def _degree2_shaded(n_views: int = 16):
    """Fake buffers whose diffuse shading is a degree-2 function of the normal, positive on
    the whole sphere, looked at along directions around an orbit (one per view): (buffers,
    rng, the shading as a function of a direction, the model's radiance)."""
    import dataclasses

    buf, rng = fake_buffers(n_views=n_views)
    a, b = np.array([0.3, -0.5, -0.8]), np.array([0.6, 0.7, 0.2])
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)

    def shading_of(n):
        return 0.5 + 0.3 * (n @ a) + 0.1 * (3 * (n @ b) ** 2 - 1)

    az = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    d = np.stack([np.cos(az), np.full(n_views, 0.4), np.sin(az)], -1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit = buf.hit[..., None]
    e = np.where(hit, shading_of(buf.normal)[..., None], 0.0) * np.ones(3)
    albedo = np.where(hit, np.array([0.7, 0.45, 0.3]), 0.5)
    radiance = (albedo * e).astype(np.float32)
    buf = dataclasses.replace(buf, radiance=radiance, radiance_unshadowed=radiance, diffuse=radiance,
                              albedo=albedo.astype(np.float32),
                              view_dir=np.broadcast_to(d[:, None, None, :], buf.view_dir.shape).astype(np.float32).copy())
    return buf, rng, shading_of, radiance


def _fitted_layer(buf, rng, radiance, added, layer: str, weight: np.ndarray) -> None:
    """Photos of *buf* with *weight* x *added* (``[V, H, W, 1]``) on the object are fitted
    by the diffusion extension with that weight on *layer* and no other light layer, and
    the held-out gap is closed."""
    from invrender.diagnose.core import score
    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    img = buf.composite(radiance + weight * np.where(buf.hit[..., None], added, 0.0))
    photos = with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0)))
    ctx = Context(photos, make_split(photos), 0.07, 0.003)
    ext = LIBRARY["subsurface"].extend(ctx)
    weights = ext.params["rgb_weights"]
    np.testing.assert_allclose(weights[layer], weight, atol=0.01)
    other = {"through": "behind", "behind": "through"}[layer]
    assert max(weights[other]) < 0.01 and max(weights["medium"]) < 0.01, weights
    sc = score(ctx, ext.prediction)
    assert sc["l1_after"] < 0.15 * sc["l1_before"], sc


def test_light_through_thin_parts_is_the_shading_of_the_opposite_normal():
    """The diffusion extension's ``through`` layer: the model's diffuse shading as a function
    of the normal (degree-2 spherical harmonics, fitted on the training views) evaluated at
    -n. A shading that is exactly degree 2 is recovered at -n; photos with that light added
    are fitted with the right weight, and the held-out gap is closed."""
    from invrender.diagnose.effects import Context, back_shading, diffuse_shading
    from invrender.diagnose.where import make_split

    buf, rng, shading_of, radiance = _degree2_shaded()
    e = np.where(buf.hit[..., None], shading_of(buf.normal)[..., None], 0.0) * np.ones(3)
    np.testing.assert_allclose(diffuse_shading(buf)[buf.hit], e[buf.hit], rtol=1e-5)
    back = back_shading(Context(buf, make_split(buf), 0.07, 0.003), diffuse_shading(buf))
    np.testing.assert_allclose(back[buf.hit], np.broadcast_to(shading_of(-buf.normal)[buf.hit][:, None], (buf.hit.sum(), 3)),
                               atol=1e-4)
    _fitted_layer(buf, rng, radiance, shading_of(-buf.normal)[..., None], "through", np.array([0.25, 0.2, 0.15]))


def test_light_from_behind_the_object_is_the_shading_of_the_view_direction():
    """The diffusion extension's ``behind`` layer: the same shading evaluated at the view
    direction d, the light behind the object as the camera looks through it, which brightens
    the whole object in the views that face a bright part of the sky (the full-mode `knot`
    subsurface capture: per-view gains correlate 0.84 with its mean). Photos with that light added
    are fitted with the right weight on it, not on the opposite normal's."""
    from invrender.diagnose.effects import Context, behind_shading, diffuse_shading
    from invrender.diagnose.where import make_split

    buf, rng, shading_of, radiance = _degree2_shaded()
    behind = behind_shading(Context(buf, make_split(buf), 0.07, 0.003), diffuse_shading(buf))
    np.testing.assert_allclose(behind[buf.hit], np.broadcast_to(shading_of(buf.view_dir)[buf.hit][:, None],
                                                                (buf.hit.sum(), 3)), atol=1e-4)
    _fitted_layer(buf, rng, radiance, shading_of(buf.view_dir)[..., None], "behind", np.array([0.2, 0.15, 0.12]))


def test_a_look_that_changes_with_the_viewpoint_supports_diffusion_and_not_exposure():
    """A fit to photos of a translucent object bakes the diffusion into its albedo; what
    stays is a look that depends on the side the object is seen from (light through thin
    parts). Per-view gains that a smooth function of the view direction predicts support
    ``subsurface`` (and rule out a camera's exposure); gains drawn at random per view do
    neither for subsurface, and are the exposure signature."""
    import dataclasses

    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    n = 24
    buf, rng = fake_buffers(n_views=n)
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    d = np.stack([np.cos(az), np.full(n, 0.4), np.sin(az)], -1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    buf = dataclasses.replace(buf, view_dir=np.broadcast_to(d[:, None, None, :], buf.view_dir.shape).astype(np.float32).copy(),
                              train=[v for v in range(n) if v % 8], held=list(range(0, n, 8)))
    clean = buf.composite()

    def signatures(stops):
        img = clean * (2.0 ** stops)[:, None, None, None]
        b = with_photo(buf, img + rng.normal(size=img.shape) * 0.005 * np.sqrt(img))
        ctx = Context(b, make_split(b), 0.07, 0.003)
        return LIBRARY["subsurface"].signature(ctx), LIBRARY["exposure"].signature(ctx)

    sss, exposure = signatures(0.3 * d[:, 0])
    assert sss.supported and sss.stats["view_dependent_look"] and sss.stats["gain_view_direction_r2"] > 0.9
    assert not exposure.supported
    sss, exposure = signatures(rng.normal(0, 0.3, n))
    assert not sss.stats["view_dependent_look"] and exposure.supported


def test_a_refined_fit_is_diagnosed_through_its_training_poses_and_its_held_out_views_through_the_written(tmp_path):
    """``with_fitted_poses``: a run fitted with ``--train-cameras`` is rendered, on its own
    capture, through the refined poses of its training views (the rig holds those, in
    training order); held-out views and other captures keep the written poses."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from invrender.camera.pinhole import CameraRig
    from invrender.data.viewset import ViewSet
    from invrender.diagnose.buffers import with_fitted_poses
    from invrender.variant import jit

    ns = jit()
    rng = np.random.default_rng(1)
    n, train, held = 6, [0, 1, 2, 4, 5], [3]
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = Rotation.random(n, random_state=2).as_matrix()
    c2w[:, :3, 3] = rng.normal(size=(n, 3))
    K = np.tile(np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]), (n, 1, 1))
    capture = tmp_path / "capture"
    vs = ViewSet(np.zeros((n, 4, 4, 3), np.float32), np.ones((n, 4, 4), bool), K, c2w, np.eye(4),
                 list(range(n)), [capture / f"{i}.exr" for i in range(n)], "idr", capture)
    rig = CameraRig(K[train], c2w[train], refine=True)
    omega, tau = rng.normal(scale=0.02, size=(5, 3)), rng.normal(scale=0.05, size=(5, 3))
    rig.omega, rig.tau = ns.Float(omega.astype(np.float32).ravel()), ns.Float(tau.astype(np.float32).ravel())
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"dataset": str(capture)}))
    posed = with_fitted_poses(run, vs, train, SimpleNamespace(rig=rig))
    np.testing.assert_allclose(posed.c2w[train], rig.corrected_c2w(), atol=1e-6)
    np.testing.assert_array_equal(posed.c2w[held], c2w[held])
    np.testing.assert_allclose(posed.c2w[train][:, :3, 3], c2w[train][:, :3, 3] + tau, atol=1e-6)
    assert not np.allclose(posed.c2w[train], c2w[train], atol=1e-3)
    # another capture of the object, or a run fitted without refinement: the written poses
    other = ViewSet(vs.images, vs.masks, K, c2w, np.eye(4), vs.view_ids, vs.image_paths, "idr", tmp_path / "other")
    assert with_fitted_poses(run, other, train, SimpleNamespace(rig=rig)) is other
    assert with_fitted_poses(run, vs, train, SimpleNamespace(rig=CameraRig(K[train], c2w[train]))) is vs


def test_the_fitted_capture_is_its_directory_or_a_byte_identical_copy_of_its_photos(tmp_path):
    """``is_fitted_capture`` decides which views may score an extension: a copy of the run's
    photos is still the fitted capture; photos that differ in one byte are another capture."""
    import shutil
    from types import SimpleNamespace

    from invrender.diagnose.buffers import is_fitted_capture

    fitted = tmp_path / "capture"
    (fitted / "image").mkdir(parents=True)
    for i in range(3):
        (fitted / "image" / f"{i:03d}.exr").write_bytes(bytes([i]) * 100)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"dataset": str(fitted)}))

    def views(root):
        return SimpleNamespace(root=root, image_paths=sorted((root / "image").glob("*.exr")))

    assert is_fitted_capture(run, views(fitted))
    copy = tmp_path / "copy"
    shutil.copytree(fitted, copy)
    assert is_fitted_capture(run, views(copy))
    (copy / "image" / "001.exr").write_bytes(bytes([1]) * 99 + b"x")
    assert not is_fitted_capture(run, views(copy))
    (run / "config.json").write_text(json.dumps({}))
    assert not is_fitted_capture(run, views(fitted))


def test_near_light_found_from_its_highlights_when_the_albedo_absorbed_its_diffuse_light(tmp_path):
    """A fit under one lighting bakes a near light's diffuse irradiance into the albedo and
    leaves its highlights. With only the light's specular part added to the photos, the
    extension finds the light in its direction from its highlights' mirror rays, with a
    diffuse weight near 0, and closes most of the held-out gap. (On this fixture's two
    held-out views the highlight lies in a few 8 x 8 blocks, too few for the verdict's
    significance test.) With both parts added, the answer is ``near_light``, the light in
    its place, both weights its intensity."""
    import dataclasses

    from invrender.diagnose import DiagnoseConfig
    from invrender.diagnose.core import analyse
    from invrender.diagnose.effects import Context, NearLight
    from invrender.diagnose.where import make_split

    buf, rng = fake_buffers(seed=5)
    buf = dataclasses.replace(buf, roughness=np.full_like(buf.roughness, 0.25))
    ctx = Context(buf, make_split(buf), 0.0, 0.0)
    pos, intensity = np.array([0.8, -0.7, -1.05]), 0.6
    diffuse, specular = np.zeros_like(buf.radiance), np.zeros_like(buf.radiance)
    diffuse[buf.hit], specular[buf.hit] = NearLight()._shading(ctx, pos, buf.hit)
    cfg = DiagnoseConfig(effects=("near_light", "exposure", "white_balance", "vignetting", "noise"), pixel_filter_sigma=0.0)
    for name, added in (("specular", 3 * specular), ("both", diffuse + specular)):
        img = buf.composite(buf.radiance + intensity * added)
        img = img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0))
        rep = analyse(with_photo(buf, img), tmp_path / name, cfg, quiet=True)
        row = next(r for r in rep["effects"] if r["name"] == "near_light")
        assert row["supported"] and row["gap_closed"] > 0.5, (name, row)
        found = np.array(row["params"]["position_norm"])
        angle = np.degrees(np.arccos(found @ pos / np.linalg.norm(found) / np.linalg.norm(pos)))
        assert angle < 10, (name, found)
        w_specular, w_diffuse = np.mean(row["params"]["intensity_rgb"]), np.mean(row["params"]["diffuse_intensity_rgb"])
        if name == "specular":
            assert w_diffuse < 0.02 * w_specular, row["params"]
        else:
            assert rep["verdict"]["effect"] == "near_light", rep["verdict"]
            assert np.linalg.norm(found - pos) < 0.15, found
            assert w_specular == pytest.approx(intensity, rel=0.15) and w_diffuse == pytest.approx(intensity, rel=0.15)


def test_l1_lstsq_keeps_every_nonneg_column_at_or_above_zero():
    """Two columns held non-negative whose unconstrained fits are both negative: both end at
    0 (clipping one and refitting must not leave the other negative), and the free column
    takes the least-absolute-deviations fit of what is left (within IRLS's convergence of
    the exact one-column solution)."""
    from invrender.diagnose.effects import l1_lstsq

    rng = np.random.default_rng(3)
    a, b = rng.uniform(0.5, 1.0, 500), rng.uniform(0.0, 1.0, 500)
    c = 0.7 * b + 0.3 * rng.uniform(0.0, 1.0, 500)
    y = 2.0 * a - 0.4 * b - 0.4 * c + rng.normal(size=500) * 1e-3
    A = np.stack([a, b, c], -1)
    free = np.linalg.lstsq(A, y, rcond=None)[0]
    assert free[1] < 0 and free[2] < 0
    x = l1_lstsq(A, y, nonneg=(1, 2))
    assert x[1] >= 0 and x[2] >= 0
    assert x[1] == 0 and x[2] == 0
    g = l1_lstsq(a[:, None], y)[0]  # exact (a weighted median); the clipped fit is IRLS
    assert x[0] == pytest.approx(g, rel=1e-2)
    assert np.abs(x[0] * a - y).mean() <= np.abs(g * a - y).mean() * (1 + 1e-3)


def test_l1_fits_reach_the_lp_optimum_and_never_lose_to_their_start():
    """Against the exact least-absolute-deviations solution (a linear programme): the
    one-column gain of `l1_gain` (the near light's baseline) is exact; a near light's
    three-column fit (gain, diffuse, specular, the
    last two non-negative) on residuals with a few very large values, as a polished metal's
    highlights leave them, reaches the optimum with the near light's final reweightings and
    started from the plain gain is never worse than it, even after few reweightings (from
    the least-squares start 4 reweightings end above the plain gain's L1: the bug this
    guards against)."""
    from scipy.optimize import linprog

    from invrender.diagnose.effects import l1_lstsq
    from invrender.diagnose.effects.base import l1_gain
    from invrender.diagnose.effects.transport import FINAL_IRLS_ITERS, SEARCH_IRLS_ITERS

    rng = np.random.default_rng(0)
    n = 3000
    obj, diffuse = rng.uniform(0.05, 1.0, n), rng.uniform(0.0, 0.3, n)
    specular = np.where(rng.uniform(size=n) < 0.01, rng.exponential(50.0, n), 0.0)
    y = (0.9 * obj + rng.standard_t(1.5, n) * 0.05 * obj
         + np.where(rng.uniform(size=n) < 0.01, rng.exponential(5.0, n), 0.0))
    A = np.stack([obj, diffuse, specular], -1)

    def lad(A, lower):  # min sum(u + v) s.t. A x + u - v = y
        m = A.shape[1]
        lp = linprog(np.r_[np.zeros(m), np.ones(2 * n)], A_eq=np.hstack([A, np.eye(n), -np.eye(n)]), b_eq=y,
                     bounds=[(lo, None) for lo in lower] + [(0, None)] * (2 * n), method="highs")
        assert lp.status == 0, lp.message
        return lp.x[:m], lp.fun / n

    def err(x, A=A):
        return float(np.abs(A @ x - y).mean())

    g = np.array([l1_gain(obj, y)])  # the plain gain, exact, as the near light's baseline
    e_gain = err(g, obj[:, None])
    assert e_gain == pytest.approx(lad(obj[:, None], [None])[1], rel=1e-9)
    _, e_opt = lad(A, [None, 0.0, 0.0])
    x0 = np.array([g[0], 0.0, 0.0])
    assert err(l1_lstsq(A, y, iters=SEARCH_IRLS_ITERS, nonneg=(1, 2))) > e_gain  # the unwarmed fit loses
    for iters in (1, SEARCH_IRLS_ITERS):
        assert err(l1_lstsq(A, y, iters=iters, nonneg=(1, 2), x0=x0)) <= e_gain
    x = l1_lstsq(A, y, iters=FINAL_IRLS_ITERS, nonneg=(1, 2), x0=x0)
    assert x[1] >= 0 and x[2] >= 0
    assert err(x) <= e_opt * (1 + 1e-4), (err(x) / e_opt - 1)


def _highlight_buffers(seed: int = 7):
    """:func:`fake_buffers` with a highlight per view (an isotropic blob in the specular
    layer) and the change an anisotropic lobe would make to it about three axes: the blob
    stretched along x, along y or along the diagonal, with its energy kept."""
    import dataclasses

    buf, rng = fake_buffers(seed=seed)
    n, size = buf.n_views, buf.radiance.shape[1]
    yy, xx = np.mgrid[0:size, 0:size] + 0.5

    def blob(cx, cy, sx, sy, rot=0.0):
        u = np.cos(rot) * (xx - cx) + np.sin(rot) * (yy - cy)
        w = -np.sin(rot) * (xx - cx) + np.cos(rot) * (yy - cy)
        return np.exp(-0.5 * ((u / sx) ** 2 + (w / sy) ** 2)) * 9.0 / (sx * sy)

    spec = np.zeros_like(buf.radiance)
    change = np.zeros((3, *buf.radiance.shape), np.float32)
    for v in range(n):
        cx, cy = size / 2 + rng.uniform(-6, 6), size / 2 + rng.uniform(-6, 6)
        iso = 0.25 * blob(cx, cy, 3.0, 3.0)
        spec[v] = iso[..., None]
        for i, rot in enumerate((0.0, np.pi / 2, np.pi / 4)):
            change[i, v] = (0.25 * blob(cx, cy, 6.0, 1.5, rot) - iso)[..., None]
    hit = buf.hit[..., None]
    spec, change = spec * hit, change * hit
    radiance = buf.radiance + spec
    return dataclasses.replace(buf, radiance=radiance, radiance_unshadowed=radiance, specular=spec,
                               anisotropic_change=change, anisotropic_axes=np.eye(3)), rng


def test_anisotropy_is_found_from_reshaped_highlights_and_not_from_a_brighter_one(tmp_path):
    """Photos whose highlights are stretched about the second axis answer ``anisotropy``, with
    that axis and a weight near the true one; photos whose highlights are only brighter (a
    specular level the fit got wrong) do not."""
    from invrender.diagnose import DiagnoseConfig
    from invrender.diagnose.core import analyse

    buf, rng = _highlight_buffers()
    cfg = DiagnoseConfig(effects=("anisotropy", "exposure", "white_balance", "vignetting", "noise", "defocus"),
                         pixel_filter_sigma=0.0)
    for name, radiance in (("stretched", buf.radiance + 0.9 * buf.anisotropic_change[1]),
                           ("brighter", buf.radiance + 0.6 * buf.specular)):
        img = buf.composite(radiance)
        img = img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0))
        rep = analyse(with_photo(buf, img), tmp_path / name, cfg, quiet=True)
        row = next(r for r in rep["effects"] if r["name"] == "anisotropy")
        if name == "stretched":
            assert rep["verdict"]["effect"] == "anisotropy", rep["verdict"]
            assert row["params"]["axis_world"] == [0.0, 1.0, 0.0]
            assert row["params"]["weight"] == pytest.approx(0.9, rel=0.1)
            assert row["gap_closed"] > 0.6
        else:
            assert not row["supported"], row["signature_stats"]
            assert rep["verdict"]["effect"] != "anisotropy"


def test_none_confidence_counts_supported_candidates_only():
    """The verdict's confidence in ``none``: an unsupported extension that closes a lot is
    no candidate and does not lower it; a supported one that comes near the bar does."""
    from invrender.diagnose.core import DiagnoseConfig, verdict

    cfg = DiagnoseConfig()

    def row(name, gap, supported, shrink=1.0, se=0.1):
        return {"name": name, "gap_closed": gap, "supported": supported, "shrink": shrink, "shrink_se": se,
                "beyond_scale_gap_closed": gap, "beyond_scale_shrink": shrink, "beyond_scale_se": se}

    clean = verdict([row("noise", 0.17, False), row("pose_error", 0.02, False)], cfg)
    assert clean["effect"] == "none" and clean["confidence"] == pytest.approx(1.0)
    near = verdict([row("noise", 0.17, False), row("defocus", 0.015, True)], cfg)
    assert near["effect"] == "none" and near["confidence"] == pytest.approx(1 - 0.015 / cfg.min_gap_closed)
    insignificant = verdict([row("defocus", 0.05, True, shrink=0.1, se=0.1)], cfg)
    assert insignificant["effect"] == "none" and insignificant["confidence"] == 0.0
    found = verdict([row("defocus", 0.3, True), row("noise", 0.4, False)], cfg)
    assert found["effect"] == "defocus"


def test_none_verdict_names_a_global_gain():
    """A ``none`` verdict whose scale refit alone closes the verdict's bar of the gap says so
    (``global_gain``: the gain, in stops, and what it closes), leaving the effect and its
    confidence as they were; an effect's verdict and a gain under the bar are left alone."""
    from invrender.diagnose.core import DiagnoseConfig, verdict

    cfg = DiagnoseConfig()

    def row(name, gap, supported):
        return {"name": name, "gap_closed": gap, "supported": supported, "shrink": 1.0, "shrink_se": 0.1,
                "beyond_scale_gap_closed": gap, "beyond_scale_shrink": 1.0, "beyond_scale_se": 0.1}

    rows = [row("tone_curve", 0.48, False), row("exposure", 0.5, False)]
    plain = verdict(rows, cfg)
    brighter = verdict(rows, cfg, {"gap_closed": 0.48, "rgb_gain": [2.26, 2.35, 2.5]})
    assert plain["effect"] == brighter["effect"] == "none" and "global_gain" not in plain
    assert brighter["confidence"] == plain["confidence"]
    g = brighter["global_gain"]
    assert g["gap_closed"] == 0.48 and g["stops"] == pytest.approx(np.log2([2.26, 2.35, 2.5]).mean())
    assert g["channel_spread_stops"] == pytest.approx(np.log2(2.5) - g["stops"])
    assert "brighter overall" in brighter["reason"] and "0.48" in brighter["reason"]
    darker = verdict(rows, cfg, {"gap_closed": 0.3, "rgb_gain": [0.5, 0.5, 0.5]})
    assert "darker overall" in darker["reason"] and darker["global_gain"]["stops"] == pytest.approx(-1.0)
    assert "global_gain" not in verdict(rows, cfg, {"gap_closed": 0.01, "rgb_gain": [1.02, 1.0, 1.0]})
    found = verdict([row("defocus", 0.3, True)], cfg, {"gap_closed": 0.1, "rgb_gain": [1.2, 1.2, 1.2]})
    assert found["effect"] == "defocus" and "global_gain" not in found


def test_none_verdict_is_weighed_by_what_the_captures_add_to_the_models_error():
    """A ``none`` verdict's confidence is multiplied by 1 - the share of the gap the captures
    add to the model's error on the run's own photos (``gap.own_capture``): captures that
    add nothing keep it, captures that add most of their gap with no effect explaining it
    lose it. An effect's verdict and reports without the comparison are left alone."""
    from invrender.diagnose.core import DiagnoseConfig, verdict

    cfg = DiagnoseConfig()
    rows = [{"name": "noise", "gap_closed": 0.17, "supported": False, "shrink": 1.0, "shrink_se": 0.1,
             "beyond_scale_gap_closed": None, "beyond_scale_shrink": None, "beyond_scale_se": None}]
    plain = verdict(rows, cfg)
    assert plain["confidence"] == pytest.approx(1.0) and "own_capture_share" not in plain
    same = verdict(rows, cfg, own={"share": -0.014})
    assert same["confidence"] == pytest.approx(1.0) and "model's own error" in same["reason"]
    differs = verdict(rows, cfg, own={"share": 0.72})
    assert differs["effect"] == "none" and differs["confidence"] == pytest.approx(0.28)
    assert differs["own_capture_share"] == 0.72 and "add 0.72 of the gap" in differs["reason"]
    assert verdict(rows, cfg, own={"share": None, "reason": "gone"})["confidence"] == pytest.approx(1.0)
    found = {**rows[0], "name": "exposure", "supported": True, "gap_closed": 0.5, "beyond_scale_gap_closed": 0.3,
             "beyond_scale_shrink": 1.0, "beyond_scale_se": 0.1}
    assert verdict([found], cfg, own={"share": 0.6}) == verdict([found], cfg)


def _baked_interreflection_buffers(baked: float, indirect: bool = True, seed: int = 3):
    """Fake views of a two-colour disc lit by one light, whose photos have indirect light
    I = r x D on top of the direct D (*indirect*; else none), r a smooth bump on the surface
    (up to 0.5). The model is a fit that baked the fraction *baked* (in log) of the gain
    1 + r into its albedo; its path-traced layers are its own direct light and that light
    times 1 + r, with Monte Carlo noise."""
    import dataclasses

    from invrender.diagnose.pathtraced import PathTracedLayers

    buf, rng = fake_buffers(seed=seed)
    p = buf.p_norm
    two_colours = (np.sin(p[..., 0] * 40.0) > 0)[..., None]
    rho = np.where(two_colours, [0.7, 0.3, 0.15], [0.15, 0.35, 0.7]).astype(np.float32)
    r = 0.5 * np.exp(-((p[..., 0] - 0.12) ** 2 + (p[..., 1] + 0.08) ** 2) / (2 * 0.1**2))
    irradiance = (buf.radiance.mean(-1) / 0.5)[..., None]  # the fixture's shading over its albedo
    rho_fit = rho * ((1 + r) ** baked)[..., None]
    hit = buf.hit[..., None]
    radiance = (rho_fit * irradiance * hit).astype(np.float32)
    model = dataclasses.replace(buf, albedo=rho_fit.astype(np.float32), radiance=radiance,
                                radiance_unshadowed=radiance, diffuse=radiance)
    photo_obj = rho * irradiance * (1 + r * indirect)[..., None] * hit
    img = model.composite(photo_obj)
    img = img + rng.normal(size=img.shape) * 0.005 * np.sqrt(np.maximum(img, 0))
    direct = model.coverage[..., None] * radiance
    full = direct * (1 + r)[..., None] + rng.normal(size=direct.shape) * 0.01 * direct
    layers = PathTracedLayers(list(range(buf.n_views)), direct.astype(np.float32), full.astype(np.float32), 0.0)
    return with_photo(model, img), layers, r


def test_interreflection_the_fit_baked_into_its_albedo_is_the_verdict_without_a_held_out_shrink(tmp_path):
    """A fit under one lighting reproduces diffuse indirect light in every view with a
    brighter albedo, rho' = rho (1 + I / D), so no held-out residual is left to explain.
    The albedo then rises within each material with the model's own indirect gain at slope
    1: the verdict is ``interreflection``, marked absorbed, with half confidence at most,
    and its map is the predicted indirect light. A fit that baked none of it leaves it in
    the held-out residual, where the extension finds it, not absorbed. Clean photos fitted
    with the true albedo (slope 0), or with an albedo that follows a third of the indirect
    gain (slope 0.35, under the bar of 1/2), answer ``none``."""
    from invrender.data.image_io import read_exr
    from invrender.diagnose import DiagnoseConfig
    from invrender.diagnose.core import analyse

    cfg = DiagnoseConfig(effects=("interreflection", "exposure", "white_balance", "vignetting"), pixel_filter_sigma=0.0)
    for baked, indirect, expected, absorbed in ((1.0, True, "interreflection", True), (0.0, True, "interreflection", False),
                                                (0.0, False, "none", False), (0.35, False, "none", False)):
        buf, layers, r = _baked_interreflection_buffers(baked, indirect)
        out = tmp_path / f"b{baked}-{indirect}"
        rep = analyse(buf, out, cfg, layers=layers, quiet=True)
        row = next(e for e in rep["effects"] if e["name"] == "interreflection")
        slope = row["signature_stats"]["albedo_follows_indirect_gain"]["slope"]
        assert slope == pytest.approx(baked, abs=0.1), (baked, row["signature_stats"])
        assert rep["verdict"]["effect"] == expected, (baked, indirect, rep["verdict"], row["absorbed"])
        assert bool(rep["verdict"].get("absorbed")) == absorbed, rep["verdict"]
        if absorbed:
            assert 0 < rep["verdict"]["confidence"] <= 0.5
            assert abs(rep["verdict"]["gap_closed"]) < 0.1  # nothing left in the held-out views to close
            assert rep["where"]["map_source"].startswith("interreflection: the change the model predicts")
            where = read_exr(out / "where" / "0000.exr", names=("Y",))[..., 0]
            assert top_iou(where, np.where(buf.hit[0], r[0], 0.0)) > 0.8


def _baked_albedo_buffers(fitted_albedo, seed: int = 4, ambient_occlusion=None):
    """Fake views of a two-colour bumpy disc whose model is lit by a distant light
    (irradiance E_env, a function of the normal), with the albedo ``[V, H, W, 3]`` that
    *fitted_albedo(rho, n, p, e_env)* makes of the true one as a fit would have left it
    (*ambient_occlusion(n, p, e_env)*: the model's, default none)."""
    import dataclasses

    buf, rng = fake_buffers(seed=seed)
    p = buf.p_norm
    bump = np.stack([np.sin(p[..., 0] * 31.0 + 1.0), np.cos(p[..., 1] * 27.0), np.zeros_like(p[..., 0])], -1)
    n = buf.normal + 0.6 * bump * buf.hit[..., None]
    n = (n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)).astype(np.float32)
    two_colours = (np.sin(p[..., 0] * 40.0) > 0)[..., None]
    rho = np.where(two_colours, [0.7, 0.3, 0.15], [0.15, 0.35, 0.7])
    e_env = 0.6 + 0.3 * n @ np.array([0.3, -0.5, -0.8])
    fitted = fitted_albedo(rho, n, p, e_env)
    alb = (fitted * (1 + 0.03 * rng.normal(size=fitted.shape[:-1]))[..., None]).astype(np.float32)
    hit = buf.hit[..., None]
    radiance = (alb * e_env[..., None] * hit).astype(np.float32)
    ao = buf.ambient_occlusion if ambient_occlusion is None else ambient_occlusion(n, p, e_env).astype(np.float32)
    model = dataclasses.replace(buf, normal=n, albedo=alb, radiance=radiance, radiance_unshadowed=radiance,
                                diffuse=radiance, ambient_occlusion=ao)
    return with_photo(model, model.composite())


def _baked_near_light_buffers(albedo_gain, seed: int = 4):
    """:func:`_baked_albedo_buffers` with an albedo rho x *albedo_gain* (``[V, H, W]``, from
    the buffers' normals and hit points)."""
    return _baked_albedo_buffers(lambda rho, n, p, e: rho * albedo_gain(n, p, e)[..., None], seed)


NEAR = np.array([0.12, -0.08, -0.3])
"""Where the fake near light is (the fake disc faces -z; normalised units)."""


def _near_gain(n, p, e_env, k, pos=NEAR):
    """1 + k E_near / E_env: the albedo gain of a near light at *pos* baked into it (E_near
    over its median on the lit surface, so k is the light's typical share)."""
    to_l = pos - p
    d2 = (to_l**2).sum(-1)
    e_near = np.maximum((n * to_l).sum(-1) / np.sqrt(d2), 0.0) / d2
    return 1 + k * e_near / np.median(e_near[e_near > 0]) / e_env


def test_a_near_light_the_fit_baked_into_its_albedo_is_found_beyond_a_distant_lights_error():
    """A fit under one lighting takes a near light's diffuse part into its albedo,
    rho' = rho (1 + k E_near / E_env). Within each material the albedo then follows that gain
    beyond what a distant light explains (log E_env and the normal's spherical harmonics
    held fixed): supported for the light's own position, at any k. Not supported for an
    albedo that owes nothing to the light, for one that a distant light's error shaped (a
    function of the normal), nor for the baked albedo tested against a far light, whose gain
    is a function of the normal."""
    from invrender.diagnose.core import make_context
    from invrender.diagnose.effects import NearLight

    light = NearLight()
    cases = {
        "baked": (lambda n, p, e: _near_gain(n, p, e, 1.0), NEAR, True),
        "baked, weak": (lambda n, p, e: _near_gain(n, p, e, 0.2), NEAR, True),
        "clean": (lambda n, p, e: np.ones(n.shape[:-1]), NEAR, False),
        "distant light's error": (lambda n, p, e: np.exp(0.4 * n[..., 0] - 0.3 * n[..., 1] ** 2) / e**0.3, NEAR, False),
        "baked, tested far away": (lambda n, p, e: _near_gain(n, p, e, 1.0), np.array([20.0, -15.0, -30.0]), False),
    }
    for name, (gain, pos, expected) in cases.items():
        ctx = make_context(_baked_near_light_buffers(gain))
        absorbed, baked = light.absorbed_evidence(ctx, pos)
        assert absorbed["supported"] == expected, (name, baked)
        if expected:
            assert baked["correlation"] > 0.8 and baked["slope"] > 0, (name, baked)
        else:
            assert baked["correlation"] < 0.4, (name, baked)


def test_tone_curve_extension_is_a_gain_where_the_curve_explains_nothing_beyond_one():
    """The tone curve's extension is fitted on the training pixels: on photos that a curve
    changed, the curve is applied; on photos that differ from the model by a grey gain and
    strong noise alone (a fit that absorbed a curve's mean), the curve, fitted in log
    radiance where the noise biases the darks, explains the pixels worse than one gain (here
    by about 1 %, as on the own-fit `bowl` tone curve 0.5x), and the extension's mean is that
    gain."""
    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    buf, rng = fake_buffers()
    tone = LIBRARY["tone_curve"]
    curved = inject(buf, rng, "tone_curve")
    ext = tone.extend(Context(curved, make_split(curved), 0.07, 0.003))
    assert ext.params["curve_applied"] and ext.params["gain_instead"] is None
    img = buf.composite(buf.radiance * 1.1)
    noisy = with_photo(buf, img + rng.normal(size=img.shape) * 0.1 * np.sqrt(np.maximum(img, 0)))
    ctx = Context(noisy, make_split(noisy), 0.07, 0.003)
    ext = tone.extend(ctx)
    assert not ext.params["curve_applied"], ext.params
    g = ext.params["gain_instead"]
    assert g == pytest.approx(1.1, abs=0.03)
    np.testing.assert_allclose(ext.prediction, ctx.image(ctx.cov * g * noisy.radiance), rtol=1e-6)


def _response(x, s):
    """The response (1 + s) x / (1 + s x): compressive for s > 0, expansive for -1 < s < 0."""
    return (1 + s) * x / (1 + s * x)


def test_a_response_curve_the_fit_baked_into_its_albedo_changes_its_contrast_with_the_light():
    """Under one lighting a fit takes a camera response f into its albedo, rho' = f(rho E) / E,
    leaving no residual. The contrast between materials and between channels then depends on
    the irradiance: a compressive curve flattens it where E is high (beta < 0), an expansive
    one steepens it (beta > 0), both by more than 2 standard errors. It stays near 0 for a
    clean albedo, for one that a distant light's error shaped, grey or coloured (it
    multiplies every material and channel alike), and for interreflection baked in (it
    raises a bright material more in the cavities, which lie where E is low; held fixed).
    An albedo texture that desaturates along a gradient across the object which the light
    shares is left out by taking every cell about its neighbourhood (``CONTRAST_RADIUS``):
    about its material's mean over the whole object it reads as a strong curve (a clean
    own-fit `statue`'s soft checker reads -0.29 that way, docs/benchmarks.md)."""
    import invrender.diagnose.effects.baked as baked_mod
    import invrender.diagnose.effects.camera as camera
    from invrender.diagnose.core import make_context
    from invrender.diagnose.effects import ToneCurve

    def supported(baked):  # the absorbed evidence's rule (ToneCurve.signature)
        return -baked["beta"] > camera.TONE_CONTRAST_BAR + baked_mod.BAKED_SIGNIFICANCE * baked["beta_se"]

    def cavity(n, p, e):
        """1 - AO: mostly where the light does not reach, partly the shape's own (were it a
        function of E alone, no regression could tell its interreflection from a curve)."""
        return 0.7 * np.clip(1.6 * (0.9 - e), 0.0, 0.9) + 0.27 * (0.5 + 0.5 * np.sin(p[..., 1] * 23.0 + 0.5))

    cases = {
        "compressive": (lambda rho, n, p, e: _response(rho * e[..., None], 0.75) / e[..., None], None, -1),
        "expansive": (lambda rho, n, p, e: _response(rho * e[..., None], -0.4) / e[..., None], None, +1),
        "clean": (lambda rho, n, p, e: rho, None, 0),
        "distant light's error": (lambda rho, n, p, e: rho * (np.exp(0.4 * n[..., 0] - 0.3 * n[..., 1] ** 2)
                                                                / e**0.3)[..., None], None, 0),
        "coloured light's error": (lambda rho, n, p, e: rho * np.exp(0.3 * n[..., :1] * [1.0, 0.0, -1.0]
                                                                     - 0.2 * e[..., None] * [0.0, 1.0, 1.0]), None, 0),
        "interreflection": (lambda rho, n, p, e: rho * (1 + 0.8 * rho * cavity(n, p, e)[..., None]),
                            lambda n, p, e: 1.0 - cavity(n, p, e), 0),
    }
    for name, (albedo, ao, sign) in cases.items():
        baked = ToneCurve.baked_contrast(make_context(_baked_albedo_buffers(albedo, ambient_occlusion=ao)))
        if sign:
            assert sign * baked["beta"] > 0.03 + 2 * baked["beta_se"], (name, baked)
        else:
            assert abs(baked["beta"]) < 0.03, (name, baked)
        assert supported(baked) == (sign < 0), (name, baked)

    def along_the_light(rho, n, p, e):
        """Contrast falling by 30 % per unit of a gradient across the disc (its rim at 1) that
        the irradiance also rises along."""
        grey = np.sqrt(np.array([0.7, 0.3, 0.15]) * np.array([0.15, 0.35, 0.7]))
        gradient = (0.3 * p[..., 0] - 0.5 * p[..., 1]) / 0.36
        return grey * (rho / grey) ** (1 - 0.3 * gradient)[..., None]

    buffers = _baked_albedo_buffers(along_the_light)
    baked = ToneCurve.baked_contrast(make_context(buffers))
    assert not supported(baked) and abs(baked["beta"]) < 0.05, baked
    radius = camera.CONTRAST_RADIUS
    try:
        camera.CONTRAST_RADIUS = 1e3  # every cell about its material's mean
        whole = ToneCurve.baked_contrast(make_context(buffers))
    finally:
        camera.CONTRAST_RADIUS = radius
    assert supported(whole) and whole["beta"] < -0.2, whole


def test_a_response_curve_the_fit_baked_into_its_albedo_is_the_verdict_where_nothing_is_left(tmp_path):
    """Photos the model reproduces exactly, its albedo a compressive response baked in:
    no effect closes any held-out gap, and the verdict is the absorbed ``tone_curve``, its map
    the curve's change at the model's radiance (largest where the model is brightest); the
    same buffers with the true albedo answer ``none``."""
    from invrender.data.image_io import read_exr
    from invrender.diagnose.core import analyse
    from invrender.diagnose.where import luminance

    def compressive(rho, n, p, e):
        return _response(rho * e[..., None], 0.75) / e[..., None]

    buf = _baked_albedo_buffers(compressive)
    rep = analyse(buf, tmp_path / "curve", _cfg(), quiet=True)
    v = rep["verdict"]
    assert v["effect"] == "tone_curve" and v["absorbed"] and 0 < v["confidence"] <= 0.5, v
    assert "absorbed" in rep["where"]["map_source"], rep["where"]["map_source"]
    row = next(r for r in rep["effects"] if r["name"] == "tone_curve")
    s = row["params"]["absorbed_curve_s"]  # the curve's strength, from the contrast's slope
    assert s == pytest.approx(0.75, abs=0.15), row["params"]
    where = read_exr(tmp_path / "curve" / "where" / "0001.exr", ("Y",))[..., 0]
    r, inside = buf.radiance[1], buf.coverage[1] >= 1
    np.testing.assert_allclose(where[inside], luminance(r - r / (1 + s - s * r))[inside], rtol=1e-4)  # f(x) - x at r = f(x)
    rep = analyse(_baked_albedo_buffers(lambda rho, n, p, e: rho), tmp_path / "clean", _cfg(), quiet=True)
    assert rep["verdict"]["effect"] == "none", rep["verdict"]


def test_a_response_curve_the_fit_absorbed_in_part_is_mapped_whole(tmp_path):
    """A fit under one lighting takes part of a camera response into its albedo, and the
    photos keep the rest: the extension closes the held-out gap (the verdict is not an
    absorbed one), but its change of the image is only the rest. The map of where the
    effect lies adds the part the albedo shows (validation, full mode, `knot` tone curve 1x:
    top-10 % IoU 0.78 against 0.09 for the extension's change alone). On this disc the curve's
    change is flat about its peak, so the test compares correlations, not the top 10 %."""
    import dataclasses

    from invrender.data.image_io import read_exr
    from invrender.diagnose.core import analyse

    def compressive(rho, n, p, e):
        return _response(rho * e[..., None], 0.75) / e[..., None]

    model = _baked_albedo_buffers(compressive)
    clean = _baked_albedo_buffers(lambda rho, n, p, e: rho)  # the true albedo: photos without the curve
    rest = dataclasses.replace(model, radiance=_response(model.radiance, 0.5).astype(np.float32))
    buf = with_photo(model, rest.composite())
    rep = analyse(buf, tmp_path / "curve", _cfg(), quiet=True)
    v = rep["verdict"]
    assert v["effect"] == "tone_curve" and not v.get("absorbed") and v["gap_closed"] > 0.5, v
    row = next(r for r in rep["effects"] if r["name"] == "tone_curve")
    assert row["params"]["absorbed_curve_s"] == pytest.approx(0.75, abs=0.2), row["params"]
    assert "absorbed" in rep["where"]["map_source"], rep["where"]["map_source"]
    for vid in rep["gap"]["heldout_views"]:
        k = buf.view_ids.index(vid)
        where = read_exr(tmp_path / "curve" / "where" / f"{vid:04d}.exr", ("Y",))[..., 0]
        inside = buf.coverage[k] >= 1
        whole = np.abs(buf.photo[k] - clean.photo[k]).mean(-1)[inside]  # what the curve changed
        left = np.abs(buf.photo[k] - model.photo[k]).mean(-1)[inside]  # what the fit left of it
        c_where, c_left = np.corrcoef(where[inside], whole)[0, 1], np.corrcoef(left, whole)[0, 1]
        print(f"view {vid}: the map's correlation with the curve's whole change {c_where:.2f}, the part left's {c_left:.2f}")
        assert c_where > 0.75 and c_where > c_left + 0.15


def test_an_absorbed_effect_is_the_verdict_only_where_no_effect_closes_the_held_out_gap():
    """The verdict's order: an effect that closes the held-out gap wins over evidence that
    the fit absorbed another; absorbed evidence below its bar is no verdict."""
    from invrender.diagnose.core import DiagnoseConfig, verdict

    cfg = DiagnoseConfig()

    def row(name, gap, supported, absorbed=None):
        return {"name": name, "gap_closed": gap, "supported": supported, "shrink": 1.0, "shrink_se": 0.1,
                "beyond_scale_gap_closed": gap, "beyond_scale_shrink": 1.0, "beyond_scale_se": 0.1,
                "absorbed": absorbed}

    def evidence(value, se=0.05):
        return {"supported": value > 0.5 + 2 * se, "value": value, "se": se, "bar": 0.5, "reason": "baked"}

    assert verdict([row("interreflection", 0.0, False, evidence(0.95)), row("defocus", 0.3, True)], cfg)["effect"] == "defocus"
    absorbed = verdict([row("interreflection", -0.01, False, evidence(0.95)), row("defocus", 0.01, True)], cfg)
    assert absorbed["effect"] == "interreflection" and absorbed["absorbed"]
    assert absorbed["confidence"] == pytest.approx(0.5 * 0.45 / 0.5) and absorbed["gap_closed"] == -0.01
    assert verdict([row("interreflection", 0.0, False, evidence(0.55))], cfg)["effect"] == "none"


def _fake_light_probe(buf, n_lobes: int = 64, per_view: int = 300, seed: int = 0):
    """A :class:`LightProbe` of the fake disc: each sampled interior pixel's response to each
    lobe of a Fibonacci basis, a diffuse clamped cosine times the albedo plus a glossy lobe
    about the mirror direction (the shape, not the closed form, of what the renderer gives)."""
    from invrender.diagnose.buffers import LightProbe, probe_basis

    rng = np.random.default_rng(seed)
    basis = probe_basis(n_lobes)
    pixels = []
    for v in range(buf.n_views):
        flat = np.flatnonzero(((buf.coverage[v] >= 1.0) & buf.hit[v]).reshape(-1))
        pix = np.sort(rng.choice(flat, size=min(per_view, len(flat)), replace=False))
        pixels.append(np.stack([np.full(len(pix), v), pix // buf.coverage.shape[2], pix % buf.coverage.shape[2]], -1))
    pixels = np.concatenate(pixels)
    v, y, x = pixels.T
    n = buf.normal[v, y, x]
    wi = -buf.view_dir[v, y, x]
    mirror = 2.0 * (n * wi).sum(-1, keepdims=True) * n - wi
    cos = np.clip(n @ basis.axis.T, 0.0, None)  # [n, J]
    glossy = np.exp(40.0 * (mirror @ basis.axis.T - 1.0))
    response = 0.05 * cos[..., None] * buf.albedo[v, y, x][:, None, :] + 0.08 * glossy[..., None]
    return LightProbe(pixels, response.astype(np.float32), basis)


def test_a_light_finer_than_the_fitted_lobes_is_the_models_own_limit_and_not_a_per_view_change():
    """The light-resolution limit: photos that differ from the model by light the fitted
    lobes lacked (a few basis lobes brighter, every view alike) are explained on the held-out
    views by the refitted finer light and not by a gain; a per-view exposure, which no light
    shared by the views predicts, is not; and the report carries it outside the verdict."""
    import dataclasses

    from invrender.diagnose.core import make_context
    from invrender.diagnose.limits import light_resolution

    buf, rng = fake_buffers(offsets=RIG_OFFSETS)
    buf = dataclasses.replace(buf, light_probe=_fake_light_probe(buf))
    probe = buf.light_probe
    v, y, x = probe.pixels.T
    clean = buf.composite()
    a_true = np.zeros((probe.response.shape[1], 3))
    a_true[rng.choice(len(a_true), 6, replace=False)] = [0.6, 0.5, 0.4]
    lit = clean.copy()
    lit[v, y, x] += np.einsum("njc,jc->nc", probe.response, a_true)
    lit += rng.normal(size=lit.shape) * 0.005 * np.sqrt(np.maximum(lit, 0))
    finer = light_resolution(make_context(with_photo(buf, lit), _cfg()))
    exposed = light_resolution(make_context(inject(buf, rng, "exposure"), _cfg()))
    print(f"finer light: closes {finer['gap_closed']:.3f} (gain {finer['gain_gap_closed']:.3f}); "
          f"exposure: closes {exposed['gap_closed']:.3f} (gain {exposed['gain_gap_closed']:.3f})")
    assert finer["pixels_scored"] > 200 and finer["gap_closed"] > 0.8
    assert finer["beyond_gain_gap_closed"] > 0.5 and finer["beyond_gain_gap_closed"] > 4 * finer["beyond_gain_se"]
    assert exposed["gap_closed"] < 0.3


def test_a_room_near_the_object_is_found_by_the_light_parallax_limit(blob_material_run, blob_capture, tmp_path):
    """The distant-light limit on real renders: the blob photographed in a room (its sky
    painted on a sphere 4 bounding radii across, ``[light] room_radius``), against the fit
    to its photos under the same sky at infinity. A light refitted on a near sphere predicts
    the room's held-out views better than any distant light, and better than one on the far
    sphere (radius 8); on the fit's own capture no sphere beats the distant light.

    At 32 pixels and 16 views the limit tells the room is near, not whether it is at 2 or 4:
    the blob's short fit is not bit-reproducible from run to run, and over four runs radii 2
    and 4 closed 0.45-0.48 within 0.015 of each other, each the best in two (the far sphere
    0.435-0.455, the distant refit 0.40-0.42), 0.057-0.063 beyond the distant refit at 3-7
    standard errors. The `knot` at 128 pixels locates 4 clearly (0.56 against 0.20 at 2 and
    0.42 at 8, docs/benchmarks.md)."""
    import dataclasses

    from conftest import REPO

    from invrender import synth
    from invrender.diagnose.core import DiagnoseConfig, SharedRenders, prepare
    from invrender.diagnose.limits import light_parallax
    from invrender.synthetic.spec import load_scene_spec

    spec = load_scene_spec(REPO / "scenes" / "blob.toml")
    spec.render = dataclasses.replace(spec.render, aov_spp=4)
    spec.object = dataclasses.replace(spec.object, mesh_resolution=96)
    spec.light = dataclasses.replace(spec.light, room_radius=4.0)
    room_capture = tmp_path / "blob-room"
    synth(spec, room_capture, views=16, res=32, spp=32, quiet=True)
    run, _ = blob_material_run
    cfg = DiagnoseConfig(effects=(), parallax_radii=(2.0, 4.0, 8.0))
    shared = SharedRenders(run, cfg)  # the same cameras: the model and its probes rendered once
    found = {}
    for name, capture in (("room", room_capture), ("own", blob_capture)):
        lp = light_parallax(prepare(run, capture, cfg, **shared.inputs(capture)).context(cfg))
        found[name] = lp
        print(name, {r["radius"]: round(r["gap_closed"], 3) for r in lp["radii"]},
              f"distant {lp['distant_gap_closed']:.3f}, best {lp['best_radius']} closes "
              f"{lp['beyond_distant_gap_closed']:.3f} beyond it (se {lp['beyond_distant_se']:.3f})")
    room, own = found["room"], found["own"]
    assert [r["radius"] for r in room["radii"]] == [2.0, 4.0, 8.0]
    assert room["best_radius"] in (2.0, 4.0)
    assert room["beyond_distant_gap_closed"] > max(0.03, 2.5 * room["beyond_distant_se"])
    assert own["beyond_distant_gap_closed"] < 2 * own["beyond_distant_se"] + 0.02
    assert room["beyond_distant_gap_closed"] > own["beyond_distant_gap_closed"]


def test_the_light_probe_under_the_fitted_lobes_is_the_models_own_render(blob_material_run, blob_capture):
    """The probe's pixels and responses are the model's: with the fitted light's own lobes as
    the basis, the responses weighted by their amplitudes give each sampled pixel's radiance
    in the model's buffers; the default basis samples interior pixels, the held-out views more."""
    from invrender.diagnose.buffers import LIGHT_PROBE_LOBES, load_fitted_run, render_buffers, render_light_probe

    run, _ = blob_material_run
    fitted = load_fitted_run(run, blob_capture)
    buf = render_buffers(fitted, quiet=True, anisotropy=False)
    # rendered in chunks of 4 rows, of which the first (above the object) has no surface: the same buffers
    w = buf.coverage.shape[2]
    assert not buf.hit[0, :4].any()
    chunked = render_buffers(fitted, quiet=True, chunk=4 * w, anisotropy=False, light_probe=False)
    np.testing.assert_array_equal(chunked.hit, buf.hit)
    np.testing.assert_allclose(chunked.radiance, buf.radiance, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(chunked.coverage, buf.coverage)
    probe = buf.light_probe
    assert probe.response.shape[1:] == (LIGHT_PROBE_LOBES, 3) and len(probe.pixels) > 0
    v, y, x = probe.pixels.T
    assert buf.hit[v, y, x].all() and (buf.coverage[v, y, x] >= 1.0).all()
    lobes = fitted.phys.light.light().to_lobes()
    own = render_light_probe(fitted, buf.hit & (buf.coverage >= 1.0), per_view=24, basis=lobes)
    v, y, x = own.pixels.T
    per_view = np.bincount(v, minlength=buf.n_views)
    assert (per_view[buf.train] == 24).all() and (per_view[buf.held] == 96).all()
    pred = np.einsum("njc,jc->nc", own.response, lobes.amplitude)
    np.testing.assert_allclose(pred, buf.radiance[v, y, x], rtol=1e-4, atol=1e-6)
    # the same lobes on a sphere about the object (a near-field room): far away they are the
    # distant light; at twice the object's radius the parallax changes the responses
    far = render_light_probe(fitted, buf.hit & (buf.coverage >= 1.0), per_view=24, basis=lobes, radius=1e4)
    near = render_light_probe(fitted, buf.hit & (buf.coverage >= 1.0), per_view=24, basis=lobes, radius=2.0)
    np.testing.assert_array_equal(far.pixels, own.pixels)
    np.testing.assert_array_equal(near.pixels, own.pixels)
    assert own.radius is None and near.radius == 2.0
    np.testing.assert_allclose(far.response, own.response, rtol=2e-3, atol=1e-6)
    change = np.abs(near.response - own.response).sum() / np.abs(own.response).sum()
    print(f"near-field basis at R = 2 changes the responses by {change:.3f} (L1, relative)")
    assert change > 0.05


def test_a_uniform_blur_within_the_pixel_footprint_is_not_a_lens():
    """A uniform blur no wider than the model's own pixel footprint's uncertainty (the clean
    `bunny`'s own fit closed 3 % of its gap with 0.25 px) does not support `defocus`; the
    same photos blurred by a lens as wide as a 0.5x capture's does."""
    from scipy import ndimage

    from invrender.diagnose.effects import LIBRARY, Context
    from invrender.diagnose.where import make_split

    buf, rng = fake_buffers()
    obj = buf.coverage[..., None] * buf.radiance
    found = {}
    for sigma in (0.4, 1.5):
        o = ndimage.gaussian_filter(obj, (0, sigma, sigma, 0))
        cv = ndimage.gaussian_filter(buf.coverage, (0, sigma, sigma))
        img = o + (1 - cv[..., None]) * buf.background
        photos = with_photo(buf, img + rng.normal(size=img.shape) * 0.002 * np.sqrt(np.maximum(img, 0)))
        sig = LIBRARY["defocus"].signature(Context(photos, make_split(photos), 0.005, 0.0))
        found[sigma] = sig
        assert sig.score > 0.15, (sigma, sig.stats)  # the blur is in the residual either way
    assert found[0.4].stats["uniform_blur_within_footprint"] and not found[0.4].supported, found[0.4].stats
    assert found[0.4].stats["sigma0_px"] <= LIBRARY["defocus"].FOOTPRINT_SLACK_PX
    assert not found[1.5].stats["uniform_blur_within_footprint"] and found[1.5].supported, found[1.5].stats
