#!/usr/bin/env python3
"""Contact sheet of a capture: photos (sRGB) above masks, one column per view.

    python scripts/contact_sheet.py DATASET --out sheet.png [--views 8]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True)
    ap.add_argument("--views", type=int, default=8, help="number of views shown (evenly spaced)")
    args = ap.parse_args(argv)

    from invrender import load_dataset
    from invrender.data.image_io import write_png

    vs = load_dataset(args.dataset)
    idx = np.linspace(0, vs.n_views - 1, min(args.views, vs.n_views)).round().astype(int)
    photos = np.concatenate([vs.images[i] for i in idx], axis=1)
    from invrender.data.image_io import srgb_to_linear

    masks = np.concatenate([np.repeat(vs.masks[i][..., None], 3, -1) for i in idx], axis=1).astype(np.float32)
    sheet = np.concatenate([photos, srgb_to_linear(masks)], axis=0)
    write_png(args.out, sheet)
    print(f"wrote {args.out} ({len(idx)} views of {vs.n_views})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
