"""How far a capture's cameras (or a diagnosis's refined ones) are from the true cameras.

    python scripts/camera_error.py CAPTURE TRUTH [--cameras CAMERAS.npz] [--holdout-every 8]

CAPTURE gives the views (their numbers and intrinsics) and, without ``--cameras``, the
cameras measured; ``--cameras`` measures an IDR/DTU ``cameras.npz`` instead, such as the
diagnosis's ``pose_error/cameras.npz``. TRUTH is a capture of the same views with the true
cameras (on the synthetic validation: the scene's clean capture). Prints, for the training
views, the held-out views (every ``--holdout-every``-th, as the fit holds them out) and all
views, the median over the views of the median px between the points of the sphere of radius
0.5 imaged by both, each group of cameras first mapped onto the true ones by a similarity
(``invrender.camera.pinhole.rig_reprojection_px``).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.camera.pinhole import rig_reprojection_px
from invrender.data import load_dataset
from invrender.data.viewset import decompose_projection

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("capture")
ap.add_argument("truth")
ap.add_argument("--cameras", default=None, help="an IDR/DTU cameras.npz to measure instead of the capture's")
ap.add_argument("--holdout-every", type=int, default=8)
args = ap.parse_args()

written, truth = load_dataset(args.capture), load_dataset(args.truth)
if truth.view_ids != written.view_ids:
    raise SystemExit(f"{args.truth} has views {truth.view_ids[:5]}...; {args.capture} has {written.view_ids[:5]}...: "
                     "give a capture of the same views")
c2w = written.c2w
if args.cameras:
    with np.load(args.cameras) as npz:
        c2w = np.stack([decompose_projection(npz[f"world_mat_{n}"] @ npz[f"scale_mat_{n}"])[1]
                        for n in written.view_ids])
views = np.arange(written.n_views)
groups = {"train": views[views % args.holdout_every != 0], "held_out": views[views % args.holdout_every == 0],
          "all": views}
print(json.dumps({name: round(float(np.median(rig_reprojection_px(c2w[g], truth.c2w[g], written.K[g]))), 3)
                  for name, g in groups.items()}))
