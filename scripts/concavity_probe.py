"""How far a fitted surface closes a concavity: vertical lines from above through a capture's
true mesh and fitted meshes, each line's first surface compared.

    python scripts/concavity_probe.py runs/s25/bowl-clean-s100/gt/mesh.ply runs/s25/fit-bowl/mesh.ply \
        runs/s25/fit-bowl/checkpoints/ckpt-0000500.npz [MORE ...]

A 41 x 41 grid of lines along -y (world) over the true mesh's x-z bounds. Lines whose true
first surface lies more than ``--depth`` below the mesh's top are the opening (the ``bowl``'s
cavity); for those, the median height of a fit's first surface above the true one, and the
share of them more than 0.1 above it, say whether the fit put a lid over the opening. The
other lines (the rim, the outer wall) show the fit's error where no concavity hides.
Meshes in the same (dataset world) coordinates; a fit's checkpoint (``RUN/checkpoints/*.npz``)
is meshed first (marching cubes at 192^3, as ``fit`` writes mesh.ply at 256^3, into a temporary
file). Mitsuba does the ray casting."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def first_heights(path: str, origins: np.ndarray) -> np.ndarray:
    """World y of the first surface each downward line from *origins* meets (NaN: none)."""
    import mitsuba as mi

    scene = mi.load_dict({"type": "scene", "mesh": {"type": "ply", "filename": path}})
    ray = mi.Ray3f(mi.Point3f(*[origins[:, i].astype(np.float32) for i in range(3)]), mi.Vector3f(0, -1, 0))
    si = scene.ray_intersect(ray)
    y = np.array(si.p.y, dtype=np.float64)
    y[~np.array(si.is_valid())] = np.nan
    return y


def checkpoint_mesh(ckpt: Path, out: Path) -> Path:
    """mesh.ply of a fit's checkpoint, in the dataset's world coordinates."""
    from invrender.optim.trainer import RunConfig, export_mesh, model_from_checkpoint

    run = ckpt.parent.parent
    saved = json.loads((run / "config.json").read_text())
    cfg = RunConfig.from_dict(saved["config"], where=str(run / "config.json"))
    vs = cfg.data.load(saved["dataset"])
    return export_mesh(model_from_checkpoint(cfg, vs.K, vs.c2w, ckpt), vs, out, 192)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("truth", help="the capture's true mesh (gt/mesh.ply)")
    ap.add_argument("fits", nargs="+", help="fitted meshes (mesh.ply of a run) or checkpoints (RUN/checkpoints/*.npz)")
    ap.add_argument("--depth", type=float, default=0.3, help="how far below the top a line's true first surface "
                    "must lie to count as the opening")
    ap.add_argument("--lines", type=int, default=41, help="lines per side of the grid")
    args = ap.parse_args()
    import trimesh

    from invrender.variant import set_variant

    set_variant()

    lo, hi = trimesh.load(args.truth).bounds
    X, Z = np.meshgrid(np.linspace(lo[0], hi[0], args.lines), np.linspace(lo[2], hi[2], args.lines))
    origins = np.stack([X.ravel(), np.full(X.size, hi[1] + 1.0), Z.ravel()], 1)
    y_true = first_heights(args.truth, origins)
    print("| fit | lines over the opening | median height above the truth there | share > 0.1 above | median elsewhere |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for k, path in enumerate(args.fits):
            mesh = checkpoint_mesh(Path(path), Path(tmp) / f"{k}.ply") if path.endswith(".npz") else path
            y_fit = first_heights(str(mesh), origins)
            both = ~np.isnan(y_true) & ~np.isnan(y_fit)
            opening = both & (y_true < hi[1] - args.depth)
            dy = y_fit - y_true
            print(f"| {path} | {opening.sum()} | {np.median(dy[opening]):+.3f} | {(dy[opening] > 0.1).mean():.2f} | "
                  f"{np.median(dy[both & ~opening]):+.3f} |")


if __name__ == "__main__":
    main()
