"""Iso-surface extraction: marching cubes (scikit-image) of an SDF on a grid, evaluated coarse
to fine in bounded chunks, output as arrays ready for trimesh."""

from __future__ import annotations

from typing import Callable

import numpy as np

NumpySDF = Callable[[np.ndarray], np.ndarray]  # points [N, 3] -> distances [N]


def sample_sdf_grid(sdf: NumpySDF, resolution: int, bound: float, chunk: int = 1 << 20,
                    lipschitz: float = 1.0) -> np.ndarray:
    """SDF values on a ``resolution^3`` grid over ``[-bound, bound]^3``, ``[R, R, R]`` float32.

    Coarse to fine: a grid 4x coarser is evaluated first; fine samples far from the surface
    (coarse |f| larger than the distance to the nearest coarse sample plus a fine cell) only
    need the right sign, which the coarse value gives since an SDF is 1-Lipschitz. Only the
    narrow band around the surface is evaluated at full resolution. A learned SDF is only
    approximately 1-Lipschitz: *lipschitz* > 1 widens the band accordingly."""
    axis = np.linspace(-bound, bound, resolution)
    h = axis[1] - axis[0]
    rc = max(8, resolution // 4)
    axis_c = np.linspace(-bound, bound, rc)
    hc = axis_c[1] - axis_c[0]
    grid_c = np.stack(np.meshgrid(axis_c, axis_c, axis_c, indexing="ij"), -1).reshape(-1, 3)
    coarse = sdf(grid_c).reshape(rc, rc, rc)
    nearest = np.clip(np.rint((axis + bound) / hc).astype(np.int64), 0, rc - 1)
    values = coarse[np.ix_(nearest, nearest, nearest)].astype(np.float32)
    band = np.abs(values) <= lipschitz * (np.sqrt(3) * hc / 2 + 2 * h)
    idx = np.flatnonzero(band)
    for s in range(0, len(idx), chunk):
        ii = np.unravel_index(idx[s : s + chunk], band.shape)
        pts = np.stack([axis[ii[0]], axis[ii[1]], axis[ii[2]]], -1)
        values[ii] = sdf(pts)
    return values



def extract_mesh(sdf: NumpySDF, resolution: int, bound: float = 1.0,
                 lipschitz: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Zero level set of *sdf* over ``[-bound, bound]^3`` on a ``resolution^3`` grid ->
    (vertices ``[V, 3]`` float64, faces ``[F, 3]`` int64, counter-clockwise seen from outside).
    Raises ValueError when the SDF has no zero crossing in the box."""
    from skimage.measure import marching_cubes

    values = sample_sdf_grid(sdf, resolution, bound, lipschitz=lipschitz)
    if values.min() >= 0 or values.max() <= 0:
        raise ValueError(f"the SDF has no zero crossing inside [-{bound}, {bound}]^3 "
                         f"(min {values.min():.3g}, max {values.max():.3g})")
    h = 2.0 * bound / (resolution - 1)
    verts, faces, _, _ = marching_cubes(values, level=0.0, spacing=(h, h, h), allow_degenerate=False)
    return verts.astype(np.float64) - bound, faces.astype(np.int64)


def network_numpy_sdf(sdf, chunk: int = 1 << 18) -> NumpySDF:
    """Wrap a Dr.Jit SDF (``sdf.distance(Array3f)``) as a numpy function, evaluated in chunks."""

    def fn(p: np.ndarray) -> np.ndarray:
        import drjit as dr

        from ..variant import jit

        ns = jit()
        out = np.empty(len(p), np.float32)
        with dr.suspend_grad():
            for s in range(0, len(p), chunk):
                q = np.ascontiguousarray(p[s : s + chunk].T, dtype=np.float32)
                out[s : s + chunk] = np.array(sdf.distance(ns.Array3f(q)))
        return out

    return fn
