"""Evidence that a fit absorbed an effect into its albedo: surface cells per material cluster and
the albedo's slope on an effect's predicted gain."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..where import kmeans_labels, luminance
from .base import Context, corr


BAKED_CELL = 0.05


"""Edge of the surface cells (normalised units: the object lies in the unit sphere) over
which :func:`baked_gain_slope` averages the fitted albedo. A cell gathers one patch of the
surface from every view that saw it, so the statistic treats the albedo as the function on
the surface that it is, not once per pixel of each view (0.1 gives the same slopes within
0.07 on the `knot`)."""


BAKED_SLOPE = 0.5


"""An absorbed effect is supported when the fitted albedo follows its predicted gain at a
slope above this (:func:`baked_gain_slope`), by :data:`BAKED_SIGNIFICANCE` standard errors:
a slope above 1/2 is where dividing the gain out leaves the albedo flatter within each
material than the fit left it, the albedo then owes more to the light than to the
surface. Measured on own fits of the `knot` (docs/benchmarks.md): clean -0.06 +- 0.03 and
-0.13 +- 0.04, tone curve 0.5x 0.08 +- 0.05, near light 1x 0.04 +- 0.09; interreflection
0.5x 0.95 +- 0.12 and 1x 0.90 +- 0.11."""


BAKED_SIGNIFICANCE = 2.0


BAKED_BLOCK = 0.25


"""Edge of the coarse surface blocks left out in turn by the jackknife of
:func:`baked_gain_slope`: the fitted albedo is smooth over a few cells, so cells are not
independent samples, blocks nearly are."""


def chroma_clusters(albedo: np.ndarray, k: int = 3, seed: int = 0) -> np.ndarray:
    """``[N]`` int: k-means cluster of the chromaticity of the albedos ``[N, 3]``. Light
    that a fit baked into its albedo scales its brightness far more than its colour, so the
    chromaticity still tells the object's materials apart where the brightness does not."""
    chroma = albedo / np.maximum(albedo.sum(-1, keepdims=True), 1e-6)
    return kmeans_labels(chroma[:, :2], k, seed)


@dataclass
class MaterialCells:
    """Pixels gathered into surface cells (:data:`BAKED_CELL`) within each material
    (:func:`chroma_clusters` of the fitted albedo): the fitted albedo as the function on the
    surface that it is, seen once per patch, not once per pixel of each view."""

    index: np.ndarray
    """``[n_pixels]`` the cell of each pixel (into the kept cells; -1: a dropped cell)."""
    count: np.ndarray
    """``[n_cells]`` pixels per kept cell (at least 3)."""
    material: np.ndarray
    """``[n_cells]`` the cell's material cluster."""
    block: np.ndarray
    """``[n_cells]`` the coarse block (:data:`BAKED_BLOCK`) the jackknife leaves out in turn."""

    @classmethod
    def of(cls, p_norm: np.ndarray, albedo: np.ndarray) -> MaterialCells:
        """Cells of the pixels at normalised positions *p_norm* ``[N, 3]`` with fitted albedos ``[N, 3]``."""
        mat = chroma_clusters(albedo)
        keys = np.concatenate([np.floor(p_norm / BAKED_CELL).astype(np.int64), mat[:, None]], 1)
        _, inv, count = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        cell_mat = np.zeros(len(count), np.int64)
        cell_mat[inv] = mat
        cell_block = np.zeros((len(count), 3), np.int64)
        cell_block[inv] = np.floor(p_norm / BAKED_BLOCK).astype(np.int64)
        keep = count >= 3  # a patch seen in at least 3 pixels
        renumber = np.full(len(count), -1, np.int64)
        renumber[keep] = np.arange(int(keep.sum()))
        block = np.unique(cell_block[keep], axis=0, return_inverse=True)[1].reshape(-1) if keep.any() \
            else np.zeros(0, np.int64)
        return cls(renumber[inv], count[keep], cell_mat[keep], block)

    def mean(self, values: np.ndarray) -> np.ndarray:
        """``[n_cells, ...]`` the mean of per-pixel *values* ``[N, ...]`` over each cell."""
        ok = self.index >= 0
        flat = values.reshape(len(values), -1)[ok]
        out = np.stack([np.bincount(self.index[ok], flat[:, j], minlength=len(self.count)) for j in range(flat.shape[1])], -1)
        return (out / self.count[:, None]).reshape(len(self.count), *values.shape[1:])

    def demeaned(self, values: np.ndarray) -> np.ndarray:
        """*values* ``[n_cells, ...]`` less their mean over the cells of the same material."""
        out = values.astype(np.float64).copy()
        for j in np.unique(self.material):
            s = self.material == j
            out[s] -= out[s].mean(0)
        return out

    def material_means(self, values: np.ndarray) -> np.ndarray:
        """``[n_cells, ...]`` each cell's material mean of *values* ``[n_cells, ...]``."""
        return values - self.demeaned(values)

    def locally_demeaned(self, values: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
        """*values* ``[n_cells, ...]`` less their mean over the cells of the same material whose
        centres ``[n_cells, 3]`` lie within *radius* of the cell's (itself included): what
        varies over the surface faster than that scale."""
        from scipy.sparse import coo_matrix
        from scipy.spatial import cKDTree

        n = len(self.count)
        pairs = cKDTree(centres).query_pairs(radius, output_type="ndarray")
        pairs = pairs[self.material[pairs[:, 0]] == self.material[pairs[:, 1]]]
        rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
        cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
        near = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
        flat = values.reshape(n, -1).astype(np.float64)
        local = (near @ flat) / np.asarray(near.sum(1))
        return (flat - local).reshape(values.shape)


def _partial_slope(gram: np.ndarray) -> tuple[float, float] | None:
    """(slope, partial correlation) of y on x with the controls held fixed, from the Gram
    matrix ``[2 + k, 2 + k]`` of the columns (x, y, controls...); None where x has no
    variation of its own beyond the controls."""
    g_cc = gram[2:, 2:]
    proj = np.linalg.pinv(g_cc) @ gram[2:, :2] if len(g_cc) else np.zeros((0, 2))
    resid = gram[:2, :2] - gram[:2, 2:] @ proj  # [[x'Mx, x'My], [y'Mx, y'My]]
    if resid[0, 0] <= 1e-12 * max(gram[0, 0], 1e-300) or resid[1, 1] <= 0:
        return None
    return float(resid[0, 1] / resid[0, 0]), float(resid[0, 1] / np.sqrt(resid[0, 0] * resid[1, 1]))


def jackknife_se(values: np.ndarray) -> float | None:
    """The delete-one jackknife's standard error of the estimates *values* ``[n]`` (None under 3)."""
    n = len(values)
    return float(np.sqrt((n - 1) / n * ((values - values.mean()) ** 2).sum())) if n > 2 else None


def baked_gain_slope(ctx: Context, log_gain: np.ndarray, m: np.ndarray,
                     controls: np.ndarray | None = None) -> dict:
    """How much of the fitted albedo follows a predicted log gain *log_gain* ``[V, H, W]``
    (at the pixels *m*). A fit that baked some light into its albedo has log rho' = log rho
    + log_gain wherever that light falls, so within one material the albedo rises with the
    gain at slope 1; an albedo that owes nothing to it has slope 0.

    Over surface cells within each material (:class:`MaterialCells`), the least-squares
    slope of log luminance(albedo) on the gain and the correlation, each with its standard
    error (jackknife over the blocks of :data:`BAKED_BLOCK`), and ``flatter``: the albedo's
    variance within materials with the gain divided out, over its variance as fitted. Below
    1 (a slope above 1/2), the albedo is flatter without the light than with it.

    *controls* ``[V, H, W, C]``: what else the albedo may follow, held fixed in the
    regression (log a = slope g + C c within each material): the slope is then the
    albedo's change with the part of the gain that the controls do not predict (still 1
    where the light was baked in), and the correlation is the partial one."""
    b = ctx.buf
    alb = b.albedo[m]
    a = np.log(np.maximum(luminance(alb), 1e-3))
    g = log_gain[m]
    out = {"slope": 0.0, "slope_se": None, "correlation": 0.0, "correlation_se": None, "flatter": 1.0,
           "cells": 0}  # not measurable
    if len(a) < 100:
        return out
    C = np.zeros((len(a), 0)) if controls is None else controls[m].reshape(len(a), -1)
    cells = MaterialCells.of(b.p_norm[m], alb)
    if len(cells.count) < 30:
        return out
    cell_a = cells.demeaned(cells.mean(a))
    cell_g = cells.demeaned(cells.mean(g))
    cell_c = cells.demeaned(cells.mean(C)) if C.shape[1] else np.zeros((len(cells.count), 0))

    def partial(s) -> tuple[np.ndarray, np.ndarray]:
        """The albedo and the gain over the cells *s*, the controls' part taken out."""
        g_s, a_s = cell_g[s], cell_a[s]
        if cell_c.shape[1]:
            c_s = cell_c[s]
            g_s = g_s - c_s @ np.linalg.lstsq(c_s, g_s, rcond=None)[0]
            a_s = a_s - c_s @ np.linalg.lstsq(c_s, a_s, rcond=None)[0]
        return a_s, g_s

    def slope_of(s) -> tuple[float, float] | None:
        """(slope, correlation) over the cells *s*; None where the gain has no variation of its own there."""
        a_s, g_s = partial(s)
        d = float(g_s @ g_s)
        return (float(g_s @ a_s) / d, corr(a_s, g_s)) if d > 1e-12 else None

    everywhere = np.ones(len(cell_a), bool)
    whole = slope_of(everywhere)
    if whole is None:
        return out
    n_blocks = int(cells.block.max()) + 1
    jack = np.asarray([j for j in (slope_of(cells.block != k) for k in range(n_blocks)) if j is not None]).reshape(-1, 2)
    cell_a, cell_g = partial(everywhere)
    return {"slope": whole[0], "slope_se": jackknife_se(jack[:, 0]), "correlation": whole[1],
            "correlation_se": jackknife_se(jack[:, 1]),
            "flatter": float(((cell_a - cell_g) ** 2).sum() / max(float(cell_a @ cell_a), 1e-12)),
            "cells": int(len(cell_a)), "blocks": n_blocks}
