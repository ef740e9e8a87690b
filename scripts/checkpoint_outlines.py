"""How far a fit's outline lies outside the masks, at each of its checkpoints.

    python scripts/checkpoint_outlines.py RUN [CKPT ...] [--every 4]

For each checkpoint of RUN (default: all of `RUN/checkpoints/ckpt-*.npz`) renders every
`--every`-th view of the run's dataset at 4 stratified rays per pixel and prints the mean
`outline_offset_px` (the render's coverage against the mask: positive when the surface is
too large) and mask IoU over those views. Training and held-out views alike: it follows
the fit's silhouettes through training, where `invrender eval` scores the end on the
held-out views. About 4 s per checkpoint for 8 views of 128 x 128 on 2 cores.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (before drjit / mitsuba)
from invrender.metrics import iou, outline_offset_px
from invrender.optim.evaluate import read_run_config
from invrender.optim.trainer import model_from_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("ckpts", nargs="*", help="checkpoint file names under RUN/checkpoints (default: all)")
    ap.add_argument("--every", type=int, default=4, help="every k-th view of the dataset")
    args = ap.parse_args()
    run = args.run
    names = args.ckpts or [p.name for p in sorted((run / "checkpoints").glob("ckpt-*.npz"))]
    cfg = read_run_config(run)
    vs = cfg.data.load(json.loads((run / "config.json").read_text())["dataset"])
    views = list(range(0, vs.n_views, args.every))
    h, w = vs.resolution
    print("| checkpoint | outline offset (px), mean [min, max] | mask IoU |")
    print("|---|---|---|")
    for name in names:
        model = model_from_checkpoint(cfg, vs.K[views], vs.c2w[views], run / "checkpoints" / name)
        offsets, ious = [], []
        for v in views:
            r = model.render_camera(vs.K[v], vs.c2w[v], h, w, spp=4, edge_spp=0)
            offsets.append(outline_offset_px(r["hit"], vs.masks[v]))
            ious.append(iou(r["hit"] >= 0.5, vs.masks[v]))
        print(f"| `{name}` | {np.mean(offsets):+.3f} [{min(offsets):+.2f}, {max(offsets):+.2f}] | {np.mean(ious):.4f} |",
              flush=True)


if __name__ == "__main__":
    main()
