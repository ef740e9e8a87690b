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


def main() -> None:
    from scipy import ndimage

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", type=Path)
    ap.add_argument("diagnosis", type=Path)
    ap.add_argument("--twin", type=Path, default=None)
    ap.add_argument("--sampler-seed", type=int, default=7)
    args = ap.parse_args()
    scene = json.loads((args.case / "gt" / "scene.json").read_text())
    effects = {name: e["strength"] for name, e in scene["effects"].items()}
    if not effects:
        raise SystemExit(f"{args.case}: a clean capture has no effect map")
    twin = args.twin or args.case.with_name(args.case.name + "-twin")
    if not (twin / "gt" / "scene.json").exists():
        synth(ROOT / "scenes" / f"{scene['scene']['name']}.toml", twin, effects=effects, seed=scene["seed"],
              sampler_seed=args.sampler_seed, quiet=True, overwrite=True)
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
    print(f"{args.case.name} (diagnosis {args.diagnosis}, {len(rep['gap']['heldout_views'])} views; twin {twin})")
    for key, vals in acc.items():
        print(f"  {key:40s} {np.mean(vals):.3f}")


if __name__ == "__main__":
    main()
