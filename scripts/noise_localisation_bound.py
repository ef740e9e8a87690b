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

and, to weigh a floor that is not the same in every colour direction:

* the white residual's variance along each pixel's colour (the model's radiance direction)
  and per dimension orthogonal to it (Immerkaer's high-pass, median of squares, on the
  interior), and the share of it the same in every direction (the `noise` signature's
  `isotropic_share`, here on the scored views). Monte Carlo noise of an RGB path tracer is
  almost all along the colour (every channel follows the same paths); a sensor's noise is
  the same in every direction. This part is printed for any capture, not only noise ones;
* a colour-aware posterior E|n| (n isotropic with the report's fitted extra variance
  ``extra_read + extra_shot x`` per channel, the floor's variance split ``--floor-along``
  along the colour and the rest equally over the other two directions): a prototype of the
  map, not what `invrender diagnose` writes.

    python scripts/noise_localisation_bound.py [--floor-along 0.99] DIAGNOSIS CASE [...]

Needs a diagnosis written with the residual maps (`residual/NNNN.exr`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (before drjit: picks a working libLLVM)
from invrender.data.image_io import read_exr
from invrender.diagnose.effects import ColourSplit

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
    views = _views(rep)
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


def _views(rep: dict) -> list[int]:
    return rep["gap"]["view_ids"] if rep["gap"]["scoring"].startswith("two-fold") else rep["gap"]["heldout_views"]


def _residual(diag: Path, case: Path, vid: int):
    res = read_exr(diag / "residual" / f"{vid:04d}.exr", names=("R", "G", "B", "domain"))
    photo = read_exr(case / "image_hdr" / f"{vid:04d}.exr")[..., :3]
    return res[..., :3], res[..., 3] > 0, np.maximum(photo - res[..., :3], 1e-4)


def channel_structure(diag: Path, case: Path) -> dict:
    """The white residual's variance along the pixels' colour and per orthogonal dimension."""
    from scipy import ndimage

    from invrender.diagnose.where import immerkaer_highpass

    rep = json.loads((diag / "report.json").read_text())
    along, orth = [], []
    for vid in _views(rep):
        r, domain, x = _residual(diag, case, vid)
        hp = immerkaer_highpass(r[None])[0]
        m = ndimage.binary_erosion(domain, iterations=3) & (x.min(-1) > 0.02)
        c = x[m] / np.linalg.norm(x[m], axis=-1, keepdims=True)
        p = (hp[m] * c).sum(-1)
        along.append(np.median(p**2) / 0.4549)
        orth.append(np.median(((hp[m] - p[:, None] * c) ** 2).sum(-1)) / 1.386)  # chi2(2) median: 2 ln 2 per dim
    a, o = float(np.mean(along)), float(np.mean(orth))
    return {"along": a, "orthogonal_per_dim": o, "share_along": a / (a + 2 * o),
            "isotropic_share": ColourSplit(a, o).isotropic_share}


def colour_aware(diag: Path, case: Path, floor_along: float) -> float:
    """Top-10 % IoU of the colour-aware posterior E|n| (see the module docstring)."""
    from scipy import ndimage

    rep = json.loads((diag / "report.json").read_text())
    params = [e for e in rep["effects"] if e["name"] == "noise"][0]["params"]
    prof = rep["noise"]["profile"]
    xi, fv = np.array(prof["intensity"]), np.array(prof["floor_variance"])
    eye = np.eye(3)
    ious = []
    for vid in _views(rep):
        target = np.abs(read_exr(case / "gt" / "effect" / f"{vid:04d}.exr")[..., :3]).mean(-1)
        r, domain, x = _residual(diag, case, vid)
        r_white = r - np.stack([ndimage.gaussian_filter(r[..., k], 2.0) for k in range(3)], -1)
        v_floor = 3.0 * np.exp(np.interp(np.log(x.mean(-1)), np.log(xi), np.log(fv)))  # over the 3 channels
        c = x / np.linalg.norm(x, axis=-1, keepdims=True)
        P = c[..., :, None] * c[..., None, :]
        cov_f = v_floor[..., None, None] * (floor_along * P + (1.0 - floor_along) * (eye - P) / 2.0)
        cov_n = (params["extra_read_variance"] + params["extra_shot_variance_per_unit"] * x)[..., :, None] * eye
        gain = cov_n @ np.linalg.inv(cov_n + cov_f)
        mu = (gain @ r_white[..., :, None])[..., 0]
        var = np.diagonal(cov_n - gain @ cov_n, axis1=-2, axis2=-1)
        ious.append(top_iou(np.where(domain, folded_mean(mu, var).mean(-1), 0.0), target))
    return float(np.mean(ious))


def main(argv: list[str]) -> None:
    floor_along = 0.99
    if len(argv) >= 2 and argv[0] == "--floor-along":
        floor_along, argv = float(argv[1]), argv[2:]
    if len(argv) < 2 or len(argv) % 2:
        raise SystemExit(__doc__)
    for diag, case in zip(argv[0::2], argv[1::2]):
        diag, case = Path(diag), Path(case)
        ch = channel_structure(diag, case)
        line = (f"{diag}: white residual along the colour {ch['along']:.2e}, orthogonal {ch['orthogonal_per_dim']:.2e}"
                f" per dimension ({ch['share_along']:.3f} along; isotropic share {ch['isotropic_share']:.3f},"
                f" the `noise` signature's statistic)")
        if (case / "gt" / "scene.json").exists() and "noise" in json.loads(
                (case / "gt" / "scene.json").read_text()).get("effect_params", {}):
            b = bound(diag, case)
            line += (f"; {b['views']} views; where/ {b['where']:.3f}; true std {b['true_std']:.3f}; posterior with the"
                     f" true noise {b['posterior_true_noise']:.3f} (floor {b['posterior_floor_c']} x)")
            rep = json.loads((diag / "report.json").read_text())
            if "extra_read_variance" in next(e for e in rep["effects"] if e["name"] == "noise")["params"]:
                line += (f"; colour-aware posterior, floor {floor_along:g} along the colour,"
                         f" {colour_aware(diag, case, floor_along):.3f}")
            else:
                line += "; no colour-aware posterior (the report predates the fitted extra noise)"
        print(line)


if __name__ == "__main__":
    main(sys.argv[1:])
