"""Material and light benchmark of a fitted run on a synthetic scene.

    python scripts/bench_appearance.py --run RUN --dataset runs/demo/knot --scene scenes/knot.toml \\
        [--envmaps ../shared/data/envmaps/physg_envmap1.exr,../shared/data/envmaps/invrender_envmap3.exr] \\
        [--out runs/bench-appearance] [--spp 64]

Reports, on the held-out views of RUN (never used in fitting): albedo PSNR after per-channel
scale alignment and raw, albedo correlation, roughness and metallic MAE, normal error,
novel-view PSNR of the physical model; then, for each environment map, renders ground
truth with `invrender synth` (same scene, same cameras, that map as the light) and the
reconstruction with `invrender relight`, and compares them: PSNR and SSIM in sRGB, raw and
after per-channel scale alignment (Stanford-ORB's protocol for the albedo-light scale
ambiguity). LPIPS is not computed (it needs torch, not installed here). Writes
OUT/results.json and per-view PNG strips (ground truth | relit).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import invrender  # noqa: F401
from invrender.data import load_dataset
from invrender.data.image_io import linear_to_srgb, read_exr_channels, write_png
from invrender.export.relight import RelightConfig, relight
from invrender.metrics import channel_scale, psnr, ssim
from invrender.optim.evaluate import evaluate
from invrender.optim.material import evaluate_material
from invrender.optim.trainer import holdout_split
from invrender.synthetic.capture import synth
from invrender.synthetic.spec import LightSpec, load_scene_spec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parents[1]
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--scene", type=Path, required=True, help="the scene TOML the dataset was made from")
    ap.add_argument("--envmaps", default=",".join(str(root.parent / "shared/data/envmaps" / n)
                                                  for n in ("physg_envmap1.exr", "invrender_envmap3.exr")))
    ap.add_argument("--out", type=Path, default=Path("runs/bench-appearance"))
    ap.add_argument("--spp", type=int, default=64)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = {"run": str(args.run), "dataset": str(args.dataset)}
    res["material"] = {k: v for k, v in evaluate_material(args.run, args.dataset).items() if k != "per_view"}
    geo = evaluate(args.run, args.dataset, quiet=True)
    res["geometry"] = {k: geo[k] for k in ("chamfer_l1_radius", "normal_error_deg", "psnr", "psnr_masked") if k in geo}
    print(json.dumps(res, indent=1))
    vs = load_dataset(args.dataset)
    _, held = holdout_split(vs.n_views, 8)
    held_ids = [vs.view_ids[i] for i in held]
    spec = load_scene_spec(args.scene)
    res["relighting"] = []
    for env_path in [Path(p) for p in args.envmaps.split(",") if p]:
        name = env_path.stem
        gt_dir = args.out / f"gt-{name}"
        spec_env = dataclasses.replace(spec, light=LightSpec(type="envmap", path=str(env_path.resolve()),
                                                              width=spec.light.width))
        t = time.perf_counter()
        synth(spec_env, gt_dir, views=vs.n_views, res=vs.resolution[1], overwrite=True, quiet=True)
        t_gt = time.perf_counter() - t
        t = time.perf_counter()
        info = relight(args.run, env_path, args.out / f"relit-{name}", RelightConfig(spp=args.spp),
                       views=",".join(str(i) for i in held_ids), quiet=True)
        t_relight = time.perf_counter() - t
        gt_vs = load_dataset(gt_dir)
        rows = []
        for vid in held_ids:
            ch = read_exr_channels(args.out / f"relit-{name}" / f"{vid:04d}.exr")
            pred = np.stack([ch["R"], ch["G"], ch["B"]], -1)
            truth = gt_vs.images[gt_vs.view_ids.index(vid)]
            m = gt_vs.masks[gt_vs.view_ids.index(vid)]
            s = channel_scale(pred[m], truth[m])
            aligned = pred * s
            rows.append({"view": vid, "psnr": psnr(linear_to_srgb(pred), linear_to_srgb(truth)),
                         "psnr_aligned": psnr(linear_to_srgb(aligned), linear_to_srgb(truth)),
                         "psnr_aligned_masked": psnr(linear_to_srgb(aligned), linear_to_srgb(truth), m),
                         "ssim_aligned": ssim(linear_to_srgb(aligned), linear_to_srgb(truth)), "scale": s.tolist()})
            write_png(args.out / f"relit-{name}-{vid:04d}.png",
                      encoded=np.concatenate([linear_to_srgb(truth), linear_to_srgb(aligned)], 1))
        summary = {"envmap": name, "gt_seconds": t_gt, "relight_seconds": t_relight,
                   **{k: float(np.mean([r[k] for r in rows])) for k in ("psnr", "psnr_aligned",
                                                                        "psnr_aligned_masked", "ssim_aligned")},
                   "per_view": rows, "relight_info": {k: info[k] for k in ("bake_seconds", "render_seconds")}}
        res["relighting"].append(summary)
        print(f"{name}: relit PSNR {summary['psnr']:.2f} dB raw, {summary['psnr_aligned']:.2f} dB aligned "
              f"({summary['psnr_aligned_masked']:.2f} in mask), SSIM {summary['ssim_aligned']:.3f}")
    res["wall_seconds"] = time.perf_counter() - t0
    (args.out / "results.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
