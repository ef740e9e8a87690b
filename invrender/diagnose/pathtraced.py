"""Extensions that need light transport the closed-form model lacks, path traced by Mitsuba
on the run's baked asset (marching-cubes mesh with per-vertex SVBRDF, see
:func:`invrender.export.asset.bake_asset`) under the run's fitted light (``RUN/envmap.exr``).

* ``direct``: ``path`` with ``max_depth`` 2, the fitted model's own transport;
* ``full``: ``max_depth`` 2 + ``bounces``, so ``full - direct`` is the interreflected light;
* ``anisotropic[axis]``: direct light with Mitsuba ``principled``'s ``anisotropic`` set, the
  tangents running around one of the asset's principal axes (cylindrical UVs), so
  ``anisotropic - direct`` is what brushed (azimuthal) anisotropy changes.

Each pair is rendered with the same sampler seed, so their difference carries little Monte
Carlo noise.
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
    anisotropic: dict
    """principal-axis index -> ``[n, H, W, 3]``."""
    axes: np.ndarray
    """``[3, 3]`` the principal axes (rows, world frame), largest extent first."""
    seconds: float


def cylindrical_uv(vertices: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``[V, 2]`` UVs: u = azimuth about *axis* through the centroid (0..1), v = height along it,
    so ``dp/du`` (the shading tangent) runs around the axis."""
    q = vertices - vertices.mean(0)
    a = axis / np.linalg.norm(axis)
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    u = np.arctan2(q @ e2, q @ e1) / (2 * np.pi) + 0.5
    height = q @ a
    v = (height - height.min()) / max(np.ptp(height), 1e-8)
    return np.stack([u, v], -1).astype(np.float32)


def render_layers(fitted, positions: list[int], spp: int = 32, bounces: int = 3,
                  anisotropic: float = 0.8, mesh_resolution: int = 192, quiet: bool = True) -> PathTracedLayers:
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
    centred = asset.vertices - asset.vertices.mean(0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 20000)], full_matrices=False)

    def mesh(bsdf, uv=None):
        return attributed_mesh(mi, "object", asset.vertices, asset.faces, asset.normals, asset.albedo,
                               asset.roughness, asset.metallic, bsdf, uv=uv)

    iso = mesh(principled_attribute_bsdf(asset.specular))
    aniso = {i: mesh(principled_attribute_bsdf(asset.specular, anisotropic), cylindrical_uv(asset.vertices, vt[i]))
             for i in range(3)}
    direct_int = mi.load_dict({"type": "path", "max_depth": 2, "hide_emitters": True})
    full_int = mi.load_dict({"type": "path", "max_depth": 2 + bounces, "hide_emitters": True})
    h, w = vs.resolution
    direct, full, an = [], [], {i: [] for i in range(3)}
    for pos in tqdm(positions, desc="path trace", disable=quiet, dynamic_ncols=True):
        sensor = perspective_sensor(mi, vs.K[pos], world_c2w(vs, pos), w, h, spp)
        seed = int(vs.view_ids[pos])

        def render(obj, integ):
            scene = mi.load_dict({"type": "scene", "sensor": sensor, "object": obj, "env": emitter})
            img = np.array(mi.render(scene, seed=seed, spp=spp, integrator=integ), np.float32)[..., :3]
            return np.nan_to_num(img)

        direct.append(render(iso, direct_int))
        full.append(render(iso, full_int))
        for i in range(3):
            an[i].append(render(aniso[i], direct_int))
    return PathTracedLayers(list(positions), np.stack(direct), np.stack(full), {i: np.stack(v) for i, v in an.items()},
                            vt, time.perf_counter() - t0)
