"""Why an effect's true share of the gap can be near zero while its own-capture share is not.

The true share (``validate_diagnosis.true_effect_share``) is the L1 gap closed by taking the
capture's ``gt/effect`` out of the photos, on the pixels the report scores. With
r = photo - model and c = r - e (the photo without its effect, less the model), the squared
error the effect adds is |r|^2 - |c|^2 = |e|^2 + 2 e.c: its own size, plus a cross term that is
negative where the effect moves the photo towards the model. An effect that takes away what
the model lacks too (a blur of the detail a smooth fit never had) adds its size and takes
nearly as much away, so it adds little to the gap, however large it is. The own-capture share
compares the photos with the run's own photos on the same pixels, L_own: it exceeds the true
share by (L_without - L_own) / (L - L_floor), the photos-without-the-effect's distance to the
model beyond the own photos': their other noise seed and the fit's overfit of its own photos
(the same for every camera effect of a round), and the Monte Carlo noise a scene effect's
render leaves beyond a clean render's.

For each shared-mode case of a ``validate_diagnosis.py --out`` directory, prints a markdown
table: L1 of photo - model and of the photo without its effect, the effect's mean |e|, the
true share, the correlation of e with c, and the two terms of the added squared error (per
pixel and channel), on the report's scored pixels; then the own-capture share and its excess
over the true share, where the report read it on the same pixels (reports older than the
twenty-fifth session read it on other views: "other pixels").

    python scripts/effect_share_decomposition.py runs/s27/val-knot-05 [--effects defocus,anisotropy]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from validate_diagnosis import scored_residual_and_effect  # scripts/, beside this one


def decompose(diag: Path, case: Path) -> dict | None:
    """The table row of one case; None for cases without ``gt/effect`` or a ``scored`` channel
    (``validate_diagnosis.true_effect_share``'s pixels)."""
    rep = json.loads((diag / "report.json").read_text())
    views = scored_residual_and_effect(diag, case, rep)
    if views is None:
        return None
    sums = dict(l1_r=0.0, l1_c=0.0, l1_e=0.0, ee=0.0, ec=0.0, cc=0.0, n=0.0)
    for r, e in views:  # [n, 3] photo - model, [n, 3] the effect
        r, e = r.astype(np.float64), e.astype(np.float64)
        c = r - e  # the photo without its effect - model
        sums["l1_r"] += np.abs(r).mean(-1).sum()
        sums["l1_c"] += np.abs(c).mean(-1).sum()
        sums["l1_e"] += np.abs(e).mean(-1).sum()
        sums["ee"] += float((e * e).sum())
        sums["ec"] += float((e * c).sum())
        sums["cc"] += float((c * c).sum())
        sums["n"] += float(len(r))
    n = sums["n"]
    if n == 0:
        return None
    l1_r, l1_c = sums["l1_r"] / n, sums["l1_c"] / n
    floor = rep["gap"]["floor_l1"]
    own = rep["gap"].get("own_capture") or {}
    same_pixels = own.get("l1_own") is not None and abs(own["l1"] - l1_r) <= 1e-4 * l1_r
    return {"own_share": own["share"] if same_pixels else None,
            "own_excess": (l1_c - own["l1_own"]) / max(own["l1"] - own["floor_l1"], 1e-9) if same_pixels else None,
            "l1_photo": l1_r, "l1_without": l1_c, "effect_l1": sums["l1_e"] / n, "floor_l1": floor,
            "true_share": (l1_r - l1_c) / max(l1_r - floor, 1e-9),
            "corr": sums["ec"] / np.sqrt(max(sums["ee"] * sums["cc"], 1e-30)),
            "sq_size": sums["ee"] / (3 * n), "sq_cross": 2 * sums["ec"] / (3 * n)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="+", type=Path, help="validate_diagnosis.py --out directories")
    ap.add_argument("--effects", default="", help="comma-separated effects to keep (default: all)")
    args = ap.parse_args()
    keep = {e for e in args.effects.split(",") if e}
    print("| case | L1 photo − model | L1 without the effect | mean \\|e\\| | floor | true share "
          "| corr(e, c) | \\|e\\|² | 2 e·c | own-capture share | of which (L_without − L_own) / gap |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for out in args.out:
        for diag in sorted((out / "diagnoses").iterdir()):
            if keep and not any(f"-{e}-" in diag.name for e in keep):
                continue
            row = decompose(diag, out / "cases" / diag.name)
            if row is None or row["effect_l1"] == 0.0:  # no effect map, or a clean capture's zeros
                continue
            print(f"| {diag.name} | {row['l1_photo']:.4f} | {row['l1_without']:.4f} | {row['effect_l1']:.4f} "
                  f"| {row['floor_l1']:.4f} | {row['true_share']:+.2f} | {row['corr']:+.3f} "
                  f"| {row['sq_size']:.2e} | {row['sq_cross']:+.2e} | "
                  + (f"{row['own_share']:+.2f} | {row['own_excess']:+.2f} |" if row["own_share"] is not None
                     else "(other pixels) | |"))


if __name__ == "__main__":
    main()
