"""``invrender relight``: the fitted object under a new environment, path traced by Mitsuba.

The asset is the baked mesh (:func:`invrender.export.asset.bake_asset`) with Mitsuba's
``principled`` BSDF reading the per-vertex SVBRDF (the BRDF the model was fitted with, see
:mod:`invrender.appearance.brdf`), lit by an ``envmap`` emitter; ``path`` with
``max_depth`` bounces, so shadows and interreflection are simulated, not approximated.
Each view is written as ``DIR/NNNN.exr`` (channels R, G, B, albedo.R/G/B, roughness,
metallic, normal.X/Y/Z, depth; linear, world-space normals, depth = distance along the ray)
and ``DIR/NNNN.png`` (sRGB preview), named by the dataset's view index.
"""

from __future__ import annotations


import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..config import write_json
from ..errors import InvRenderError


@dataclass
class RelightConfig:
    """Settings of one relighting job."""

    spp: int = 64
    """Samples per pixel of the path tracer."""
    max_depth: int = 8
    """Path length (2: direct light only)."""
    rotate_deg: float = 0.0
    """Rotation of the environment about the world up axis (:attr:`up`), degrees."""
    up: str = "auto"
    """Where the environment map's up points in the world: ``auto`` (the cameras' mean up, see
    :func:`invrender.render.scene.world_up`; the run's own fitted light, ``RUN/envmap.exr``, is
    already in the world frame and stays as it is), or ``+y``, ``-y``, ``+x``, ``-x``, ``+z``, ``-z``."""
    mesh_resolution: int = 256
    """Marching-cubes grid of the baked mesh."""
    aov_spp: int = 16
    """Samples per pixel of the AOV channels (albedo, roughness, metallic, normal, depth)."""
    seed: int = 0
    """Sampler seed (view i uses seed + i)."""


def parse_views(text: str | None, n_views: int, view_ids) -> list[int]:
    """``"0,3,7"`` (dataset view indices) -> positions in the ViewSet; None: all views."""
    if text is None or text == "":
        return list(range(n_views))
    ids = list(view_ids)
    out = []
    for tok in text.split(","):
        tok = tok.strip()
        if not tok.isdigit() or int(tok) not in ids:
            raise InvRenderError(f"--views {text}: {tok!r} is not a view index of the dataset (it has {ids[:8]}...)")
        out.append(ids.index(int(tok)))
    return out


def relight(run: str | Path, envmap: str | Path, out: str | Path, cfg: RelightConfig | None = None,
            views: str | None = None, cameras=None, quiet: bool = False, split: str | None = None) -> dict:
    """Render the fitted object of *run* under *envmap* (equirect EXR or Radiance .hdr, Mitsuba convention)."""
    from tqdm import tqdm

    from ..data.image_io import read_envmap, write_exr, write_png
    from ..render.scene import (attributed_mesh, envmap_to_world, mitsuba_intrinsics, perspective_sensor,
                                principled_attribute_bsdf, roughness_metallic_aov_bsdf, world_c2w, world_up)
    from ..variant import set_variant
    from .asset import bake_asset, load_fitted
    from .files import check_out_path

    cfg = cfg or RelightConfig()
    for name, option, value in (("spp", "--spp", cfg.spp), ("aov_spp", None, cfg.aov_spp),
                                ("max_depth", "--max-depth", cfg.max_depth)):
        if int(value) < 1:
            raise InvRenderError(f"{name} {value}{f' ({option})' if option else ''}: use 1 or more")
    envmap, out = Path(envmap), Path(out)
    check_out_path(out, directory=True)
    if not envmap.exists():
        raise InvRenderError(f"--envmap {envmap}: no such file")
    env = read_envmap(envmap)
    if env.ndim != 3 or env.shape[1] != 2 * env.shape[0]:
        raise InvRenderError(f"--envmap {envmap}: shape {env.shape}; expected an equirectangular map of aspect 2:1")
    mi = set_variant()
    t0 = time.perf_counter()
    if split is not None:
        from ..data.nerf import SPLITS

        if split not in (*SPLITS, "all"):
            raise InvRenderError(f"--split {split}: use one of {', '.join(SPLITS)} or all (a NeRF capture's "
                                 f"transforms_<split>.json)")
    run_cfg, model, phys, vs, vs_fit = load_fitted(run, cameras, fitted_views=True, split=split)
    positions = parse_views(views, vs.n_views, vs.view_ids)
    h, w = vs.resolution
    for pos in positions:  # cameras Mitsuba cannot render fail before the bake, not after it
        mitsuba_intrinsics(vs.K[pos], w, h, view=vs.view_name(pos))
    own_light = Path(run) / "envmap.exr"
    if cfg.up == "auto" and own_light.exists() and own_light.read_bytes() == envmap.read_bytes():
        up, up_how = np.array([0.0, 1.0, 0.0]), "+y (the run's own fitted light, already in the world frame)"
    else:  # the fitted cameras' up (not --cameras'): one world, one sky; scale_mat only scales and shifts
        up, up_how = world_up(cfg.up, vs_fit.c2w)
    asset = bake_asset(model, phys, vs, cfg.mesh_resolution)
    t_bake = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    emitter = {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env, np.float32)),
               "to_world": mi.ScalarTransform4f(envmap_to_world(up, cfg.rotate_deg))}

    def mesh(bsdf):
        return attributed_mesh(mi, "object", asset.vertices, asset.faces, asset.normals, asset.albedo,
                               asset.roughness, asset.metallic, bsdf)

    obj = mesh(principled_attribute_bsdf(asset.specular))
    obj_rm = mesh(roughness_metallic_aov_bsdf())
    integ = mi.load_dict({"type": "path", "max_depth": cfg.max_depth, "hide_emitters": True})
    aov = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal,dd:depth",
                        "inner": {"type": "path", "max_depth": 1, "hide_emitters": True}})
    aov_rm = mi.load_dict({"type": "aov", "aovs": "rm:albedo", "inner": {"type": "path", "max_depth": 1,
                                                                           "hide_emitters": True}})
    written, t_render = [], time.perf_counter()
    for pos in tqdm(positions, desc="relight", disable=quiet, dynamic_ncols=True):
        sensor = perspective_sensor(mi, vs.K[pos], world_c2w(vs, pos), w, h, cfg.spp,
                                    view=vs.view_name(pos))
        scene = mi.load_dict({"type": "scene", "sensor": sensor, "object": obj, "env": emitter})
        scene_rm = mi.load_dict({"type": "scene", "sensor": sensor, "object": obj_rm, "env": emitter})
        seed = cfg.seed + int(vs.view_ids[pos])
        rgb = np.array(mi.render(scene, seed=seed, spp=cfg.spp, integrator=integ), np.float32)
        a = np.array(mi.render(scene, seed=seed, spp=cfg.aov_spp, integrator=aov), np.float32)
        r = np.array(mi.render(scene_rm, seed=seed, spp=cfg.aov_spp, integrator=aov_rm), np.float32)
        cov = a[..., 3:4]
        inv = np.where(cov > 0, 1.0 / np.maximum(cov, 1e-6), 0.0)  # AOVs of covered pixels, unblended
        albedo, normal, depth = a[..., 4:7] * inv, a[..., 7:10] * inv, a[..., 10] * inv[..., 0]
        rm = r[..., 4:7] * np.where(r[..., 3:4] > 0, 1.0 / np.maximum(r[..., 3:4], 1e-6), 0.0)
        rgb = np.nan_to_num(rgb)
        name = vs.view_name(pos)
        write_exr(out / f"{name}.exr", {
            "R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2], "A": rgb[..., 3],
            "albedo.R": albedo[..., 0], "albedo.G": albedo[..., 1], "albedo.B": albedo[..., 2],
            "roughness": rm[..., 0], "metallic": rm[..., 1],
            "normal.X": normal[..., 0], "normal.Y": normal[..., 1], "normal.Z": normal[..., 2],
            "depth": depth,
        })
        write_png(out / f"{name}.png", rgb[..., :3])
        written.append(name)
    info = {"run": str(run), "envmap": str(envmap), "views": written, "config": asdict(cfg),
            "cameras": {"dataset": str(vs.root), "split": (split or run_cfg.data.split) if vs.format == "nerf" else None},
            "up": {"world": [round(float(x), 6) for x in up], "chosen": up_how},
            "vertices": int(len(asset.vertices)), "bake_seconds": t_bake,
            "render_seconds": time.perf_counter() - t_render}
    write_json(out / "relight.json", info)
    return info
