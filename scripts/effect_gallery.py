#!/usr/bin/env python3
"""Picture of every synthetic effect: for each effect one view of the photo and its
gt/effect map (|effect| averaged over RGB, each tile scaled to its maximum), next to the clean capture.

    python scripts/effect_gallery.py --scene scenes/bowl.toml --out docs/images/effects.png
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="scenes/bowl.toml")
    ap.add_argument("--out", required=True)
    ap.add_argument("--res", type=int, default=96)
    ap.add_argument("--view", type=int, default=3, help="view shown (of 4 rendered)")
    args = ap.parse_args(argv)

    from invrender import synth
    from invrender.data.image_io import linear_to_srgb, read_exr, write_png
    from invrender.synthetic.effects import EFFECTS

    tiles = []
    with tempfile.TemporaryDirectory() as tmp:
        clean = None
        for name in [None, *EFFECTS]:
            out = Path(tmp) / (name or "clean")
            synth(args.scene, out, views=4, res=args.res, spp=64, effects=[name] if name else None, quiet=True)
            photo = read_exr(out / "image_hdr" / f"{args.view:04d}.exr")
            fx = np.abs(read_exr(out / "gt" / "effect" / f"{args.view:04d}.exr")).mean(-1)
            clean = photo if clean is None else clean
            fx_vis = np.repeat((fx / max(fx.max(), 1e-6))[..., None], 3, -1)
            tiles.append(np.concatenate([linear_to_srgb(photo), fx_vis], axis=0))
            print(f"{name or 'clean':16s} mean |effect| {fx.mean():.4f}")
    sheet = np.concatenate(tiles, axis=1)
    write_png(args.out, encoded=sheet)
    print(f"wrote {args.out}: columns = clean, {', '.join(EFFECTS)}; rows = photo, |gt/effect|")
    return 0


if __name__ == "__main__":
    sys.exit(main())
