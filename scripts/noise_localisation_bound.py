"""How well can any map localise a synthetic capture's sensor noise? The bound behind the
`noise` effect's localisation IoU.

    python scripts/noise_localisation_bound.py DIAGNOSIS CASE [DIAGNOSIS CASE ...]

For a `noise` capture, `gt/effect` is the noise image itself, so the top 10 % of |gt/effect|
(the validation's localisation target) is partly chance. Per pair this prints, on the views
the report scored, the top-10 % IoU (as `validate_diagnosis.py` computes it) of

* the diagnosis's own `where/` map;
* the true noise std, sqrt(read + shot x) with the capture's own parameters
  (`gt/scene.json`) at its noise-free radiance x = photo - noise: the best map that ignores
  the residual;
* the posterior E|n| given the residual (its part the 2 px Gaussian leaves, as the `noise`
  map uses) with the true noise variance and, for the floor, the best of a grid of shot-like
  variances c x: the best map of that form.

Needs a diagnosis written with the residual maps (`residual/NNNN.exr`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (before drjit: picks a working libLLVM)
from invrender.data.image_io import read_exr

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validate_diagnosis import top_iou  # noqa: E402

FLOOR_GRID = (0.001, 0.002, 0.004, 0.008, 0.016)
"""Shot-like floor variances c (variance c x) the posterior is tried with."""


def folded_mean(mu: np.ndarray, var: np.ndarray) -> np.ndarray:
    from scipy.special import erf

    sd = np.sqrt(np.maximum(var, 1e-20))
    return sd * np.sqrt(2 / np.pi) * np.exp(-0.5 * (mu / sd) ** 2) + mu * erf(mu / (np.sqrt(2) * sd))


def bound(diag: Path, case: Path) -> dict:
    from scipy import ndimage

    rep = json.loads((diag / "report.json").read_text())
    views = rep["gap"]["view_ids"] if rep["gap"]["scoring"].startswith("two-fold") else rep["gap"]["heldout_views"]
    params = json.loads((case / "gt" / "scene.json").read_text())["effect_params"].get("noise")
    if params is None:
        raise SystemExit(f"{case}: not a noise capture (gt/scene.json has no noise parameters)")
    own, std, post = [], [], {c: [] for c in FLOOR_GRID}
    for vid in views:
        noise = read_exr(case / "gt" / "effect" / f"{vid:04d}.exr")[..., :3]
        target = np.abs(noise).mean(-1)
        res = read_exr(diag / "residual" / f"{vid:04d}.exr", names=("R", "G", "B", "domain"))
        r, domain = res[..., :3], res[..., 3] > 0
        photo = read_exr(case / "image_hdr" / f"{vid:04d}.exr")[..., :3]
        x_true, x_model = np.maximum(photo - noise, 0.0), np.maximum(photo - r, 0.0)
        own.append(top_iou(read_exr(diag / "where" / f"{vid:04d}.exr", names=("Y",))[..., 0], target))
        std.append(top_iou(np.sqrt(params["read"] + params["shot"] * x_true).mean(-1), target))
        r_white = r - np.stack([ndimage.gaussian_filter(r[..., k], 2.0) for k in range(3)], -1)
        var_n = params["read"] + params["shot"] * x_model
        for c in FLOOR_GRID:
            var_f = c * x_model + 1e-6
            k = var_n / (var_n + var_f)
            post[c].append(top_iou(np.where(domain, folded_mean(k * r_white, k * var_f).mean(-1), 0.0), target))
    best = max(post, key=lambda c: np.mean(post[c]))
    return {"views": len(views), "where": float(np.mean(own)), "true_std": float(np.mean(std)),
            "posterior_true_noise": float(np.mean(post[best])), "posterior_floor_c": best}


def main(argv: list[str]) -> None:
    if len(argv) < 2 or len(argv) % 2:
        raise SystemExit(__doc__)
    for diag, case in zip(argv[0::2], argv[1::2]):
        b = bound(Path(diag), Path(case))
        print(f"{diag}: {b['views']} views; where/ {b['where']:.3f}; true std {b['true_std']:.3f}; "
              f"posterior with the true noise {b['posterior_true_noise']:.3f} (floor {b['posterior_floor_c']} x)")


if __name__ == "__main__":
    main(sys.argv[1:])
