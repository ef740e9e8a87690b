"""The albedo-contrast statistic of an absorbed tone curve (``ToneCurve.baked_contrast``) on
fitted runs, about each cell's neighbourhood and about the material means, on the fitted
albedo and, for synthetic captures, on the capture's true albedo against the model's light.

    python scripts/albedo_contrast_probe.py RUN CASE [RUN CASE ...] [--radius 0.5 1e3] [--truth]

RUN is a fitted run (material stage), CASE the capture it was fitted to. ``--radius``: the
values of ``CONTRAST_RADIUS`` (fractions of the object's rms radius; 1e3 takes every cell
about its material's mean over the whole object). ``--truth``: also the same regression with
the albedo read from CASE/gt/albedo (the model's irradiance kept: its diffuse radiance is
scaled by truth / fitted albedo). Prints beta +- its jackknife standard error per run.
Rendering each run's buffers takes 1.5-6 min on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
import invrender.diagnose.effects.camera as camera
from invrender.data.image_io import read_exr
from invrender.diagnose.core import DiagnoseConfig, make_context, prepare


def beta(buf, radius: float) -> tuple[float, float]:
    saved = camera.CONTRAST_RADIUS
    try:
        camera.CONTRAST_RADIUS = radius
        b = camera.ToneCurve.baked_contrast(make_context(buf))
    finally:
        camera.CONTRAST_RADIUS = saved
    return b["beta"], b["beta_se"]


def with_true_albedo(buf, case: Path):
    """*buf* with the capture's true albedo and the model's own irradiance."""
    truth = np.stack([read_exr(case / "gt" / "albedo" / f"{i:04d}.exr") for i in buf.view_ids]).astype(np.float32)
    truth = np.where(buf.hit[..., None], truth, buf.albedo)
    ratio = np.where(buf.albedo > 1e-3, truth / np.maximum(buf.albedo, 1e-3), 1.0)
    return dataclasses.replace(buf, albedo=truth, diffuse=(buf.diffuse * ratio).astype(np.float32))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="RUN CASE pairs")
    ap.add_argument("--radius", type=float, nargs="+", default=[camera.CONTRAST_RADIUS, 1e3])
    ap.add_argument("--truth", action="store_true")
    args = ap.parse_args()
    if len(args.pairs) % 2:
        ap.error("give RUN CASE pairs")
    for run, case in zip(args.pairs[::2], args.pairs[1::2]):
        buf = prepare(run, case, DiagnoseConfig(effects=("tone_curve",)), quiet=True).buffers
        sources = [("fitted", buf)] + ([("true", with_true_albedo(buf, Path(case)))] if args.truth else [])
        for label, b in sources:
            cells = ", ".join(f"radius {r:g}: {m:+.3f} +- {se:.3f}" for r in args.radius for m, se in [beta(b, r)])
            print(f"{Path(run).name} {label} albedo: {cells}", flush=True)


if __name__ == "__main__":
    main()
