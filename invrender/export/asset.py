"""The fitted object as a triangle mesh with per-vertex BRDF parameters, in the dataset's
world coordinates: the input of relighting (Mitsuba) and of the file exports."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InvRenderError
from ..variant import jit


@dataclass
class BakedAsset:
    """A mesh with per-vertex material (all numpy, world coordinates)."""

    vertices: np.ndarray
    """``[V, 3]`` world positions."""
    faces: np.ndarray
    """``[F, 3]`` vertex indices, counter-clockwise seen from outside."""
    normals: np.ndarray
    """``[V, 3]`` unit normals (the SDF gradient)."""
    albedo: np.ndarray
    """``[V, 3]`` linear base colour."""
    roughness: np.ndarray
    """``[V]``."""
    metallic: np.ndarray
    """``[V]``."""
    specular: float = 0.5
    """Mitsuba principled's ``specular`` of the whole object."""


MIN_MESH_RESOLUTION = 16
"""The coarsest marching-cubes grid :func:`bake_asset` accepts (cells per side of the unit box)."""


def bake_asset(model, phys, vs, resolution: int = 256, chunk: int = 1 << 16) -> BakedAsset:
    """Marching cubes of the SDF, then the SVBRDF network and the SDF normal at every vertex."""
    import drjit as dr

    from ..geometry.mesh import extract_mesh, network_numpy_sdf

    if int(resolution) < MIN_MESH_RESOLUTION:
        raise InvRenderError(f"mesh resolution {resolution} (--mesh-resolution): the marching-cubes grid needs at "
                             f"least {MIN_MESH_RESOLUTION} cells a side (default 256)")
    ns = jit()
    try:
        verts, faces = extract_mesh(network_numpy_sdf(model.sdf), resolution, bound=1.0, lipschitz=2.0)
    except ValueError as e:
        raise InvRenderError(f"cannot extract a mesh from the fitted SDF: {e}") from None
    n_v = len(verts)
    albedo = np.zeros((n_v, 3), np.float32)
    rough = np.zeros(n_v, np.float32)
    metal = np.zeros(n_v, np.float32)
    normals = np.zeros((n_v, 3), np.float32)
    with dr.suspend_grad():
        for s in range(0, n_v, chunk):
            x = ns.Array3f(verts[s:s + chunk].T.astype(np.float32))
            smp = model.sdf(x, with_gradient=True, with_feature=True)
            p = phys.svbrdf(x, smp.feature)
            n = dr.normalize(smp.gradient)
            sl = slice(s, s + chunk)
            albedo[sl] = np.array(p.base_color).T
            rough[sl] = np.array(p.roughness)
            metal[sl] = np.array(p.metallic)
            normals[sl] = np.array(n).T
    return BakedAsset(vs.to_world(verts), faces.astype(np.int64), normals, albedo, rough, metal,
                      float(phys.svbrdf.cfg.specular))


def load_fitted(run: str | Path, cameras=None, fitted_views: bool = False, split: str | None = None):
    """(run config, geometry model, physical renderer, views) of a run with a material stage;
    *cameras*: a dataset path or ViewSet for the cameras (default: the fitted dataset);
    *split*: a NeRF capture's split for them (default: the run's; with no *cameras*, of the
    fitted dataset); *fitted_views*: also return the fitted dataset's views (a fifth item).

    Another split of the fitted capture, normalised by its own masks, is taken into the fit's
    normalised frame (:meth:`ViewSet.in_frame`: the splits share one world). Cameras of another
    dataset must have the fit's ``scale_mat``: nothing else says that their world is the fit's."""
    from ..optim.material import load_material, run_views_and_geometry, run_viewset

    cfg, vs_fit, _, _, model = run_views_and_geometry(Path(run))
    _, phys = load_material(run, model)
    vs = vs_fit
    not_nerf = f"--split {split}: it picks a NeRF capture's transforms_<split>.json, and"
    if split is not None and cameras is None and vs_fit.format != "nerf":
        raise InvRenderError(f"{not_nerf} the fitted dataset {vs_fit.root} is an {vs_fit.format} capture")
    if split is not None and cameras is not None and not isinstance(cameras, (str, Path)):
        raise InvRenderError(f"{not_nerf} the cameras given are a loaded ViewSet: load it with that split")
    data = cfg.data if split is None else dataclasses.replace(cfg.data, split=split)
    if cameras is None and split is not None and split != cfg.data.split:
        # the fitted dataset's other split, resampled as the run was fitted
        vs = run_viewset(dataclasses.replace(cfg, data=data), vs_fit.root)
    elif cameras is not None:
        # with the run's images and LLFF factor, and its NeRF split unless another is asked for
        vs = data.load(cameras)
        if split is not None and vs.format != "nerf":
            raise InvRenderError(f"{not_nerf} --cameras {vs.root} is an {vs.format} capture")
    if vs is not vs_fit and not np.allclose(vs.scale_mat, vs_fit.scale_mat, rtol=1e-4, atol=1e-5):
        if Path(vs.root).resolve() != Path(vs_fit.root).resolve():
            raise InvRenderError(f"--cameras {vs.root}: its scale_mat differs from the fitted dataset's "
                                 f"({vs_fit.root}); the cameras must share the fitted world frame")
        vs = vs.in_frame(vs_fit.scale_mat)  # another split of the fitted capture: one world
    return (cfg, model, phys, vs, vs_fit) if fitted_views else (cfg, model, phys, vs)
