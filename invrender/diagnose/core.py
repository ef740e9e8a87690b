"""``invrender diagnose``: where the residual between the photos and a fitted run lies,
which unmodelled effect causes it, and how far it shrinks once that effect is modelled.

Pipeline (a progress bar per stage):

1. render every view with the run's physical model (:mod:`.buffers`);
2. *where*: residual maps (linear and sRGB), the breakdown by region and factor, the noise
   floor (:mod:`.where`);
3. *which*: every effect's signature, then its extension fitted and scored on held-out
   pixels that took no part in fitting it (:mod:`.effects`);
4. *how far*: gap closed = (L_base - L_with) / (L_base - L_floor) on those pixels, overall
   and in the region where the gap is largest; the verdict is the effect with the largest
   held-out shrink whose signature supports it, or ``none``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..config import git_hash, write_json
from ..errors import InvRenderError
from .effects import (EFFECT_NAMES, LIBRARY, Context, Extension, floor_l1, floor_variance, fold_context,
                      measured_noise, refit_gain)
from .limits import light_parallax, light_resolution
from .where import (RESIDUAL_MAP_SIGMA_PX, abs_residual, breakdown, floor_status, local_mean, luminance, make_split,
                    per_channel_breakdown, per_view_breakdown, regions)


@dataclass
class DiagnoseConfig:
    """Settings of ``invrender diagnose``."""

    effects: tuple[str, ...] = tuple(EFFECT_NAMES)
    """Candidate effects to test (names of :data:`invrender.diagnose.effects.EFFECT_NAMES`)."""
    budget_minutes: float = 15.0
    """Wall-clock budget: effects not reached in time are reported as skipped."""
    nominal_noise: float = 0.07
    """Relative noise (std / signal) a nominal capture may have: the floor is the measured
    pixel-scale noise of the residual capped at ``nominal_shot x + (nominal_noise x)^2``;
    noise beyond that cap is the ``noise`` effect. 8-bit quantisation is added for LDR photos."""
    nominal_shot: float = 0.003
    """Shot-like variance per unit linear radiance a nominal capture may have. With
    ``nominal_noise`` it covers the Monte Carlo noise of a 64-spp path-traced capture
    (measured on scenes/knot.toml: variance 0.0019-0.0055 x from dark to bright pixels)."""
    min_gap_closed: float = 0.02
    """The verdict's effect must close at least this fraction of the held-out gap. The gap
    includes the base model's own error, most of it even on a clean capture (default scene:
    held-out L1 0.028 against a floor of 0.016), so a real effect that the fit has partly
    absorbed may close only a few percent of it: own-fit `knot` vignetting 0.5x closes 0.030
    (2.8 standard errors). On three clean diagnoses of the default scene (two own fits, one
    capture against the other's fit) the supported effects close at most 0.001 and the
    unsupported ones up to 0.024, which is why support is required first (docs/diagnosis.md).
    It had been 0.05, which missed the weak own-fit cases. The same fraction as
    ``min_beyond_scale``."""
    significance: float = 2.0
    """... and shrink the held-out residual by this many standard errors (over 8 x 8 blocks)."""
    min_beyond_scale: float = 0.02
    """... and close at least this fraction of the held-out gap more than the brief
    light/material refit alone does (a per-channel scale of the model's object layer, which
    every extension includes), by ``significance`` standard errors of the paired difference.
    Without it, a capture whose only difference is the overall scale (brighter light,
    a darker material) is given to whichever supported effect the scale happens to fit a
    hair better."""
    parsimony: float = 0.85
    """A nested simpler effect (exposure in white balance) wins if it closes this fraction of
    what the richer one closes."""
    pathtrace_spp: int = 32
    """Samples per pixel of the Mitsuba layers (interreflection)."""
    bounces: int = 3
    """Extra bounces of the interreflection extension."""
    pixel_filter_sigma: float = 0.5
    """Gaussian pixel footprint (pixels) of the model's renders (see :func:`pixel_filtered`)."""
    top_fraction: float = 0.1
    """The gap's region for 'inside the region': the top fraction of held-out residual pixels."""
    model_limits: bool = True
    """Also measure the model's own limits beside the effects (``report.json``
    ``model_limits``, :mod:`invrender.diagnose.limits`): how much of the held-out gap a light
    finer than the fitted lobes closes, on a sample of the object's pixels; and whether the
    light is at a finite distance (:attr:`parallax_radii`). Never the verdict."""
    parallax_radii: tuple[float, ...] = (2.0, 4.0, 8.0)
    """Radii of the spheres about the object (normalised frame: its bounding sphere has
    radius 1) on which the light-parallax limit refits the light, a near-field room
    (:func:`invrender.diagnose.limits.light_parallax`); each costs a light probe's render
    and a refit (15-45 s each for 32 views). Empty: not measured."""

    finetune_steps: int = 200
    """Steps of the brief light and material fine-tune through the verdict's extension, when
    its effect is one of :attr:`finetune_effects` and the photos are the run's own: the run's
    material and light are fitted again, from the fitted ones and at a third of the material
    stage's learning rates, to the training photos with the extension's change taken out;
    the model is rendered again and the extension refitted and scored on it
    (:func:`optim.material.finetune_material`). 150 s for 32 views at 128 px. 0: off."""
    finetune_effects: tuple[str, ...] = ("exposure", "subsurface", "pose_error")
    """The effects whose verdict is fine-tuned (:attr:`finetune_steps`). Measured on the
    full-mode `knot` 1x captures (docs/benchmarks.md, thirty-second and thirty-fifth
    sessions), 200 steps on the corrected photos against the same steps on the raw ones:
    exposure +0.125 of the held-out gap (per-view gains corrupt the material and light the
    views share), subsurface +0.043 (0.22 frozen, 0.26 on the raw photos, 0.30 on the
    corrected: the fit took the translucent look into its albedo), white balance +0.029, the
    tone curve +0.011; the fine-tune and its render took 100-155 s. ``pose_error`` is fitted
    again with its cameras refined instead (:attr:`pose_refit_steps`)."""
    pose_refit_steps: int = 1500
    """Geometry steps of a ``pose_error`` verdict's refit: the run's captures are fitted again
    from scratch with the training views' poses refined at :attr:`pose_camera_lr`
    (:func:`optim.trainer.refit_with_cameras`), then its material stage for
    :attr:`pose_refit_material_steps`; the model is rendered again and its held-out cameras
    refined on it. A fit made through mis-posed views breaks up where they disagree, and going
    on from it with the cameras refined does not mend it: on the full-mode `knot` pose error 1x,
    500 more steps closed 0.21-0.34 of the held-out gap, the refit 0.79-0.82 (0.67-0.69 at 0.5x),
    its training cameras 0.30 px from the true ones (docs/benchmarks.md, thirty-fourth
    session). 0: the verdict is scored on the fitted model."""
    pose_refit_material_steps: int = 300
    """Material steps of the ``pose_error`` refit (:attr:`pose_refit_steps`), with the run's
    material configuration otherwise."""
    pose_camera_lr: float = 1e-3
    """Learning rate of the pose corrections in the ``pose_error`` refit (the fit's own
    default, 1e-4, moves accurately posed cameras least; 1e-3 takes out as much of a synthetic
    pose error within 400 steps, docs/benchmarks.md, "Camera refinement")."""

    @property
    def probe_radii(self) -> tuple[float, ...]:
        """The :attr:`parallax_radii` whose light probes are rendered: none unless
        :attr:`model_limits` is on."""
        return self.parallax_radii if self.model_limits else ()


def _psnr_srgb(photo: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> float:
    from ..data.image_io import linear_to_srgb

    a = linear_to_srgb(np.clip(photo[mask], 0, 1))
    b = linear_to_srgb(np.clip(pred[mask], 0, 1))
    mse = float(((a - b) ** 2).mean())
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def _block_means(err: np.ndarray, mask: np.ndarray, block: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(mean of *err* ``[V, H, W]``, pixel count) over each block x block tile with masked pixels."""
    v, h, w = err.shape
    hb, wb = h // block, w // block
    e = (err * mask)[:, :hb * block, :wb * block].reshape(v, hb, block, wb, block).sum((2, 4))
    n = mask[:, :hb * block, :wb * block].reshape(v, hb, block, wb, block).sum((2, 4))
    return e[n > 0] / n[n > 0], n[n > 0]


def _paired_se(diff: np.ndarray, mask: np.ndarray) -> float:
    """Standard error of the mean of a paired error difference over *mask*, from the
    means of 8 x 8 pixel blocks (neighbouring pixels' errors are correlated)."""
    d, n = _block_means(diff, mask)
    return float(np.sqrt(np.average((d - np.average(d, weights=n)) ** 2, weights=n) / max(len(d) - 1, 1)))


@dataclass
class FoldNoise:
    """Noise models of a cross-fitted extension: each scores the views of the fold it was not
    fitted on (:meth:`invrender.diagnose.where.Split.folds`)."""

    models: list
    """One :class:`NoiseModel` per fold (:class:`FloorNoise` where that fold's extension
    explains no noise)."""
    fold_of_view: np.ndarray
    """``[V]`` int: the fold that scores each view."""

    def _per_pixel(self, x: np.ndarray, views: np.ndarray, what: str) -> np.ndarray:
        out = np.zeros_like(x)
        for k, m in enumerate(self.models):
            sel = self.fold_of_view[views] == k
            if sel.any():
                out[sel] = getattr(m, what)(x[sel])
        return out

    def expected_abs(self, x: np.ndarray, views: np.ndarray) -> np.ndarray:
        return self._per_pixel(x, views, "expected_abs")

    def variance(self, x: np.ndarray, views: np.ndarray) -> np.ndarray:
        return self._per_pixel(x, views, "variance")


@dataclass
class FloorNoise:
    """The noise floor as a noise model: a fold that explains no noise beyond it."""

    ctx: Context

    def variance(self, x: np.ndarray) -> np.ndarray:
        return floor_variance(self.ctx, x)

    def expected_abs(self, x: np.ndarray) -> np.ndarray:
        return np.sqrt(2.0 / np.pi * self.variance(x))


def score(ctx: Context, pred: np.ndarray | None, noise=None, gap_region=None) -> dict:
    """Held-out L1 / PSNR of a prediction (None: the mean image is unchanged). ``noise``: a
    :class:`NoiseModel` (or :class:`FoldNoise`) that explains part of the residual as noise
    beyond the floor, on top of the prediction's residual: its expected |noise| less the
    floor's comes off the L1, its variance less the floor's off the squared error (the PSNR
    scales by that ratio)."""
    em = ctx.split.eval_mask()
    photo, base = ctx.buf.photo, ctx.base
    mean = base if pred is None else pred
    err0 = abs_residual(photo, base)
    err1 = abs_residual(photo, mean)
    l1_0 = float(err0[em].mean())
    l1_1 = float(err1[em].mean())
    psnr1 = _psnr_srgb(photo, mean, em)
    if noise is not None:
        x = np.maximum(mean[em], 0.0)
        args = (x, np.broadcast_to(np.nonzero(em)[0][:, None], x.shape)) if isinstance(noise, FoldNoise) else (x,)
        floor_var = floor_variance(ctx, x)
        l1_1 -= max(float(noise.expected_abs(*args).mean() - np.sqrt(2 / np.pi * floor_var).mean()), 0.0)
        mse = float(((photo - mean)[em] ** 2).mean())
        explained_var = max(float(noise.variance(*args).mean() - floor_var.mean()), 0.0)
        psnr1 += float(10 * np.log10(max(mse, 1e-12) / max(mse - explained_var, 1e-12)))
    has_region = gap_region is not None and gap_region.any()
    return {"l1_before": l1_0, "l1_after": l1_1, "heldout_psnr_before": _psnr_srgb(photo, base, em),
            "heldout_psnr_after": psnr1, "shrink": l1_0 - l1_1,
            "shrink_se": _paired_se(err0 - err1, em) if pred is not None else 0.0,
            "region_l1_before": float(err0[gap_region].mean()) if has_region else None,
            "region_l1_after": float(err1[gap_region].mean()) if has_region and pred is not None else None}


def _none_confidence(nearest: float, bar: float) -> float:
    """Confidence of a ``none`` verdict: 1 when no candidate closes any of the gap, falling
    linearly to 0 at a candidate that closes *bar* (the least a verdict needs)."""
    return float(1.0 - np.clip(nearest / bar, 0.0, 1.0))


def _absorbed_or(rows: list[dict], none: dict) -> dict:
    """The verdict when no effect closes the held-out gap: an effect whose fit absorbed it
    into the fitted parameters (its row's ``absorbed`` evidence supported; the one furthest
    above its bar, in standard errors), else *none*. Such an effect changes every view
    alike, so the fitted albedo reproduces it in the held-out views as well and no held-out
    shrink can confirm it: the verdict reports the extension's held-out ``gap_closed`` as
    measured (about 0), says ``absorbed``, and its confidence is at most 1/2, reached at the
    slope of light baked in whole (twice the bar)."""
    found = [r for r in rows if not r.get("skipped") and (r.get("absorbed") or {}).get("supported")]
    if not found:
        return none

    def z(r):
        a = r["absorbed"]
        return (a["value"] - a["bar"]) / max(a["se"], 1e-9)

    top = max(found, key=z)
    a = top["absorbed"]
    return {"effect": top["name"], "gap_closed": float(top["gap_closed"]),
            "confidence": float(0.5 * np.clip((a["value"] - a["bar"]) / a["bar"], 0.0, 1.0)),
            "absorbed": True, "reason": a["reason"], "heldout_reason": none["reason"]}


def verdict(rows: list[dict], cfg: DiagnoseConfig, scale_ref: dict | None = None, own: dict | None = None) -> dict:
    """The report's ``verdict`` from its ``effects`` rows, its ``scale_refit`` *scale_ref* and
    its ``gap.own_capture`` *own* (a pure function of them: stored reports can be re-scored,
    ``scripts/validate_diagnosis.py --rescore``). A ``none`` verdict says, in ``global_gain``
    and its reason, when the scale refit alone closes the verdict's bar of the gap
    (:func:`_with_global_gain`), and weighs its confidence by how much of the gap the
    captures add to the model's own error (:func:`_with_own_share`)."""
    return _with_own_share(_with_global_gain(_verdict(rows, cfg), scale_ref, cfg), own)


def _with_own_share(decision: dict, own: dict | None) -> dict:
    """A ``none`` *decision* read against the run's own captures (:func:`own_capture_gap`):
    ``none`` says that no effect explains the gap, which is the model's own error only where
    the captures add nothing to what the model leaves its own photos. The share s of the gap
    they add is the part an unmodelled effect of theirs would hold, so the confidence is
    multiplied by 1 - s (clipped to [0, 1]) and the reason says which it is."""
    share = (own or {}).get("share")
    if decision["effect"] != "none" or decision.get("absorbed") or share is None:
        return decision
    s = float(np.clip(share, 0.0, 1.0))
    if s < 0.1:
        note = (f"these captures add nothing the model does not leave its own photos ({share:.2f} of the gap): "
                f"the gap is the model's own error")
    else:
        note = (f"these captures add {share:.2f} of the gap to what the model leaves its own photos: they "
                f"differ from the run's captures in a way no effect of the library explains, so `none` is weighted "
                f"by {1.0 - s:.2f}")
    return {**decision, "confidence": float(decision["confidence"] * (1.0 - s)), "own_capture_share": float(share),
            "reason": f"{decision['reason']}; {note}"}


def _with_global_gain(decision: dict, scale_ref: dict | None, cfg: DiagnoseConfig) -> dict:
    """*decision* with the overall gain between the photos and the model named, where the
    verdict is ``none`` and the light/material scale refit alone (a per-channel gain of the
    object, :func:`run_effects`) closes at least ``cfg.min_gap_closed`` of the held-out gap.
    No effect of the library is shown then, but the gap is not the model's error either: the
    capture is brighter or darker overall than the run's model of it, as a different exposure,
    white balance, light intensity or a response curve that is nearly a gain at the capture's
    levels make it (a fit to its own photos absorbs any such gain into the light, so this
    arises when the run was fitted to other captures). The verdict's effect and confidence
    are unchanged: a gain alone is no effect the library can tell apart."""
    if decision["effect"] != "none" or decision.get("absorbed") or not scale_ref:
        return decision
    closed = float(scale_ref.get("gap_closed") or 0.0)
    gain = np.asarray(scale_ref.get("rgb_gain") or [1.0, 1.0, 1.0], float)
    if closed < cfg.min_gap_closed or not np.all(gain > 0):
        return decision
    stops = float(np.log2(gain).mean())
    chroma = float(np.abs(np.log2(gain) - stops).max())
    what = ("brighter" if stops > 0 else "darker") + f" overall than the model ({abs(stops):.2f} stops"
    what += f", the channels within {chroma:.2f} stops of it)" if chroma < 0.05 else f", the channels up to {chroma:.2f} stops apart)"
    return {**decision, "global_gain": {"gap_closed": closed, "rgb_gain": gain.round(4).tolist(), "stops": stops,
                                        "channel_spread_stops": chroma},
            "reason": f"{decision['reason']}; but a per-channel gain of the model alone ({', '.join(f'{g:.3g}' for g in gain)}) "
                      f"closes {closed:.2f} of the held-out gap: the photos are {what}, as a different exposure, "
                      f"white balance or light intensity than the run's own captures would make them, or a camera "
                      f"response that is nearly a gain at these levels; no effect explains more than that gain"}


def _verdict(rows: list[dict], cfg: DiagnoseConfig) -> dict:
    # an unsupported extension is no candidate, whatever it closes (the clean captures'
    # noise extension closes 0.13-0.18 with a signature under its bar)
    candidates = [r for r in rows if r.get("supported") and not r.get("skipped")]
    ok = [r for r in candidates if r["gap_closed"] >= cfg.min_gap_closed and r["shrink"] > cfg.significance * r["shrink_se"]]
    if not ok:
        # how near the verdict came to an effect: the candidates' gap closed against the bar
        return _absorbed_or(rows, {
            "effect": "none", "gap_closed": 0.0,
            "confidence": _none_confidence(max((r["gap_closed"] for r in candidates), default=0.0), cfg.min_gap_closed),
            "reason": "no supported effect closes enough of the held-out gap beyond the noise floor"})
    # reports written before the scale reference have no beyond-scale fields: not applied
    beyond = [r for r in ok if r.get("beyond_scale_gap_closed") is None
              or (r["beyond_scale_gap_closed"] >= cfg.min_beyond_scale
                  and r["beyond_scale_shrink"] > cfg.significance * r["beyond_scale_se"])]
    if not beyond:
        near = max((r["beyond_scale_gap_closed"] for r in ok), default=0.0)
        return _absorbed_or(rows, {
            "effect": "none", "gap_closed": 0.0, "confidence": _none_confidence(near, cfg.min_beyond_scale),
            "reason": "the supported effects close no more of the held-out gap than the light/material "
                      "scale refit alone (`scale_refit`): the model's overall scale is off, no effect is shown"})
    ok = beyond
    # noise is the explanation of last resort: an unmodelled effect that changes the mean
    # (a near light's Monte Carlo noise, a blur) also adds variance the noise model absorbs,
    # while extra noise alone cannot make a mean-changing model fit better
    structured = [r for r in ok if r["name"] != "noise"]
    if structured:
        ok = structured
    ok.sort(key=lambda r: -r["shrink"])
    top = ok[0]
    nested = LIBRARY[top["name"]].nests
    if nested:
        simple = next((r for r in ok if r["name"] == nested), None)
        if simple is not None and simple["gap_closed"] >= cfg.parsimony * top["gap_closed"]:
            top = simple
    others = [r["gap_closed"] for r in ok if r is not top and r["name"] != LIBRARY[top["name"]].nests
              and LIBRARY[r["name"]].nests != top["name"]]
    second = max(others) if others else 0.0
    g = float(np.clip(top["gap_closed"], 0.0, 1.0))
    margin = float(np.clip((top["gap_closed"] - second) / max(top["gap_closed"], 1e-9), 0.0, 1.0))
    return {"effect": top["name"], "gap_closed": float(top["gap_closed"]), "confidence": float(g * np.sqrt(margin)),
            "runner_up_gap_closed": float(second)}


def _write_maps(out: Path, ctx: Context, where: np.ndarray, quiet: bool) -> dict:
    """Writes ``where/`` and ``residual/`` (EXR and PNG heatmaps) and returns the heatmaps' colour
    scales, ``{"where": .., "residual": ..}`` (linear units at full colour)."""
    from tqdm import tqdm

    from ..data.image_io import linear_to_srgb, write_exr
    from .report import heatmap_png, map_scale

    for sub in ("where", "residual"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    res = ctx.residual
    abs_res = np.abs(res).mean(-1)
    where_scale, res_scale = map_scale(where, ctx.split.domain), map_scale(abs_res, ctx.split.domain)
    rs = linear_to_srgb(np.clip(ctx.buf.photo, 0, 1)) - linear_to_srgb(np.clip(ctx.base, 0, 1))
    scored = ctx.split.eval_mask()
    for v in tqdm(range(ctx.buf.n_views), desc="write maps", disable=quiet, dynamic_ncols=True):
        name = f"{ctx.buf.view_ids[v]:04d}"
        write_exr(out / "where" / f"{name}.exr", {"Y": where[v]})
        write_exr(out / "residual" / f"{name}.exr", {
            "R": res[v, ..., 0], "G": res[v, ..., 1], "B": res[v, ..., 2],
            "srgb.R": rs[v, ..., 0], "srgb.G": rs[v, ..., 1], "srgb.B": rs[v, ..., 2],
            "domain": ctx.split.domain[v].astype(np.float32), "scored": scored[v].astype(np.float32)})
        heatmap_png(out / "where" / f"{name}.png", where[v], ctx.buf.photo[v], where_scale)
        heatmap_png(out / "residual" / f"{name}.png", abs_res[v], ctx.buf.photo[v], res_scale)
    return {"where": where_scale, "residual": res_scale}


REFINED_CAMERAS = "pose_error/cameras.npz"
"""Where :func:`analyse` writes the cameras of ``pose_error``'s camera refinement (under OUT)."""


def write_refined_cameras(path: str | Path, buf, cameras: list[dict]) -> None:
    """An IDR/DTU ``cameras.npz`` of every view as ``pose_error``'s camera refinement
    corrected it (:meth:`PoseError.refine_cameras`): ``world_mat_<n>`` = K [R | t] of the
    corrected camera in the capture's world frame, ``scale_mat_<n>`` the capture's
    normalisation, so that ``world_mat @ scale_mat`` projects normalised points (IDR's
    convention); ``<n>`` is the capture's own view number, and K its intrinsics at its files'
    resolution (``ModelBuffers.K_files``: a run fitted with ``--downscale`` or ``--res`` is
    diagnosed at its own). Put beside the photos in place of their ``cameras.npz`` to fit
    again with the corrected poses."""
    from ..data.viewset import compose_projection
    from .effects import PoseError

    S = np.eye(4) if buf.scale_mat is None else np.asarray(buf.scale_mat, np.float64)
    c2w = PoseError.refined_c2w(buf, cameras)
    mats = {}
    for v, n in enumerate(buf.view_ids):
        K = buf.K[v] if buf.K_files is None else buf.K_files[v]
        mats[f"world_mat_{n}"] = compose_projection(K, c2w[v]) @ np.linalg.inv(S)
        mats[f"scale_mat_{n}"] = S
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **mats)


def gap_region_of(ctx: Context, top_fraction: float, err: np.ndarray | None = None) -> np.ndarray:
    """``[V, H, W]`` the gap's region: the *top_fraction* of the held-out (eval) pixels with
    the largest residual (*err*: ``abs_residual`` of the photos and ``ctx.base``, if known)."""
    err = abs_residual(ctx.buf.photo, ctx.base) if err is None else err
    em = ctx.split.eval_mask()
    thr = np.quantile(err[em], 1.0 - top_fraction) if em.any() else np.inf
    return em & (err >= thr)


def make_context(buf, cfg: DiagnoseConfig | None = None, layers=None, shadow_fn=None,
                 shadows_modelled: bool = True, own: OwnCapture | None = None) -> Context:
    """The analysis :class:`~invrender.diagnose.effects.Context` of rendered
    :class:`ModelBuffers` *buf*, as :func:`analyse` builds it: the model's renders filtered
    by the pixel footprint (``cfg.pixel_filter_sigma``) and the pixels split into training
    and held-out ones (cross-fitted when ``buf.independent``). *own*: the run's own captures
    beside other ones (:func:`own_capture`), whose photos become ``Context.own``."""
    from .buffers import pixel_filtered

    cfg = cfg or DiagnoseConfig()
    buf = pixel_filtered(buf, cfg.pixel_filter_sigma)
    return Context(buf, make_split(buf), cfg.nominal_noise, cfg.nominal_shot, layers=layers, shadow_fn=shadow_fn,
                   shadows_modelled=shadows_modelled, own=None if own is None else own.buffers)


@dataclass
class OwnCapture:
    """The run's own captures beside other captures of the object taken with the same cameras:
    what the model's error alone leaves, against which the diagnosed captures' gap is read
    (``report["gap"]["own_capture"]``, :func:`own_capture_gap`)."""

    dataset: str
    """The directory the run was fitted to (its ``config.json``)."""
    buffers: object | None
    """The model's renders with the own captures' photos (None: *reason*)."""
    views: list[int]
    """Positions of the run's held-out views: the own photos there are what the fit never saw,
    so they carry the model's error without the fit's own overfitting (``share_heldout``)."""
    reason: str | None = None
    """Why there is nothing to compare against (the captures are gone, or have other cameras)."""


def own_capture(fitted, buf) -> OwnCapture:
    """The run's own captures rendered as *buf* (the model's renders against other captures),
    where they are still where the run recorded them and have the same cameras."""
    import json

    from ..optim.material import run_viewset
    from .buffers import with_photos

    dataset = json.loads((fitted.run / "config.json").read_text()).get("dataset")
    held = list(fitted.held)
    if dataset is None or not Path(dataset).is_dir():
        return OwnCapture(str(dataset), None, held, f"the run's captures ({dataset}) are not on this machine")
    try:
        own = with_photos(buf, run_viewset(fitted.cfg, dataset))
    except InvRenderError as e:  # other cameras: the renders do not apply to them
        return OwnCapture(str(dataset), None, held, f"the run's captures cannot be compared pixel for pixel: {e}")
    return OwnCapture(str(dataset), own, held)


def own_capture_gap(ctx: Context, own: OwnCapture | None) -> dict | None:
    """How much of the diagnosed captures' gap the model's error alone leaves: the same renders
    against the run's own photos give L_own, the diagnosed photos L, and ``share`` =
    (L - L_own) / (L - L_floor) is the part of the gap that these captures add to the model's
    own error, the most any effect of theirs can close (an extension's gain refit may also
    correct part of the model's error, so it can close a little more). None where the
    diagnosed captures are the run's own.

    ``share`` is read on the pixels the gap is scored on (every view's eval blocks, the
    diagnosed captures being other photos), so it speaks of the same gap as ``gap.l1``.
    ``share_heldout`` is read on the run's held-out views alone, whose own photos the fit
    never saw: it holds no trace of the fit's overfitting to its own photos, but it speaks
    only of those views, which can see another gap (4 views out of 32, all on one side of
    the synthetic orbit). The overfitting lowers L_own on the training views, which raises
    ``share`` by that amount over L - L_floor: measured 0.0004 of an L_own of 0.026 on the
    synthetic ``knot``, under 0.0001 of 0.013 on its polished metal (docs/benchmarks.md,
    twenty-fifth session), so 0.02 of the share of a gap 0.02 above the floor."""
    if own is None:
        return None
    out = {"dataset": own.dataset, "heldout_views": [ctx.buf.view_ids[v] for v in own.views]}
    if own.buffers is None:
        return {**out, "share": None, "share_heldout": None, "reason": own.reason}
    scored = ctx.split.eval_mask()
    held = scored & np.isin(np.arange(ctx.buf.n_views), own.views)[:, None, None]
    if not scored.any():
        return {**out, "share": None, "share_heldout": None, "reason": "no scored pixels"}
    base_own = ctx.obj + (1.0 - ctx.cov) * own.buffers.background
    err_own = abs_residual(own.buffers.photo, base_own)
    err = abs_residual(ctx.buf.photo, ctx.base)

    def on(m: np.ndarray) -> dict:
        l_own, l_here = float(err_own[m].mean()), float(err[m].mean())
        floor = floor_l1(ctx, ctx.base[m])
        share = (l_here - l_own) / (l_here - floor) if l_here - floor > 1e-9 else 0.0
        return {"l1_own": l_own, "l1": l_here, "floor_l1": floor, "share": float(share), "pixels": int(m.sum())}

    every, heldout = on(scored), (on(held) if held.any() else None)
    return {**out, **every, "views": "every scored view",
            "share_heldout": None if heldout is None else heldout["share"], "heldout": heldout}


@dataclass
class Prepared:
    """A fitted run rendered against a capture: what :func:`diagnose` analyses."""

    fitted: object
    """The loaded run (:class:`~invrender.diagnose.buffers.FittedRun`)."""
    buffers: object
    """The model's renders and the photos (:class:`~invrender.diagnose.buffers.ModelBuffers`),
    ``independent`` set when the photos are not the ones the run was fitted to."""
    layers: object
    """The Mitsuba path-traced layers (:func:`~invrender.diagnose.pathtraced.render_layers`),
    or None when no effect of the config needs them."""
    timings: dict
    """Seconds spent: ``render_model``, ``pathtrace``."""
    own: OwnCapture | None = None
    """The same renders against the run's own captures (:func:`own_capture`), where the
    diagnosed captures are other ones; None for the run's own captures."""

    def context_args(self) -> dict:
        """What the analysis takes from the run besides the buffers: the path-traced layers,
        the near-light extension's occlusion test against the SDF, whether shadows are modelled."""
        return {"layers": self.layers, "shadow_fn": _shadow_fn(self.fitted),
                "shadows_modelled": bool(self.fitted.material.shadows)}

    def context(self, cfg: DiagnoseConfig | None = None) -> Context:
        """The analysis context, as :func:`analyse` builds it for :func:`diagnose`."""
        return make_context(self.buffers, cfg, **self.context_args(), own=self.own)


def prepare(run: str | Path, dataset=None, cfg: DiagnoseConfig | None = None, quiet: bool = True,
            buffers=None, layers=None) -> Prepared:
    """Load the fitted *run* and render it against *dataset* (default: the run's captures):
    the first stage of :func:`diagnose`, for scripts that study a capture's diagnosis
    (``prepare(run, capture).context()``) without writing a report. *buffers* / *layers*:
    renders already made, reused."""
    from .buffers import load_fitted_run, render_buffers

    cfg = cfg or DiagnoseConfig()
    unknown = [e for e in cfg.effects if e not in LIBRARY]
    if unknown:
        raise InvRenderError(f"--effects: unknown {', '.join(unknown)}; choose from {', '.join(EFFECT_NAMES)}")
    run = Path(run)
    if not (run / "material_config.json").exists():
        raise InvRenderError(f"{run}: diagnosis needs the physical model (material and light); run "
                             f"`invrender fit DATASET --out {run} --stage material` first")
    t0 = time.perf_counter()
    fitted = load_fitted_run(run, dataset)
    buf = buffers if buffers is not None else render_buffers(fitted, quiet=quiet, anisotropy="anisotropy" in cfg.effects,
                                                                light_probe=cfg.model_limits,
                                                                parallax_radii=cfg.probe_radii)
    buf = dataclasses.replace(buf, independent=not fitted.own_capture,
                              poses_fitted=fitted.own_capture and fitted.training_poses == "refined")
    t_render = time.perf_counter() - t0
    t_pt = 0.0
    if layers is None and any(LIBRARY[e].needs == "pathtraced" for e in cfg.effects):
        from .pathtraced import render_layers

        t1 = time.perf_counter()
        layers = render_layers(fitted, list(range(buf.n_views)), cfg.pathtrace_spp, cfg.bounces, quiet=quiet)
        t_pt = time.perf_counter() - t1
    own = None if fitted.own_capture else own_capture(fitted, buf)
    return Prepared(fitted, buf, layers, {"render_model": t_render, "pathtrace": t_pt}, own)


class SharedRenders:
    """The model's renders of one run, made once and reused to diagnose several captures of
    the object taken with the same cameras (another effect, another seed): ``diagnose(run,
    capture, out, buffers=..., layers=...)`` with :meth:`inputs`. The renders do not depend
    on the photos, only on the run and the cameras, so they are made again only when the
    cameras change. *cfg*: the configuration the captures are diagnosed with (its effects
    decide whether the anisotropic change and the path-traced layers are rendered)."""

    def __init__(self, run: str | Path, cfg: DiagnoseConfig | None = None, quiet: bool = True):
        self.run = Path(run)
        self.cfg = cfg or DiagnoseConfig()
        self.quiet = quiet
        self._key: bytes | None = None
        self._renders: tuple = (None, None)

    def inputs(self, dataset) -> dict:
        """``{"buffers", "layers"}`` for :func:`diagnose` on *dataset* (a capture's path or
        ``ViewSet``): the renders against its cameras (resampled as the run was fitted), with
        its photos."""
        from .buffers import load_fitted_run, render_buffers, with_photos

        fitted = load_fitted_run(self.run, dataset)
        vs = fitted.vs
        key = np.asarray(vs.c2w).tobytes() + np.asarray(vs.K).tobytes()
        if key != self._key:
            buf = render_buffers(fitted, quiet=self.quiet, anisotropy="anisotropy" in self.cfg.effects,
                                 light_probe=self.cfg.model_limits,
                                 parallax_radii=self.cfg.probe_radii)
            layers = None
            if any(LIBRARY[e].needs == "pathtraced" for e in self.cfg.effects):
                from .pathtraced import render_layers

                layers = render_layers(fitted, list(range(buf.n_views)), self.cfg.pathtrace_spp, self.cfg.bounces,
                                       quiet=self.quiet)
            self._key, self._renders = key, (buf, layers)
        buf, layers = self._renders
        return {"buffers": with_photos(buf, vs), "layers": layers}


def diagnose(run: str | Path, dataset=None, out: str | Path = "diagnosis", cfg: DiagnoseConfig | None = None,
             quiet: bool = False, buffers=None, layers=None) -> dict:
    """Diagnose the gap between *dataset* (default: the run's captures) and the fitted *run*;
    writes ``OUT/report.json``, ``OUT/report.html``, ``OUT/where/NNNN.exr`` and
    ``OUT/residual/NNNN.exr`` (+ PNG heatmaps). Returns the report. *buffers* / *layers*:
    the model renders (:func:`render_buffers`, :func:`render_layers`) when already made."""
    from ..optim.evaluate import stage_status

    cfg = cfg or DiagnoseConfig()
    t0 = time.perf_counter()
    deadline = t0 + cfg.budget_minutes * 60.0
    prep = prepare(run, dataset, cfg, quiet=quiet, buffers=buffers, layers=layers)
    refit = refit_poses = None
    if prep.fitted.own_capture:
        def refit(photos: np.ndarray, workdir: Path):
            return _material_refit_buffers(run, dataset, photos, cfg, workdir, prep.buffers, quiet)

        def refit_poses(workdir: Path):
            return _pose_refit_buffers(run, dataset, cfg, workdir, prep.buffers, quiet)
    return analyse(prep.buffers, out, cfg, **prep.context_args(), quiet=quiet, deadline=deadline,
                   info={"run": str(run), "dataset": str(dataset) if dataset is not None else None,
                         "training_poses": prep.fitted.training_poses, "stages": stage_status(run)},
                   timings=prep.timings, own=prep.own, refit_material=refit, refit_poses=refit_poses)


def _material_refit_buffers(run, dataset, photos: np.ndarray, cfg: DiagnoseConfig, workdir: Path, like, quiet: bool):
    """The buffers of *run* with its material and light fine-tuned to *photos* (``[V, H, W,
    3]`` linear, the captures' views) for ``cfg.finetune_steps`` steps, in a copy of the run
    under *workdir* (:func:`optim.material.finetune_material`; :func:`_rendered_like`)."""
    from ..optim.material import finetune_material

    copy = Path(workdir) / "run"
    finetune_material(run, copy, photos, cfg.finetune_steps, dataset=dataset, quiet=quiet)
    return _rendered_like(copy, dataset, like, like.poses_fitted, quiet)


def _pose_refit_buffers(run, dataset, cfg: DiagnoseConfig, workdir: Path, like, quiet: bool):
    """The buffers of *run*'s captures fitted again from scratch with their training poses
    refined (``cfg.pose_refit_steps``, then ``cfg.pose_refit_material_steps`` of material;
    :func:`optim.trainer.refit_with_cameras`), in a new run under *workdir*
    (:func:`_rendered_like`). The training views are rendered through their refined poses,
    the held-out ones through the written."""
    from ..optim.trainer import refit_with_cameras

    refit = Path(workdir) / "run"
    refit_with_cameras(run, refit, cfg.pose_refit_steps, cfg.pose_camera_lr, cfg.pose_refit_material_steps,
                       dataset=dataset, quiet=quiet)
    return _rendered_like(refit, dataset, like, True, quiet)


def _rendered_like(run: Path, dataset, like, poses_fitted: bool, quiet: bool):
    """The buffers of the fine-tuned or refitted *run* against *dataset*, rendered as *like*
    (the fitted run's buffers) were but without the probes no extension reads; *poses_fitted*:
    the new run's own."""
    from .buffers import load_fitted_run, render_buffers

    buf = render_buffers(load_fitted_run(run, dataset), quiet=quiet, anisotropy=False, light_probe=False)
    return dataclasses.replace(buf, independent=like.independent, poses_fitted=poses_fitted)


def analyse(buf, out: str | Path, cfg: DiagnoseConfig | None = None, layers=None, shadow_fn=None,
            shadows_modelled: bool = True, quiet: bool = False, deadline: float | None = None,
            info: dict | None = None, timings: dict | None = None, own: OwnCapture | None = None,
            refit_material=None, refit_poses=None) -> dict:
    """The diagnosis of rendered :class:`ModelBuffers` *buf* (no run or Mitsuba needed for
    the effects that use neither the path-traced *layers* nor *shadow_fn*): writes the maps,
    ``report.json`` and ``report.html`` into *out* and returns the report. *refit_material*
    ``(photos [V, H, W, 3], workdir) -> ModelBuffers``: the model rendered again with its
    material and light fine-tuned to *photos*, for the verdict's fine-tune
    (:attr:`DiagnoseConfig.finetune_steps`); *refit_poses* ``(workdir) -> ModelBuffers``: the
    captures fitted again with the training poses refined, geometry and material, and
    rendered, for a ``pose_error`` verdict (:attr:`DiagnoseConfig.pose_refit_steps`); None: no
    fine-tune."""
    from .report import write_html

    cfg = cfg or DiagnoseConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    deadline = deadline if deadline is not None else t0 + cfg.budget_minutes * 60.0
    ctx = make_context(buf, cfg, layers=layers, shadow_fn=shadow_fn, shadows_modelled=shadows_modelled, own=own)
    buf, split = ctx.buf, ctx.split

    # ---- where
    err = abs_residual(buf.photo, ctx.base)
    region_masks = regions(buf, split.domain)
    where_rows = breakdown(err, split.domain, region_masks)
    em = split.eval_mask()
    gap_region = gap_region_of(ctx, cfg.top_fraction, err)
    floor_abs = floor_l1(ctx, ctx.base[em]) if em.any() else 0.0

    # ---- which / how far
    rows, extensions, scale_ref = run_effects(ctx, cfg, gap_region, floor_abs, deadline, quiet)
    t_limits = time.perf_counter()
    limits = {"light_resolution": light_resolution(ctx, gap_region) if cfg.model_limits else None,
              "light_parallax": light_parallax(ctx, gap_region) if cfg.model_limits else None}
    t_limits = time.perf_counter() - t_limits
    own_gap = own_capture_gap(ctx, own)
    decision = verdict(rows, cfg, scale_ref, own_gap)
    t_finetune = 0.0
    pose_cameras = (buf, extensions.get("pose_error"))  # pose_error's refined cameras: (buffers, extension)
    fine_tune = _verdict_refit(ctx, decision, extensions, cfg, refit_material, refit_poses)
    if fine_tune is not None:
        refit, info, reserve_s = fine_tune
        t1 = time.perf_counter()
        row = next(r for r in rows if r["name"] == decision["effect"])
        if deadline - t1 < reserve_s:
            row["fine_tune"] = {"skipped": "budget", **info}
        else:
            scores, ext2, buf2 = _fine_tuned_row(ctx, row, refit, info, cfg, gap_region, floor_abs, scale_ref, out)
            row.update(scores)
            if row["name"] == "pose_error":  # its cameras and its map: from those refined on the refit model
                pose_cameras = (buf2, ext2)
                extensions["pose_error"] = LIBRARY["pose_error"].remapped(ctx, extensions["pose_error"], buf2, ext2)
            rows.sort(key=_row_order)
            decision = verdict(rows, cfg, scale_ref, own_gap)
        t_finetune = time.perf_counter() - t1
    cam_buf, pose = pose_cameras
    if pose is not None and "cameras" in pose.params:
        write_refined_cameras(out / REFINED_CAMERAS, cam_buf, pose.params["cameras"])
        pose.params["cameras_file"] = REFINED_CAMERAS  # the row's params are this dict

    # ---- where map: the verdict's own map (Extension.where), else its predicted change of the
    # image, else (none) the residual's local mean; for an effect the fit absorbed (in part), what it absorbed
    ext = extensions.get(decision["effect"])
    if ext is not None and decision.get("absorbed") and ext.absorbed_where is not None:
        where = ext.absorbed_where
        where_source = f"{decision['effect']}: the change the model predicts for it (absorbed by the fit)"
    elif ext is not None and ext.partly_absorbed and ext.absorbed_where is not None and ext.prediction is not None:
        # the part the fit absorbed and the part the extension fits, as one change of the photos
        where = np.abs(ext.absorbed_where + luminance(ext.prediction - ctx.base))
        where_source = (f"{decision['effect']}: the change the fit absorbed (its albedo shows it) plus "
                        f"|model with {decision['effect']} - model|")
    elif ext is not None and ext.where is not None:
        where = ext.where
        where_source = ext.where_source or (f"{decision['effect']}: expected |effect| given the residual"
                                            if ext.prediction is None
                                            else f"|model with {decision['effect']} - model at the same scale|")
    elif ext is not None and ext.prediction is not None:
        where = np.abs(ext.prediction - ctx.base).mean(-1)
        where_source = f"|model with {decision['effect']} - model|"
    else:  # the residual, less its pixel-to-pixel noise
        where = local_mean(err, split.domain)
        where_source = f"|photo - model|, its local mean (Gaussian sigma {RESIDUAL_MAP_SIGMA_PX:g} px)"
    where = np.where(split.domain, where, 0.0).astype(np.float32)
    heatmap_scale = _write_maps(out, ctx, where, quiet)

    per_view = [float(err[v][split.domain[v]].mean()) for v in range(buf.n_views)]
    dom = split.domain
    report = {
        **(info or {"run": None, "dataset": None}), "git": git_hash(),
        "config": asdict(cfg),
        "gap": {"psnr": _psnr_srgb(buf.photo, ctx.base, dom), "l1": float(err[dom].mean()), "per_view_l1": per_view,
                "heldout_l1": float(err[em].mean()) if em.any() else None, "floor_l1": floor_abs,
                "floor_status": floor_status(measured_noise(ctx)),
                "view_ids": buf.view_ids, "heldout_views": [buf.view_ids[v] for v in split.held],
                "scoring": ("two-fold cross-fitting over every view (the run was fitted to other photos)"
                            if split.cross_fitted else "the run's held-out views"),
                "own_capture": own_gap},
        "where": {"regions": where_rows, "views": per_view_breakdown(err, dom, buf.view_ids),
                  "channels": per_channel_breakdown(buf.photo, ctx.base, dom), "maps": "where/",
                  "map_source": where_source, "residual_maps": "residual/",
                  "heatmap_scale": heatmap_scale},
        "noise": noise_summary(ctx),
        "effects": rows,
        "scale_refit": scale_ref,
        "model_limits": limits,
        "verdict": decision,
        "timings": {**(timings or {}), "model_limits": t_limits, "fine_tune": t_finetune,
                    "analysis": time.perf_counter() - t0,
                    "total": sum((timings or {}).values()) + time.perf_counter() - t0},
    }
    report = json.loads(json.dumps(report, default=_jsonable))
    # strict JSON on disk (NaN / inf as null); the report returned and shown keeps them
    write_json(out / "report.json", report)
    write_html(out / "report.html", report, ctx, where)
    return report


def _row_order(row: dict) -> tuple:
    """``effects`` order: by held-out shrink, largest first, the skipped (unmeasured) rows last."""
    return (bool(row.get("skipped")), -row["shrink"])


def noise_summary(ctx: Context) -> dict:
    """The measured pixel-scale noise of the training residual: the fitted ``read + shot x``,
    the binned white-noise variance it was fitted to, beside the floor's variance at the same
    intensities, and the profile's log-log slopes (what the ``tone_curve`` signature reads)."""
    nm = measured_noise(ctx)
    out = {"read_variance": nm.read, "shot_variance_per_unit": nm.shot, "profile": None, "log_slopes_dark_bright": None,
           "floor_status": floor_status(nm)}
    prof = nm.profile
    if prof is not None:
        ok = (prof.weight > 0) & np.isfinite(prof.intensity) & np.isfinite(prof.variance)
        x = prof.intensity[ok]
        out["profile"] = {"intensity": x.round(5).tolist(), "white_variance": prof.variance[ok].tolist(),
                          "floor_variance": floor_variance(ctx, x).tolist(), "pixel_channels": prof.weight[ok].astype(int).tolist()}
        out["log_slopes_dark_bright"] = prof.log_slopes()
    return out


def run_effects(ctx: Context, cfg: DiagnoseConfig, gap_region: np.ndarray, floor_abs: float,
                deadline: float, quiet: bool = True) -> tuple[list[dict], dict, dict]:
    """Each effect of ``cfg.effects`` on *ctx*: its signature, its extension fitted on the training
    pixels and scored on the held-out ones, against the light/material scale refit alone.
    Returns (rows sorted by held-out shrink, extensions by name, the scale refit's row)."""
    from tqdm import tqdm

    buf = ctx.buf
    folds = ctx.split.folds()
    # the reference every extension is measured against: the brief light/material refit
    # alone (a per-channel scale of the object layer, which each extension also fits);
    # scored like the extensions, cross-fitted when the split is
    scale_obj, scale_gain = refit_gain(ctx, ctx.obj)
    scale_pred = ctx.image(scale_obj)
    if ctx.split.cross_fitted:
        scale_pred = scored_prediction(ctx, [ctx.image(refit_gain(fold_context(ctx, f), ctx.obj)[0]) for f in folds],
                                       folds)
    scale_err = abs_residual(buf.photo, scale_pred)
    scale_sc = score(ctx, scale_pred, None, gap_region)
    denom = scale_sc["l1_before"] - floor_abs
    scale_ref = {"gap_closed": float(scale_sc["shrink"] / denom) if denom > 1e-9 else 0.0,
                 "rgb_gain": scale_gain.round(4).tolist(), **scale_sc}
    rows, extensions = [], {}
    for name in tqdm(list(cfg.effects), desc="effects", disable=quiet, dynamic_ncols=True):
        eff = LIBRARY[name]
        missing = {"pathtraced": ctx.layers is None and "no path-traced layers",
                   "anisotropic": buf.anisotropic_change is None and "no anisotropic change rendered"}.get(eff.needs)
        if time.perf_counter() > deadline or missing:
            why = "budget" if time.perf_counter() > deadline else missing
            # the schema's fields, unmeasured ones null; sorted after every measured row
            rows.append({"name": name, "skipped": why, "signature": None, "supported": False,
                         "l1_before": scale_sc["l1_before"], "l1_after": None,
                         "heldout_psnr_before": scale_sc["heldout_psnr_before"], "heldout_psnr_after": None,
                         "gap_closed": 0.0, "shrink": 0.0, "shrink_se": 0.0, "params": {}})
            continue
        t1 = time.perf_counter()
        sig = eff.signature(ctx)
        ext = eff.extend(ctx)  # fitted on the training pixels: the reported parameters and map
        scored = ext
        if ctx.split.cross_fitted:  # each view scored by the fold not fitted on it
            fx = [eff.extend(fold_context(ctx, f)) for f in folds]
            pred = None if ext.prediction is None else scored_prediction(ctx, [e.prediction for e in fx], folds)
            noise = None
            if any(e.noise is not None for e in fx):
                noise = FoldNoise([e.noise if e.noise is not None else FloorNoise(ctx) for e in fx],
                                  _fold_of_view(ctx, folds))
            scored = Extension(pred, {}, noise=noise)
        rows.append({"name": name, "signature": sig.score, "supported": bool(sig.supported), "signature_stats": sig.stats,
                     "absorbed": sig.absorbed,
                     **_row_scores(ctx, scored.prediction, scored.noise, gap_region, floor_abs, scale_ref, scale_err),
                     "params": ext.params, "seconds": time.perf_counter() - t1})
        extensions[name] = ext
    rows.sort(key=_row_order)
    return rows, extensions, scale_ref


FINETUNE_RESERVE_S = 240.0
"""The fine-tune of the verdict (:attr:`DiagnoseConfig.finetune_steps`) starts only with this
much of the budget left: it took 150 s on the full-mode `knot` exposure capture, and larger
captures take longer."""
POSE_REFIT_RESERVE_S = 420.0
"""The same for a ``pose_error`` verdict's refit (:attr:`DiagnoseConfig.pose_refit_steps`):
its geometry, material and render took 357-398 s on the full-mode `knot` pose-error
captures (docs/benchmarks.md, thirty-fourth session), and larger captures take longer."""


def _verdict_refit(ctx: Context, decision: dict, extensions: dict, cfg: DiagnoseConfig, refit_material,
                   refit_poses):
    """``(refit (workdir) -> ModelBuffers, fine_tune info, budget reserve s)`` of the verdict's
    fine-tune, or None when it has none: an effect not in ``cfg.finetune_effects``, one the fit
    absorbed, captures other than the run's own (cross-fitted), no refit given or its steps 0.
    A ``pose_error`` verdict fits the captures again with their poses refined (*refit_poses*,
    :attr:`DiagnoseConfig.pose_refit_steps`); the others refit the material and light to the
    photos with the extension's change taken out (linear; *refit_material*,
    :attr:`DiagnoseConfig.finetune_steps`)."""
    effect = decision["effect"]
    if effect not in cfg.finetune_effects or decision.get("absorbed") or ctx.split.cross_fitted:
        return None
    if effect == "pose_error":
        if refit_poses is None or cfg.pose_refit_steps <= 0:
            return None
        return refit_poses, {"refit": "from scratch, the training poses refined", "geometry_steps": cfg.pose_refit_steps,
                             "steps": cfg.pose_refit_material_steps, "camera_lr": cfg.pose_camera_lr}, \
            POSE_REFIT_RESERVE_S
    if refit_material is None or cfg.finetune_steps <= 0:
        return None
    ext = extensions[effect]
    if ext.prediction is None:  # noise changes no mean to take out
        return None
    corrected = np.maximum(ctx.buf.photo - (ext.prediction - ctx.base), 0.0).astype(np.float32)
    return (lambda workdir: refit_material(corrected, workdir)), {"steps": cfg.finetune_steps}, FINETUNE_RESERVE_S


def _fine_tuned_row(ctx: Context, row: dict, refit, info: dict, cfg: DiagnoseConfig, gap_region,
                    floor_abs: float, scale_ref: dict, out: Path) -> dict:
    """The verdict's *row* after the brief fine-tune through its extension: *refit* (in a
    temporary directory under *out*; :func:`_verdict_refit`) renders the fine-tuned model, the
    extension is fitted again on it, and scored on the held-out pixels against the same
    photos and base as every row. The frozen model's figures move to ``fine_tune.frozen``;
    ``fine_tune.model_alone_gap_closed`` is the fine-tuned model's without its extension;
    *info* (the steps) goes into ``fine_tune``. The where-map stays the frozen extension's,
    but for ``pose_error``, whose map :func:`analyse` makes from the refit's cameras
    (:meth:`PoseError.remapped`).
    Returns ``(the row's new figures, the refitted extension, the fine-tuned model's
    buffers)``."""
    import tempfile

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fine-tune-", dir=out) as tmp:
        buf2 = refit(Path(tmp))
    ctx2 = make_context(buf2, cfg, layers=ctx.layers, shadow_fn=ctx.shadow_fn, shadows_modelled=ctx.shadows_modelled)
    ext2 = LIBRARY[row["name"]].extend(ctx2)
    # the scale refit's residual, as run_effects has it (the fine-tune runs on own captures only: no folds)
    scale_err = abs_residual(ctx.buf.photo, ctx.image(refit_gain(ctx, ctx.obj)[0]))
    scores = _row_scores(ctx, ext2.prediction, ext2.noise, gap_region, floor_abs, scale_ref, scale_err)
    alone = _row_scores(ctx, ctx2.base, None, gap_region, floor_abs, scale_ref, scale_err)
    keys = ("l1_after", "heldout_psnr_after", "shrink", "shrink_se", "region_l1_after", "gap_closed",
            "region_gap_closed", "beyond_scale_shrink", "beyond_scale_se", "beyond_scale_gap_closed", "params")
    return {**scores, "params": ext2.params,
            "fine_tune": {**info, "model_alone_gap_closed": alone["gap_closed"],
                          "seconds": time.perf_counter() - t0, "frozen": {k: row.get(k) for k in keys}}}, ext2, buf2


def _row_scores(ctx: Context, pred: np.ndarray | None, noise, gap_region, floor_abs: float, scale_ref: dict,
                scale_err: np.ndarray) -> dict:
    """An effect row's scores of the prediction *pred* (and *noise*): :func:`score`, the gap
    closed overall and in *gap_region*, and beyond the scale refit *scale_ref* (whose
    per-pixel residual is *scale_err*)."""
    em = ctx.split.eval_mask()
    sc = score(ctx, pred, noise, gap_region)
    denom = sc["l1_before"] - floor_abs
    gap_closed = float(sc["shrink"] / denom) if denom > 1e-9 else 0.0
    rg = None
    if sc["region_l1_before"] is not None and sc["region_l1_after"] is not None:
        rg = float((sc["region_l1_before"] - sc["region_l1_after"]) / max(sc["region_l1_before"] - floor_abs, 1e-9))
    if pred is not None and em.any():
        beyond = {"beyond_scale_shrink": scale_ref["l1_after"] - sc["l1_after"],
                  "beyond_scale_se": _paired_se(scale_err - abs_residual(ctx.buf.photo, pred), em),
                  "beyond_scale_gap_closed": gap_closed - scale_ref["gap_closed"]}
    else:  # noise: explains variance, not the mean, and has no scale to compare with
        beyond = {"beyond_scale_shrink": None, "beyond_scale_se": None, "beyond_scale_gap_closed": None}
    return {**sc, "gap_closed": gap_closed, "region_gap_closed": rg, **beyond}


def _fold_of_view(ctx: Context, folds) -> np.ndarray:
    out = np.full(ctx.buf.n_views, -1)
    for k, f in enumerate(folds):
        out[list(f.held)] = k
    return out


def scored_prediction(ctx: Context, preds: list[np.ndarray], folds) -> np.ndarray:
    """``[V, H, W, 3]`` the image each view is scored on: from the prediction of the fold
    that holds it out (one fold: that prediction); views no fold holds out keep the base."""
    if len(preds) == 1:
        return preds[0]
    out = ctx.base.copy()
    for pred, f in zip(preds, folds):
        out[list(f.held)] = pred[list(f.held)]
    return out


def _jsonable(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    raise TypeError(type(o))


def _shadow_fn(fitted):
    """Occlusion test against the run's SDF for the near-light extension."""
    from ..geometry.trace import sphere_trace
    from ..nn import array3f

    cfg, model = fitted.cfg, fitted.model

    def occluded(o: np.ndarray, d: np.ndarray, dist: np.ndarray) -> np.ndarray:
        import drjit as dr

        with dr.suspend_grad():
            tr = sphere_trace(model.sdf, array3f(o.T), array3f(d.T), cfg.trace)
            hit = np.array(tr.hit, bool)
            t = np.array(tr.t, np.float32)
        return hit & (t < dist)

    return occluded


__all__ = ["DiagnoseConfig", "diagnose", "luminance"]
