"""Where a fitted run's own error comes from: the physical model's shading, its light, its
material or its geometry. Synthetic captures only (it reads ``gt/``).

    python scripts/model_error_budget.py RUN DATASET [--second-capture DIR] [--json OUT]

On the interior pixels of the run's held-out views (the true mask eroded by 2 px, and hit
by the fitted SDF), it measures the sRGB L1 between the photos and

- ``fitted model``: the run's physical model as the diagnosis renders it (the base model);
- ``truth, SG product`` / ``split sum`` / ``specular quadrature``: the true geometry (the
  ``gt/`` normals and depths), the true material (``gt/albedo``, ``roughness``,
  ``metallic``) and the true light (the ``sg_mixture`` lobes of the scene, its ambient as a
  lobe of sharpness 1e-4), shaded by the model's own closed form with each specular form,
  with shadows from the run's own visibility directions (its ``material_config.json``: 64,
  or 32 for runs fitted before 2026-12-18), traced against the true mesh. The last replaces the SG specular by a 256-direction quadrature of the
  GGX lobe under the same light: what is left is the closed-form diffuse and the
  visibility's direction sampling;
- ``truth, 512 visibility directions``: the product form with the visibility sampled in
  512 directions instead of the run's (what the fit's coarser table costs);
- ``truth, no shadows``: the product form without visibility;
- one fitted part swapped in at a time (``fitted light`` / ``fitted material``, and of
  it the albedo alone or roughness and metallic alone / ``fitted geometry``), the rest
  true, product form, each scaled per channel by least
  squares over the training views' interior pixels (a fit's albedo and light share an
  unknown scale);
- with ``--second-capture`` (the same scene and seed rendered with another sampler seed:
  ``invrender.synth(..., sampler_seed=7)``), the photos' own Monte Carlo noise,
  mean |photo_1 - photo_2| / sqrt(2).

It also splits the fitted model's error between those interior pixels and the band around
the silhouette (the true mask dilated by 3 px, less the interior).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import invrender  # noqa: F401,E402  (sets the Mitsuba variant before drjit)


FINE_DIRECTIONS = 512
"""Visibility directions of the ``truth, 512 visibility directions`` row (a run's table has 64, or 32)."""


def _gt(vs, name: str, view_id: int) -> np.ndarray:
    from invrender.data.image_io import read_exr_channels

    ch = read_exr_channels(Path(vs.gt_dir) / name / f"{view_id:04d}.exr")
    keys = [k for k in ("R", "G", "B") if k in ch] or list(ch)
    return np.stack([ch[k] for k in keys], -1).astype(np.float64)


def true_light(spec):
    """The scene's ``sg_mixture`` light as :class:`SGLobes`, ambient as one flat lobe."""
    from invrender.errors import InvRenderError
    from invrender.light.sg import SGLobes
    from invrender.synthetic.capture import sg_mixture_lobes

    if spec.light.type != "sg_mixture":
        raise InvRenderError(f"light type {spec.light.type!r}: this budget needs the scene's light as SG lobes "
                             "(type = \"sg_mixture\")")
    mix = sg_mixture_lobes(spec.light)
    s = spec.light.intensity
    axis = np.vstack([mix.axis, [0.0, 1.0, 0.0]])
    sharp = np.concatenate([mix.sharpness, [1e-4]])
    amp = np.vstack([mix.amplitude, np.asarray(spec.light.ambient)[None]]) * s
    return SGLobes(axis, sharp, amp)


def mesh_visibility(scene, x_world: np.ndarray, n: np.ndarray, offset_world: float, cfg) -> np.ndarray:
    """``[N * M]`` visibility samples as :func:`trace_visibility` lays them out, traced with
    Mitsuba against the true mesh (*scene*, a Mitsuba scene of ``gt/mesh.ply``): 1 above the
    horizon and unoccluded, else 0."""
    import mitsuba as mi

    from invrender.render.visibility import visibility_directions

    dirs = visibility_directions(cfg)  # [M, 3]
    m = len(dirs)
    o = np.repeat(x_world + offset_world * n, m, axis=0)
    d = np.tile(dirs, (len(x_world), 1))
    above = np.einsum("ij,ij->i", np.repeat(n, m, axis=0), d) > 0
    ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))
    occluded = np.array(scene.ray_test(ray), bool)
    return (above & ~occluded).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("dataset")
    ap.add_argument("--second-capture", default=None)
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()

    import drjit as dr
    import mitsuba as mi
    from scipy import ndimage

    from invrender.appearance.brdf import BRDFParams
    from invrender.data.image_io import linear_to_srgb, read_exr
    from invrender.diagnose.buffers import load_fitted_run, render_buffers
    from invrender.light.sg import SGLight
    from invrender.render.anisotropic import specular_quadrature
    from invrender.render.sg_shading import shade_sg
    from invrender.render.visibility import lobe_visibility, trace_visibility
    from invrender.synthetic.spec import scene_spec_from_dict
    from invrender.variant import jit

    ns = jit()
    t0 = time.perf_counter()
    fitted = load_fitted_run(args.run, args.dataset)
    vs = fitted.vs
    if vs.gt_dir is None:
        raise SystemExit(f"{args.dataset}: no gt/ directory; the budget needs a synthetic capture")
    if vs.K_files is not None:
        raise SystemExit(f"{args.run} was fitted at another resolution than {args.dataset}'s files (--downscale or "
                         "--res); the budget reads gt/ at the files' resolution, so it needs a run fitted at it")
    buf = render_buffers(fitted, anisotropy=False)
    t_render = time.perf_counter() - t0
    scene = json.loads((Path(vs.gt_dir) / "scene.json").read_text())
    if scene.get("effects"):
        print(f"note: {args.dataset} has effects {scene['effects']}; the budget is meant for a clean capture")
    spec = scene_spec_from_dict(scene["scene"])
    light_true = SGLight.from_lobes(true_light(spec))
    light_fit = fitted.phys.light.light()
    svbrdf, model, mc = fitted.phys.svbrdf, fitted.model, fitted.material
    spec_level = svbrdf.cfg.specular
    s_world = float(vs.scale_mat[0, 0])
    vis_fine = dataclasses.replace(mc.visibility, directions=FINE_DIRECTIONS)

    second = Path(args.second_capture) if args.second_capture else None
    true_mesh = mi.load_dict({"type": "scene", "mesh": {"type": "ply", "filename": str(Path(vs.gt_dir) / "mesh.ply")}})

    def view_pixels(v: int):
        """Interior pixels of view position v and the true points there."""
        vid = vs.view_ids[v]
        depth = _gt(vs, "depth", vid)[..., 0]
        true_mask = depth > 0
        interior = ndimage.binary_erosion(true_mask, iterations=2) & ndimage.binary_erosion(buf.hit[v], iterations=1)
        band = ndimage.binary_dilation(true_mask, iterations=3) & ~interior
        yy, xx = np.nonzero(interior)
        K, c2w = vs.K[v], vs.c2w[v]
        d_cam = np.linalg.solve(K, np.stack([xx, yy, np.ones_like(xx)]).astype(np.float64)).T  # z = 1
        z_norm = depth[yy, xx] / s_world
        x_norm = c2w[:3, 3] + (d_cam * z_norm[:, None]) @ c2w[:3, :3].T
        n = _gt(vs, "normal", vid)[yy, xx]
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        view = c2w[:3, 3] - x_norm
        view /= np.linalg.norm(view, axis=-1, keepdims=True)
        mat = {"base": _gt(vs, "albedo", vid)[yy, xx], "rough": _gt(vs, "roughness", vid)[yy, xx, 0],
               "metal": _gt(vs, "metallic", vid)[yy, xx, 0]}
        return interior, band, yy, xx, x_norm, n, view, mat

    def a3(x):
        return ns.Array3f(np.ascontiguousarray(np.asarray(x, np.float32).T))

    def shade(light, x_norm, n, view, p: BRDFParams, samples, form: str, vis_cfg=None) -> np.ndarray:
        vis = None if samples is None else lobe_visibility(light, a3(n), ns.Float(samples), vis_cfg or mc.visibility)
        if form == "quadrature":
            sh = shade_sg(light, p, a3(n), a3(view), spec_level, visibility=vis)
            iso, _ = specular_quadrature(light, p, a3(n), a3(view), [], 0.0, spec_level, visibility=vis)
            return np.array(sh.diffuse, np.float64).T + iso
        sh = shade_sg(light, p, a3(n), a3(view), spec_level, visibility=vis, specular_model=form)
        return np.array(sh.total, np.float64).T

    rows = {k: {"train": [], "held": []} for k in
            ("photo", "model", "truth_product", "truth_split", "truth_quadrature", "truth_fine_visibility",
             "truth_unshadowed",
             "fitted_light", "fitted_material", "fitted_albedo", "fitted_roughness", "fitted_geometry", "second")}
    band_err = {"interior": [0.0, 0], "band": [0.0, 0]}
    composite = buf.composite()  # [V, H, W, 3] the model's image over the background plate
    for v in range(buf.n_views):
        part = "held" if v in buf.held else "train"
        interior, band, yy, xx, x_norm, n, view, mat = view_pixels(v)
        if not len(yy):
            continue
        x_world = (np.c_[x_norm, np.ones(len(x_norm))] @ np.asarray(vs.scale_mat).T)[:, :3]
        p_true = BRDFParams(a3(mat["base"]), ns.Float(mat["rough"].astype(np.float32)),
                            ns.Float(mat["metal"].astype(np.float32)))
        samples = mesh_visibility(true_mesh, x_world, n, mc.visibility.offset * s_world, mc.visibility)
        rows["photo"][part].append(buf.photo[v, yy, xx])
        rows["model"][part].append(buf.radiance[v, yy, xx])
        for form, key in (("sg_product", "truth_product"), ("split_sum", "truth_split"),
                          ("quadrature", "truth_quadrature")):
            rows[key][part].append(shade(light_true, x_norm, n, view, p_true, samples, form))
        samples_fine = mesh_visibility(true_mesh, x_world, n, mc.visibility.offset * s_world, vis_fine)
        rows["truth_fine_visibility"][part].append(
            shade(light_true, x_norm, n, view, p_true, samples_fine, "sg_product", vis_cfg=vis_fine))
        rows["truth_unshadowed"][part].append(shade(light_true, x_norm, n, view, p_true, None, "sg_product"))
        rows["fitted_light"][part].append(shade(light_fit, x_norm, n, view, p_true, samples, "sg_product"))
        with dr.suspend_grad():
            feat = model.sdf(a3(x_norm), with_gradient=False, with_feature=True).feature
            p_fit = svbrdf(a3(x_norm), feat)
        rows["fitted_material"][part].append(shade(light_true, x_norm, n, view, p_fit, samples, "sg_product"))
        p_albedo = BRDFParams(p_fit.base_color, p_true.roughness, p_true.metallic)
        rows["fitted_albedo"][part].append(shade(light_true, x_norm, n, view, p_albedo, samples, "sg_product"))
        p_rough = BRDFParams(p_true.base_color, p_fit.roughness, p_fit.metallic)
        rows["fitted_roughness"][part].append(shade(light_true, x_norm, n, view, p_rough, samples, "sg_product"))
        # fitted geometry: the fitted hit point and normal at the pixel, true material there
        xg, ng = buf.p_norm[v, yy, xx].astype(np.float64), buf.normal[v, yy, xx].astype(np.float64)
        ng /= np.maximum(np.linalg.norm(ng, axis=-1, keepdims=True), 1e-12)
        vg = -buf.view_dir[v, yy, xx].astype(np.float64)
        with dr.suspend_grad():
            samples_g = np.array(trace_visibility(model.sdf, a3(xg), a3(ng), mc.visibility), np.float32)
        rows["fitted_geometry"][part].append(shade(light_true, xg, ng, vg, p_true, samples_g, "sg_product"))
        if second is not None:
            rows["second"][part].append(read_exr(second / "image_hdr" / f"{vs.view_ids[v]:04d}.exr")[yy, xx, :3])
        if part == "held":
            srgb_err = np.abs(linear_to_srgb(composite[v]) - linear_to_srgb(buf.photo[v])).mean(-1)
            for name, m in (("interior", interior), ("band", band)):
                band_err[name][0] += float(srgb_err[m].sum())
                band_err[name][1] += int(m.sum())

    cat = {k: {p: np.concatenate(r[p]) if r[p] else None for p in ("train", "held")} for k, r in rows.items()}
    photo = cat["photo"]

    def l1(pred, part):
        return float(np.abs(linear_to_srgb(np.clip(pred, 0, None)) - linear_to_srgb(photo[part])).mean())

    def aligned(key):
        a, b = cat[key]["train"], photo["train"]
        scale = (a * b).sum(0) / np.maximum((a * a).sum(0), 1e-12)
        return {p: cat[key][p] * scale for p in ("train", "held")}, scale

    out = {"run": args.run, "dataset": args.dataset, "interior_pixels_held": int(len(photo["held"])),
           "render_seconds": round(t_render, 1), "l1_srgb": {}}
    labels = {"model": "fitted model (the base model)", "truth_product": "truth, SG product",
              "truth_split": "truth, split sum", "truth_quadrature": "truth, specular quadrature",
              "truth_fine_visibility": f"truth, {FINE_DIRECTIONS} visibility directions",
              "truth_unshadowed": "truth, no shadows", "fitted_light": "fitted light, the rest true",
              "fitted_material": "fitted material, the rest true", "fitted_albedo": "  of it the albedo alone",
              "fitted_roughness": "  of it roughness and metallic alone", "fitted_geometry": "fitted geometry, the rest true"}
    print(f"{'':38s} {'held-out':>9s} {'training':>9s}  scale")
    for key, label in labels.items():
        if key.startswith("fitted_"):
            pred, scale = aligned(key)
        else:
            pred, scale = cat[key], None
        row = {"held": l1(pred["held"], "held"), "train": l1(pred["train"], "train")}
        if scale is not None:
            row["scale"] = [round(float(s), 3) for s in scale]
        out["l1_srgb"][key] = row
        print(f"{label:38s} {row['held']:9.4f} {row['train']:9.4f}  {row.get('scale', '')}")
    if second is not None:
        noise = {p: l1(cat["second"][p], p) / np.sqrt(2.0) for p in ("train", "held")}
        out["l1_srgb"]["photo_noise"] = noise
        print(f"{'photo noise, |photo_1 - photo_2|/sqrt2':38s} {noise['held']:9.4f} {noise['train']:9.4f}")
    tot = band_err["interior"][0] + band_err["band"][0]
    out["model_error_split"] = {k: {"pixels": n_px, "mean_l1_srgb": s / max(n_px, 1), "share_of_sum": s / max(tot, 1e-12)}
                                for k, (s, n_px) in band_err.items()}
    for k, r in out["model_error_split"].items():
        print(f"held-out, fitted model, {k:9s}: {r['pixels']:6d} px, mean L1 {r['mean_l1_srgb']:.4f}, "
              f"{100 * r['share_of_sum']:.0f} % of the summed error")
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"{out['seconds']} s ({t_render:.0f} s rendering the model)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
