"""The diagnosis's noise floor against the true noise of a synthetic capture.

    python scripts/noise_floor_check.py RUN CAPTURE SECOND_CAPTURE [--buffers PKL] [--json OUT]

CAPTURE is the capture the floor is measured on; SECOND_CAPTURE the same scene and seed
rendered again with another sampler seed
(``invrender.synth(SCENE, OUT, seed=S, sampler_seed=7)``), so that the two photos differ by
their Monte Carlo noise alone: half the squared difference is the noise variance of one.
The floor (``invrender.diagnose.effects.measured_noise`` and ``floor_variance``) is
measured from the residual between CAPTURE and RUN's model, on the training views' object
pixels, as the diagnosis measures it. Both are printed per intensity bin (the measurement's
own bins), with the mean |noise| each gives over the held-out views' scored pixels, the
figure gap closed is divided by, and what the same bins would give with a quadratic noise
model (``quadratic_floor_l1``). The true noise is given as its mean square and as the
median-based variance (median of squares / 0.4549) that the diagnosis's estimator reads:
the two differ where the noise is heavy-tailed (Monte Carlo fireflies). ``--buffers PKL``: the model's buffers pickled by
``scripts/light_resolution_probe.py --keep`` (or written with ``--keep`` here), instead of
rendering them (1.5-2 min).
"""

from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.data import load_dataset
from invrender.diagnose.core import DiagnoseConfig, prepare
from invrender.diagnose.effects import floor_l1, floor_variance, measured_noise
from invrender.diagnose.effects.noise import _noise_pixels

CHI2_1_MEDIAN = 0.4549
"""Median of a chi-square variable with one degree of freedom: median(n^2) / 0.4549 is the
variance of Gaussian noise n, the robust statistic :func:`invrender.diagnose.where.fit_noise` bins."""


def quadratic_floor_l1(ctx, prof, x: np.ndarray) -> float | None:
    """The floor's L1 at the pixels *x* if the same binned white-noise variances were fitted
    by ``a + b x + c x^2`` (non-negative least squares, weighted as :func:`fit_noise` weights
    its line) instead of ``read + shot x``, capped and quantised as the floor is: Monte
    Carlo noise grows faster than linearly, which a line fitted to all bins overshoots at
    the dark end."""
    from scipy.optimize import nnls

    from invrender.diagnose.effects import nominal_variance
    from invrender.diagnose.where import quantisation_variance

    if prof is None:
        return None
    ok = (prof.weight > 0) & np.isfinite(prof.variance) & np.isfinite(prof.intensity)
    if ok.sum() < 3:
        return None
    xs, w = prof.intensity[ok], np.sqrt(prof.weight[ok])
    coef, _ = nnls(np.stack([np.ones_like(xs), xs, xs ** 2], -1) * w[:, None], prof.variance[ok] * w)
    var = np.minimum(coef[0] + coef[1] * x + coef[2] * x ** 2, nominal_variance(ctx, x))
    if not ctx.buf.hdr:
        var = var + quantisation_variance(x)
    return float(np.sqrt(2 / np.pi * var).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("capture")
    ap.add_argument("second_capture")
    ap.add_argument("--buffers", type=Path, default=None, help="pickled ModelBuffers to reuse")
    ap.add_argument("--keep", type=Path, default=None, help="pickle the buffers to this file")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    cfg = DiagnoseConfig(effects=(), model_limits=False)
    buffers = pickle.loads(args.buffers.read_bytes()) if args.buffers else None
    prep = prepare(args.run, args.capture, cfg, buffers=buffers)
    if args.keep:
        args.keep.write_bytes(pickle.dumps(prep.buffers))
    ctx = prep.context(cfg)
    second = load_dataset(args.second_capture)
    photo2 = np.asarray(second.images, np.float64)[..., :3]  # [V, H, W, 3] linear
    if photo2.shape != ctx.buf.photo.shape:
        raise SystemExit(f"{args.second_capture}: images {photo2.shape} do not match {args.capture}'s "
                         f"{ctx.buf.photo.shape}; render it from the same scene, seed and resolution")
    photo1 = ctx.buf.photo.astype(np.float64)
    true_var = 0.5 * (photo1 - photo2) ** 2  # [V, H, W, 3]

    nm = measured_noise(ctx)
    prof = nm.profile
    valid = _noise_pixels(ctx)
    x = ctx.base[valid].reshape(-1)
    tv = true_var[valid].reshape(-1)
    rows = []
    if prof is not None:
        order = np.argsort(prof.intensity)
        edges = np.concatenate([[-np.inf], 0.5 * (prof.intensity[order][1:] + prof.intensity[order][:-1]), [np.inf]])
        for i, b in enumerate(order):
            sel = (x >= edges[i]) & (x < edges[i + 1])
            rows.append({"intensity": float(prof.intensity[b]), "estimated_white_variance": float(prof.variance[b]),
                         "pixel_scale_variance": (None if prof.pixel_variance is None
                                                  else float(prof.pixel_variance[b])),
                         "model_variance": float(nm.variance(np.array([prof.intensity[b]]))[0]),
                         "floor_variance": float(floor_variance(ctx, np.array([prof.intensity[b]]))[0]),
                         "true_variance": float(tv[sel].mean()) if sel.any() else None,
                         # what a median-based estimator sees of the same noise (as fit_noise's bins)
                         "true_variance_median": float(np.median(tv[sel]) / CHI2_1_MEDIAN) if sel.any() else None})
    em = ctx.split.eval_mask()
    base_em = ctx.base[em].astype(np.float64)
    out = {
        "run": args.run, "capture": args.capture, "second_capture": args.second_capture,
        "noise_model": {"read": nm.read, "shot": nm.shot, "pixel_channels": nm.n_pixels},
        "bins": rows,
        "scored_pixels": int(em.sum()),
        "floor_l1": floor_l1(ctx, base_em),
        "true_noise_l1": float(np.abs(photo1 - photo2)[em].mean() / np.sqrt(2)),
        # the floor a median-based estimator would give if the residual had no structure: the
        # true noise's median-based variance per bin, interpolated at each scored pixel
        "median_based_floor_l1": (None if not rows else float(np.sqrt(2 / np.pi * np.interp(
            base_em, [r["intensity"] for r in rows], [r["true_variance_median"] or 0.0 for r in rows])).mean())),
        "quadratic_floor_l1": quadratic_floor_l1(ctx, prof, base_em),
        "heldout_l1": float(np.abs(ctx.residual[em]).mean()),
    }
    print("intensity  estimated  pixel-scale  model fit  floor      true: mean  median-based")

    def f(v):
        return "    -    " if v is None else f"{v:.3e}"
    for r in rows:
        print(f"{r['intensity']:9.4f}  {f(r['estimated_white_variance'])}  {f(r['pixel_scale_variance'])}    "
              f"{f(r['model_variance'])}  {f(r['floor_variance'])}  {f(r['true_variance'])}  {f(r['true_variance_median'])}")
    print(f"held-out scored pixels: L1 {out['heldout_l1']:.5f}, floor {out['floor_l1']:.5f}, "
          f"true noise {out['true_noise_l1']:.5f} (median-based, without structure: {out['median_based_floor_l1']:.5f}); "
          f"the floor with a quadratic noise model: {out['quadratic_floor_l1']}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
