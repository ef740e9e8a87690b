"""``invrender transfer RUN_A RUN_B --out RUN_C``: A's material on B's geometry.

RUN_C is a self-contained run: B's configuration and geometry checkpoint, A's material
(SVBRDF network and its geometry, needed to evaluate it), and the light of B (or of A when
B has no material stage). A point ``x`` of B's surface takes the material of the point of
A's surface nearest to it in the normalised frame (both objects fill the unit sphere), found
by two Newton projections onto A's zero level set, ``x <- x - f_A(x) grad f_A / |grad f_A|^2``;
A's SVBRDF is evaluated there with A's own geometry feature. ``relight``, ``export`` and
``eval`` treat RUN_C like any run.
"""

from __future__ import annotations


import shutil
from pathlib import Path

from ..config import write_json
from ..errors import InvRenderError

TRANSFER_FILE = "transfer.json"


def _latest(run: Path, pattern: str) -> Path:
    ckpts = sorted((run / "checkpoints").glob(pattern))
    if not ckpts:
        raise InvRenderError(f"{run}/checkpoints: no {pattern}")
    return ckpts[-1]


def transfer(run_a: str | Path, run_b: str | Path, out: str | Path) -> dict:
    """Write RUN_C = A's material on B's geometry (see the module docstring)."""
    run_a, run_b, out = Path(run_a), Path(run_b), Path(out)
    for r in (run_a, run_b):
        if not (r / "config.json").exists():
            raise InvRenderError(f"{r}: not a run directory (no config.json)")
    if not (run_a / "material_config.json").exists():
        raise InvRenderError(f"{run_a}: has no material stage to transfer; run "
                             f"`invrender fit DATASET --out {run_a} --stage material` first")
    if (run_a / TRANSFER_FILE).exists():
        raise InvRenderError(f"{run_a}: is itself a transfer; transfer from the original run")
    if out.exists() and any(out.iterdir()):
        raise InvRenderError(f"{out} exists and is not empty; choose another --out")
    light_run = run_b if (run_b / "light_sg.npy").exists() else run_a
    if not (light_run / "light_sg.npy").exists():
        raise InvRenderError(f"{run_a}/light_sg.npy: missing; fit its material stage again")
    # every source is found before anything is written, so a refused transfer leaves no RUN_C
    copies = [(run_b / name, out / name) for name in ("config.json", "meta.json", "mesh.ply")
              if (run_b / name).exists()]
    copies += [(_latest(run_b, "ckpt-*.npz"), out / "checkpoints" / "ckpt-0000000.npz"),
               (run_a / "material_config.json", out / "material_config.json"),
               (_latest(run_a, "material-*.npz"), out / "checkpoints" / "material-0000000.npz"),
               (_latest(run_a, "ckpt-*.npz"), out / "checkpoints" / "source-geometry.npz"),
               (run_a / "config.json", out / "source_config.json"),
               (light_run / "light_sg.npy", out / "light_sg.npy")]
    if (light_run / "envmap.exr").exists():
        copies.append((light_run / "envmap.exr", out / "envmap.exr"))
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    for src, dst in copies:
        shutil.copy2(src, dst)
    from ..optim.evaluate import warn_stopped_stages

    stages_a = warn_stopped_stages(run_a, ("material", "joint"))
    stages_b = warn_stopped_stages(run_b, ("geometry", "joint"))
    # the stages each part of RUN_C comes from: B's geometry (its joint fine-tune moves it too), A's material
    source_stages = {"geometry": stages_b.get("geometry"), "material": stages_a.get("material"),
                     "joint": max((s.get("joint") for s in (stages_a, stages_b) if s.get("joint")),
                                  key=("complete", "interrupted", "unfinished").index, default=None)}
    info = {"material_run": str(run_a.resolve()), "geometry_run": str(run_b.resolve()),
            "light_run": str(light_run.resolve()),
            "source_stages": {k: v for k, v in source_stages.items() if v is not None}}
    write_json(out / TRANSFER_FILE, info)
    return info
