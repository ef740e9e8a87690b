"""The `pose_error` signature's parts on captures diagnosed against one fitted run.

    python scripts/pose_signature.py RUN CAPTURE [CAPTURE ...]

For each capture (every view scored as another capture's, as `diagnose` does for photos the
run was not fitted to) prints the median over the views of: the whole-image warp's motion
(the extension's), the outline warp's motion (the model's coverage onto the photo's mask,
after the outline's offset is taken out), the outline's offset, and the motion the two
agree on (the signature). No extension is fitted; the model is rendered once per set of
cameras (about 2 minutes for 32 views of 128 x 128 on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (before drjit / mitsuba)
from invrender.data import load_dataset
from invrender.diagnose.buffers import load_fitted_run, render_buffers, with_photos
from invrender.diagnose.core import DiagnoseConfig, make_context
from invrender.diagnose.effects import LIBRARY


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("captures", nargs="+")
    args = ap.parse_args()
    cfg, pose = DiagnoseConfig(), LIBRARY["pose_error"]
    cache: dict = {}
    print("| capture | whole-image warp | outline warp | outline offset | agreed (signature) |")
    print("|---|---|---|---|---|")
    for case in args.captures:
        vs = load_dataset(case)
        key = vs.c2w.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = render_buffers(load_fitted_run(Path(args.run), case), quiet=True, anisotropy=False)
        buf = dataclasses.replace(with_photos(cache[key], vs), independent=True)
        ctx = make_context(buf, cfg)
        sil = pose.silhouette_motion(ctx)
        ok = sil["valid"]
        image = pose._fit(ctx)[3]
        agreed = pose.agreed_motion(ctx)
        print(f"| `{Path(case).name}` | {np.median(image):.3f} | {np.median(sil['shift_px'][ok]):.3f} | "
              f"{np.median(sil['offset_px'][ok]):+.3f} | {np.median(agreed[ok]):.3f} |", flush=True)


if __name__ == "__main__":
    main()
