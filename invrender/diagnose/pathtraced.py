"""Extensions that need light transport the closed-form model lacks, path traced by Mitsuba
on the run's baked asset (marching-cubes mesh with per-vertex SVBRDF, see
:func:`invrender.export.asset.bake_asset`) under the run's fitted light (``RUN/envmap.exr``).

* ``direct``: ``path`` with ``max_depth`` 2, the fitted model's own transport;
* ``full``: ``max_depth`` 2 + ``bounces``, so ``full - direct`` is the interreflected light.

The pair is rendered with the same sampler seed. (Anisotropy was a third layer here until
the difference of two such renders proved 85 % Monte Carlo noise at 32 spp; it is now
integrated without noise beside the model's own renders, ``ModelBuffers.anisotropic_change``.)
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import InvRenderError


@dataclass
class PathTracedLayers:
    """Object layers ``[n, H, W, 3]`` (linear, background 0) for the views ``positions``."""

    positions: list[int]
    direct: np.ndarray
    full: np.ndarray
    seconds: float


def render_layers(fitted, positions: list[int], spp: int = 32, bounces: int = 3,
                  mesh_resolution: int = 192, quiet: bool = True) -> PathTracedLayers:
    """The layers for the views *positions* of a :class:`invrender.diagnose.buffers.FittedRun`."""
    from tqdm import tqdm

    from ..data.image_io import read_exr
    from ..export.asset import bake_asset
    from ..render.scene import attributed_mesh, perspective_sensor, principled_attribute_bsdf, world_c2w
    from ..variant import set_variant

    t0 = time.perf_counter()
    env_path = fitted.run / "envmap.exr"
    if not env_path.exists():
        raise InvRenderError(f"{env_path}: missing; the material stage writes it (`invrender fit ... --stage material`)")
    mi = set_variant()
    vs = fitted.vs
    asset = bake_asset(fitted.model, fitted.phys, vs, mesh_resolution)
    env = read_exr(env_path)[..., :3]
    emitter = {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env, np.float32))}
    iso = attributed_mesh(mi, "object", asset.vertices, asset.faces, asset.normals, asset.albedo,
                          asset.roughness, asset.metallic, principled_attribute_bsdf(asset.specular))
    direct_int = mi.load_dict({"type": "path", "max_depth": 2, "hide_emitters": True})
    full_int = mi.load_dict({"type": "path", "max_depth": 2 + bounces, "hide_emitters": True})
    h, w = vs.resolution
    direct, full = [], []
    for pos in tqdm(positions, desc="path trace", disable=quiet, dynamic_ncols=True):
        sensor = perspective_sensor(mi, vs.K[pos], world_c2w(vs, pos), w, h, spp, view=vs.view_name(pos))
        seed = int(vs.view_ids[pos])

        def render(obj, integ):
            scene = mi.load_dict({"type": "scene", "sensor": sensor, "object": obj, "env": emitter})
            img = np.array(mi.render(scene, seed=seed, spp=spp, integrator=integ), np.float32)[..., :3]
            return np.nan_to_num(img)

        direct.append(render(iso, direct_int))
        full.append(render(iso, full_int))
    return PathTracedLayers(list(positions), np.stack(direct), np.stack(full), time.perf_counter() - t0)
