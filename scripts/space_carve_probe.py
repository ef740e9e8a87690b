"""Photo-consistent space carving of a capture (the twenty-ninth session's prototype, not kept):
the visual hull of the training views' masks on a G^3 grid, then passes that carve every
surface voxel seen by >= 4 views whose sRGB colours there (the brightest quarter left out)
spread by more than TAU; each pass renders every view's first-hit depth through the current
volume for visibility. Writes OUT.ply (dataset world coordinates) and OUT.npy (the grid), and
prints how much of the true surface (gt/mesh.ply) was carved away.

    python scripts/space_carve_probe.py CAPTURE OUT.ply [G] [TAU]
"""
import sys, time
import numpy as np
import invrender  # noqa
from invrender.data import load_dataset
from invrender.data.image_io import linear_to_srgb
from invrender.optim.trainer import holdout_split
from scipy import ndimage

root, out = sys.argv[1], sys.argv[2]
G = int(sys.argv[3]) if len(sys.argv) > 3 else 96
tau = float(sys.argv[4]) if len(sys.argv) > 4 else 0.06
vs = load_dataset(root)
train, _ = holdout_split(vs.n_views, 8)
H, W = vs.resolution
imgs = linear_to_srgb(vs.images[train]).astype(np.float32)
masks = vs.masks[train]
K, c2w = vs.K[train], vs.c2w[train]
w2c = np.linalg.inv(c2w)
vox = 2.0 / G
ax = -1 + vox * (np.arange(G) + 0.5)
X = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
t0 = time.time()

def project(p, i):
    pc = p @ w2c[i, :3, :3].T + w2c[i, :3, 3]
    uvw = pc @ K[i].T
    return uvw[:, :2] / uvw[:, 2:3], pc[:, 2]

occ = (np.linalg.norm(X, axis=1) < 1.0)
for i in range(len(train)):
    uv, z = project(X, i)
    c, r = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    inside = (c >= 0) & (c < W) & (r >= 0) & (r < H) & (z > 0)
    m = np.zeros(len(X), bool); m[inside] = masks[i][r[inside], c[inside]]
    occ &= m | ~inside
occ = occ.reshape(G, G, G)
print("visual hull voxels", occ.sum(), f"{time.time()-t0:.1f}s")

# rays of every masked pixel of every view (normalised coords)
rays = []
for i in range(len(train)):
    rr, cc = np.nonzero(masks[i])
    pix = np.stack([cc, rr, np.ones_like(cc)], 1).astype(np.float64)
    d_cam = pix @ np.linalg.inv(K[i]).T
    d = d_cam @ c2w[i, :3, :3].T; d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(c2w[i, :3, 3], d.shape)
    rays.append((rr, cc, o, d))

def first_hits(occ, i, step=0.5):
    rr, cc, o, d = rays[i]
    b = (o * d).sum(1); c = (o * o).sum(1) - 1.0; disc = np.maximum(b * b - c, 0)
    tn, tf = -b - np.sqrt(disc), -b + np.sqrt(disc)
    ts = np.arange(0, 2.0, step * vox)
    hit_t = np.full(len(d), np.inf)
    alive = np.ones(len(d), bool)
    for t in ts:
        tt = tn + t
        p = o + tt[:, None] * d
        idx = np.floor((p + 1) / vox).astype(int)
        ok = alive & (tt < tf) & np.all((idx >= 0) & (idx < G), 1)
        h = np.zeros(len(d), bool)
        h[ok] = occ[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
        hit_t[h] = tt[h]; alive &= ~h
        if not alive.any(): break
    return hit_t

cam_pos = c2w[:, :3, 3]
for it in range(200):
    surf = occ & ~ndimage.binary_erosion(occ, border_value=0)
    sidx = np.argwhere(surf); sp = -1 + vox * (sidx + 0.5)
    cols = np.full((len(train), len(sp), 3), np.nan, np.float32)
    for i in range(len(train)):
        ht = first_hits(occ, i)
        dmap = np.full((H, W), np.inf); rr, cc, _, _ = rays[i]; dmap[rr, cc] = ht
        uv, z = project(sp, i)
        c, r = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
        inside = (c >= 0) & (c < W) & (r >= 0) & (r < H)
        dist = np.linalg.norm(sp - cam_pos[i], axis=1)
        vis = np.zeros(len(sp), bool)
        vis[inside] = np.abs(dmap[r[inside], c[inside]] - dist[inside]) < 1.0 * vox
        cols[i, vis] = imgs[i][r[vis], c[vis]]
    n_vis = np.sum(~np.isnan(cols[:, :, 0]), 0)
    # robust spread: drop the brightest quarter of the views (highlights), std of the rest
    lum = np.nanmean(cols, 2)
    order = np.argsort(np.where(np.isnan(lum), np.inf, lum), 0)
    keep_n = np.maximum((n_vis * 0.75).astype(int), 1)
    rank = np.empty_like(order); np.put_along_axis(rank, order, np.arange(len(train))[:, None].repeat(len(sp), 1), 0)
    sel = (rank < keep_n[None]) & ~np.isnan(lum)
    c_sel = np.where(sel[:, :, None], cols, np.nan)
    spread = np.nanmean(np.nanstd(c_sel, 0), 1)
    carve = (n_vis >= 4) & (spread > tau)
    print(f"pass {it}: surface {len(sp)}, carved {carve.sum()}, median spread {np.nanmedian(spread):.3f}, {time.time()-t0:.0f}s", flush=True)
    if carve.sum() == 0: break
    occ[tuple(sidx[carve].T)] = False

from skimage import measure
import trimesh
sdf_grid = ndimage.distance_transform_edt(~occ) - ndimage.distance_transform_edt(occ)
v, f, _, _ = measure.marching_cubes(sdf_grid.astype(np.float32), 0.0)
v = -1 + vox * (v + 0.5)
trimesh.Trimesh(vs.to_world(v), f, process=False).export(out)
np.save(out.replace(".ply", ".npy"), occ)
print("wrote", out)

# how much of the true surface the carving removed
gt = trimesh.load(root + "/gt/mesh.ply")
p = vs.to_normalized(gt.sample(50000))
idx = np.clip(np.floor((p + 1) / vox).astype(int), 0, G - 1)
for k in (1, 2, 3):
    dil = ndimage.binary_dilation(occ, iterations=k)
    print(f"true surface points outside the carved volume dilated by {k} voxel(s): {1 - dil[tuple(idx.T)].mean():.4f}")
