"""How far a capture's `gt/effect` maps can be trusted as the localisation reference, and
what of the effect the photos let a map see.

    python scripts/effect_map_reliability.py CASE DIAGNOSIS [--twin DIR] [--sampler-seed 7]

* **Reference noise.** `gt/effect` is E[with] - E[without], both rendered at the scene's
  `effect_spp`. Where the two renders cannot share their samples (a thin lens, another
  BSDF), the map carries Monte Carlo noise of its own. The script synthesises a twin of CASE
  (the same scene, effect, strength and seed, other render samples: `synth(...,
  sampler_seed=...)`; into `--twin`, default `CASE-twin`, reused when present) and prints
  the top-10 % IoU of the two references (1 for a noise-free one) and of the diagnosis's
  `where/` maps against each and against their mean.
* **What the photos show of it.** The residual the diagnosis saw (`residual/`, photo -
  model) is the effect plus everything else (`e`: the model's error and the photo's own
  render noise). Printed: the standard deviation inside the mask (eroded 3 px) of the
  effect and of `e`, each after a 2-px Gaussian high-pass, and the IoU with the reference of
  |effect + high-pass(e)|: a map that knew the effect's smooth part exactly and saw its fine
  part through `e`. Where the effect's fine part is smaller than `e`'s, no map can tell it
  apart pixel by pixel; a map that weighs pixels by where the effect is expected to be
  strong (the `noise` extension's posterior) can still do better than this.

* **The true lens** (``--lens-oracle``, defocus captures only). A clean twin of CASE (the
  same scene and seed, no effect, at ``--oracle-spp`` samples: `CASE-neutral`, reused when
  present) blurred by the generator's own thin lens: a disk of radius
  f_px x (aperture / camera distance) x |1 - z_focus / z| pixels at each pixel's true depth
  (`gt/depth`; outside the object, the largest radius within 4 px), the lens focused on the
  object centre (:data:`invrender.synthetic.capture.DEFOCUS_APERTURE`). Printed: its IoU with
  the reference, with the two references' mean and with `where/`: how well the effect
  itself, without render noise, scores against the reference, and how close the diagnosis's
  map is to it.

Scored on the diagnosis's held-out views, as `scripts/validate_diagnosis.py` scores them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (before drjit / mitsuba)
from invrender import synth
from invrender.data.image_io import read_exr, read_exr_channels, read_mask

from validate_diagnosis import ROOT, top_iou  # the validation's own localisation score


def highpass(img: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    from scipy import ndimage

    return img - np.stack([ndimage.gaussian_filter(img[..., c], sigma) for c in range(img.shape[-1])], -1)


DISK_RADII = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)
"""Radii (pixels) of the disk-blur stack the lens oracle interpolates in."""


def disk_kernel(radius: float) -> np.ndarray:
    """A normalised disk of *radius* pixels, its edge pixels weighted by coverage (4 x 4 sub-samples)."""
    n = int(np.ceil(radius)) + 1
    yy, xx = np.mgrid[-n:n + 1, -n:n + 1].astype(np.float64)
    k = np.zeros(yy.shape)
    for a in np.linspace(-0.375, 0.375, 4):
        for b in np.linspace(-0.375, 0.375, 4):
            k += (yy + a) ** 2 + (xx + b) ** 2 <= max(radius, 0.5) ** 2
    return k / k.sum()


def lens_blur(img: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """``[H, W, 3]`` *img* blurred by a disk whose radius ``[H, W]`` varies per pixel
    (linear interpolation between the blurs of :data:`DISK_RADII`)."""
    from scipy import ndimage

    stack = [img if r == 0 else np.stack([ndimage.convolve(img[..., c], disk_kernel(r), mode="nearest")
                                          for c in range(3)], -1) for r in DISK_RADII]
    rad = np.array(DISK_RADII)
    radius = np.clip(radius, 0.0, rad[-1])
    i = np.clip(np.searchsorted(rad, radius) - 1, 0, len(rad) - 2)
    t = (radius - rad[i]) / (rad[i + 1] - rad[i])
    out = np.zeros_like(img)
    for k in range(len(rad) - 1):
        sel = i == k
        out += np.where(sel, 1 - t, 0)[..., None] * stack[k] + np.where(sel, t, 0)[..., None] * stack[k + 1]
    return out


def lens_oracle(case: Path, scene: dict, neutral: Path, view: int) -> np.ndarray:
    """``[H, W]`` |the generator's thin lens applied to the clean render - the clean render|, channel mean."""
    from scipy import ndimage

    from invrender.synthetic.capture import DEFOCUS_APERTURE

    name = f"{view:04d}.exr"
    img = read_exr(neutral / "image_hdr" / name)[..., :3].astype(np.float64)
    z = read_exr_channels(case / "gt" / "depth" / name)["Z"].astype(np.float64)
    c2w = np.array(scene["c2w_true"][view])
    z_focus = float(np.linalg.norm(c2w[:3, 3] - np.array(scene["bounding_sphere"]["center"])))
    f_px = float(scene["intrinsics"][0][0])
    hit = np.isfinite(z) & (z > 0)
    coc = np.where(hit, np.abs(1.0 - z_focus / np.where(hit, z, 1.0)), 0.0)
    coc = np.maximum(coc, ndimage.grey_dilation(coc, size=(9, 9)))  # the object's blur spreads over its outline
    radius = f_px * DEFOCUS_APERTURE * scene["effects"]["defocus"]["strength"] * coc
    return np.abs(lens_blur(img, radius) - img).mean(-1)


def main() -> None:
    from scipy import ndimage

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", type=Path)
    ap.add_argument("diagnosis", type=Path)
    ap.add_argument("--twin", type=Path, default=None)
    ap.add_argument("--sampler-seed", type=int, default=7)
    ap.add_argument("--lens-oracle", action="store_true", help="defocus: also score the generator's own lens "
                    "applied to a clean render (module docstring)")
    ap.add_argument("--oracle-spp", type=int, default=256)
    args = ap.parse_args()
    scene = json.loads((args.case / "gt" / "scene.json").read_text())
    effects = {name: e["strength"] for name, e in scene["effects"].items()}
    if not effects:
        raise SystemExit(f"{args.case}: a clean capture has no effect map")
    twin = args.twin or args.case.with_name(args.case.name + "-twin")
    if not (twin / "gt" / "scene.json").exists():
        synth(ROOT / "scenes" / f"{scene['scene']['name']}.toml", twin, effects=effects, seed=scene["seed"],
              sampler_seed=args.sampler_seed, quiet=True, overwrite=True)
    neutral = None
    if args.lens_oracle:
        if "defocus" not in effects:
            raise SystemExit(f"{args.case}: --lens-oracle needs a defocus capture (it has {', '.join(effects)})")
        neutral = args.case.with_name(args.case.name + "-neutral")
        if not (neutral / "gt" / "scene.json").exists():
            synth(ROOT / "scenes" / f"{scene['scene']['name']}.toml", neutral, seed=scene["seed"], spp=args.oracle_spp,
                  quiet=True, overwrite=True)
    rep = json.loads((args.diagnosis / "report.json").read_text())
    acc: dict[str, list[float]] = {}
    for v in rep["gap"]["heldout_views"]:
        name = f"{v:04d}.exr"
        g1, g2 = read_exr(args.case / "gt" / "effect" / name), read_exr(twin / "gt" / "effect" / name)
        a1, a2, am = np.abs(g1).mean(-1), np.abs(g2).mean(-1), np.abs(0.5 * (g1 + g2)).mean(-1)
        where = read_exr(args.diagnosis / "where" / name, names=("Y",))[..., 0]
        ch = read_exr_channels(args.diagnosis / "residual" / name)
        residual = np.stack([ch["R"], ch["G"], ch["B"]], -1)
        e = residual - g1
        inner = ndimage.binary_erosion(read_mask(args.case / "mask" / f"{v:04d}.png")[0], iterations=3)
        for key, val in {
            "reference vs twin": top_iou(a1, a2),
            "where vs reference": top_iou(where, a1),
            "where vs twin": top_iou(where, a2),
            "where vs their mean": top_iou(where, am),
            "|photo - model| vs reference": top_iou(np.abs(residual).mean(-1), a1),
            "|effect + high-pass(e)| vs reference": top_iou(np.abs(g1 + highpass(e)).mean(-1), a1),
            "std of high-pass(effect), mask": float(highpass(g1)[inner].std()),
            "std of high-pass(e), mask": float(highpass(e)[inner].std()),
        }.items():
            acc.setdefault(key, []).append(val)
        if neutral is not None:
            oracle = lens_oracle(args.case, scene, neutral, v)
            for key, val in {"true lens vs reference": top_iou(oracle, a1),
                             "true lens vs the references' mean": top_iou(oracle, am),
                             "where vs true lens": top_iou(where, oracle)}.items():
                acc.setdefault(key, []).append(val)
    print(f"{args.case.name} (diagnosis {args.diagnosis}, {len(rep['gap']['heldout_views'])} views; twin {twin})")
    for key, vals in acc.items():
        print(f"  {key:40s} {np.mean(vals):.3f}")


if __name__ == "__main__":
    main()
