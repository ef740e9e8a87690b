"""How much of the old path-traced anisotropic layer was Monte Carlo noise (docs/benchmarks.md,
round of 2026-12-17, second session). It needs the `render_layers` of commit 4a824ac, which
rendered the anisotropic layers (they were removed after this measurement):

    git worktree add /tmp/wt-old 4a824ac
    PYTHONPATH=/tmp/wt-old python scripts/probe_pathtraced_anisotropy_noise.py RUN CASE

Renders the layers twice, with different seeds, and prints per principal axis the
correlation of the two (anisotropic - direct) differences over the interior training pixels
(the share of their variance that is signal), their correlation with the residual and with
the capture's true effect (`gt/effect`), and the least-squares weight of the residual on
the difference, plainly and with the second render as an instrument.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.data.image_io import read_exr
from invrender.diagnose import pathtraced
from invrender.diagnose.core import DiagnoseConfig, make_context, prepare
from invrender.diagnose.effects import corr
from invrender.diagnose.effects.base import _interior
from invrender.diagnose.where import luminance


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("case")
    args = ap.parse_args()
    cfg = DiagnoseConfig()
    prep = prepare(args.run, args.case, DiagnoseConfig(effects=()), quiet=True)  # the layers are made below
    fitted = prep.fitted
    views = list(range(prep.buffers.n_views))
    first = pathtraced.render_layers(fitted, views, cfg.pathtrace_spp, cfg.bounces)
    ids = fitted.vs.view_ids
    fitted.vs.view_ids = [int(v) + 7919 for v in ids]  # the layers' seed is the view id
    second = pathtraced.render_layers(fitted, views, cfg.pathtrace_spp, cfg.bounces)
    fitted.vs.view_ids = ids
    ctx = make_context(prep.buffers, cfg, layers=first)
    buf, split = ctx.buf, ctx.split
    m = split.train_mask() & _interior(ctx)
    res = luminance(ctx.residual)[m]
    gt = luminance(np.stack([read_exr(Path(args.case) / "gt" / "effect" / f"{v:04d}.exr")[..., :3]
                             for v in buf.view_ids]))[m]
    print(f"correlation of the residual with the true effect: {corr(res, gt):.3f}")
    for i in range(3):
        d1 = luminance(first.anisotropic[i] - first.direct)[m]
        d2 = luminance(second.anisotropic[i] - second.direct)[m]
        print(f"axis {i} {np.round(first.axes[i], 3)}: corr(d1, d2) {corr(d1, d2):.3f}, corr(d1, true) "
              f"{corr(d1, gt):.3f}, corr(residual, d1) {corr(res, d1):.3f}; weight: least squares "
              f"{(d1 * res).sum() / (d1 * d1).sum():.3f}, instrumental {(d2 * res).sum() / (d2 * d1).sum():.3f}")


if __name__ == "__main__":
    main()
