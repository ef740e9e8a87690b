"""Held-out L1 of a fitted run's model image under three pixel footprints.

    python scripts/measure_pixel_footprint.py RUN DATASET [RUN DATASET ...] [--sigma 0.5]

The model's buffers are rendered once per run (:func:`render_buffers`). The footprints:

* ``none``: point-sampled radiance over the area-sampled coverage (2 x 2 rays per pixel);
* ``coverage too``: the footprint of the diagnosis before it was changed: the Gaussian
  applied to the coverage as well as to the radiance, which blurs the silhouette twice;
* ``radiance``: :func:`invrender.diagnose.buffers.pixel_filtered`, the Gaussian applied to
  the radiance inside the object, the coverage unchanged.

Every footprint is scored on the same pixels: the held-out pixels of the unfiltered
buffers' analysis domain, and of them the band within 2 px of the photo's silhouette.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import invrender  # noqa: F401  (sets up libLLVM before drjit)


def coverage_too(buf, sigma: float):
    """The earlier footprint: ``coverage' = G * coverage``, ``radiance' = G * (coverage radiance) / coverage'``."""
    from scipy import ndimage

    cov = ndimage.gaussian_filter(buf.coverage, (0, sigma, sigma), mode="nearest")
    out = {"coverage": cov}
    for name in ("radiance", "radiance_unshadowed", "diffuse", "specular"):
        layer = ndimage.gaussian_filter(getattr(buf, name) * buf.coverage[..., None], (0, sigma, sigma, 0), mode="nearest")
        out[name] = np.where(cov[..., None] > 1e-4, layer / np.maximum(cov[..., None], 1e-4), getattr(buf, name))
    return dataclasses.replace(buf, **out)


def main() -> None:
    from invrender.diagnose.buffers import load_fitted_run, pixel_filtered, render_buffers
    from invrender.diagnose.effects import Context
    from invrender.diagnose.where import make_split, silhouette_distance

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="RUN DATASET pairs")
    ap.add_argument("--sigma", type=float, default=0.5)
    args = ap.parse_args()
    if len(args.pairs) % 2:
        ap.error("give RUN DATASET pairs")
    print(f"{'dataset':48s} {'none':>16s} {'coverage too':>16s} {'radiance':>16s}   (held-out L1 / silhouette band)")
    for run, dataset in zip(args.pairs[::2], args.pairs[1::2]):
        buf = render_buffers(load_fitted_run(run, dataset), quiet=True)
        split = make_split(buf)
        em = split.eval_mask()
        band = em & (silhouette_distance(buf.mask) <= 2.0)
        cells = []
        for b in (buf, coverage_too(buf, args.sigma), pixel_filtered(buf, args.sigma)):
            err = np.abs(b.photo - Context(b, split, 0.0, 0.0).base)
            cells.append(f"{err[em].mean():.5f}/{err[band].mean():.4f}")
        print(f"{dataset[-48:]:48s} " + " ".join(f"{c:>16s}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
