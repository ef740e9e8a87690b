"""How much texture a capture gives multi-view stereo: a plane sweep (NCC of 5x5 grey sRGB
patches, 96 camera depths across the bounding sphere, the best half of the neighbour views
within 45 degrees) for the 4 highest training views, each depth against gt/depth.

    python scripts/plane_sweep_probe.py runs/s25/bowl-clean-s100

Prints per view the median |depth error| (normalised units), the share of pixels within 0.05
of the true depth, and that share among the confident pixels (cost 1 - NCC < 0.2). Patches
are axis-aligned in every view (no homography warp) and occlusion is only handled by
keeping the best half of the views, so the figures bound what a simple stereo gets."""
import sys, time
import numpy as np
import invrender  # noqa
from invrender.data import load_dataset
from invrender.data.image_io import linear_to_srgb, read_exr
from invrender.optim.trainer import holdout_split
from scipy import ndimage

if len(sys.argv) != 2:
    sys.exit(__doc__)

root = sys.argv[1]
vs = load_dataset(root)
train, _ = holdout_split(vs.n_views, 8)
H, W = vs.resolution
gray = linear_to_srgb(vs.images).mean(-1).astype(np.float32)  # [V, H, W]
scale = vs.scale_mat[0, 0]
C = vs.c2w[:, :3, 3]
tops = sorted(train, key=lambda i: -C[i, 1])[:4]
R = 2  # patch radius
offs = np.array([(dx, dy) for dy in range(-R, R + 1) for dx in range(-R, R + 1)], float)

def bilinear(img, x, y):
    x = np.clip(x, 0, W - 1.001); y = np.clip(y, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int); fx, fy = x - x0, y - y0
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
            + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)

def ncc(a, b):
    a = a - a.mean(-1, keepdims=True); b = b - b.mean(-1, keepdims=True)
    return (a * b).sum(-1) / np.sqrt((a * a).sum(-1) * (b * b).sum(-1) + 1e-6)

for ref in tops:
    t0 = time.time()
    K, c2w = vs.K[ref], vs.c2w[ref]
    rr, cc = np.nonzero(ndimage.binary_erosion(vs.masks[ref], iterations=R + 1))
    pix = np.stack([cc, rr, np.ones_like(cc)], 1).astype(float)
    dcam = pix @ np.linalg.inv(K).T  # z = 1
    d = dcam @ c2w[:3, :3].T; o = c2w[:3, 3]
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    b = dn @ o; c = o @ o - 1.0; disc = np.maximum(b * b - c, 0)
    tn, tf = -b - np.sqrt(disc), -b + np.sqrt(disc)
    zn, zf = tn * (dn @ c2w[:3, 2]), tf * (dn @ c2w[:3, 2])
    ref_patch = np.stack([bilinear(gray[ref], cc + ox, rr + oy) for ox, oy in offs], -1)  # [P, 25]
    # neighbours: training views within 45 degrees of the reference's viewing direction
    fwd = c2w[:3, 2]
    nbrs = [j for j in train if j != ref and np.degrees(np.arccos(np.clip(vs.c2w[j, :3, 2] @ fwd, -1, 1))) < 45]
    Z = 96
    best_cost = np.full(len(pix), np.inf); best_z = np.zeros(len(pix))
    for k in range(Z):
        z = zn + (zf - zn) * (k + 0.5) / Z
        p = o + d * z[:, None]  # camera depth z along each pixel's ray (d has unit z in the camera)
        sc = []
        for j in nbrs:
            uv, _ = vs.project(p, j)
            u, v = uv[:, 0], uv[:, 1]
            patch = np.stack([bilinear(gray[j], u + ox, v + oy) for ox, oy in offs], -1)
            s = ncc(ref_patch, patch)
            s[~vs.masks[j][np.clip(v.round().astype(int), 0, H - 1), np.clip(u.round().astype(int), 0, W - 1)]] = -1
            sc.append(s)
        sc = np.sort(np.stack(sc), 0)[::-1]
        cost = 1 - sc[: max(2, len(nbrs) // 2)].mean(0)  # best half of the neighbours
        better = cost < best_cost; best_cost[better] = cost[better]; best_z[better] = z[better]
    gt = read_exr(f"{root}/gt/depth/{vs.view_ids[ref]:04d}.exr", ("Z",))
    gt = np.asarray(gt).reshape(H, W, -1)[..., 0][rr, cc] / scale
    err = best_z - gt
    print(f"view {vs.view_ids[ref]} (camera y {C[ref,1]:.2f}), {len(nbrs)} neighbours, {len(pix)} px, {time.time()-t0:.0f}s: "
          f"|depth err| median {np.median(np.abs(err)):.3f}, within 0.05: {(np.abs(err) < 0.05).mean():.2f}, "
          f"confident (cost < 0.2) {(best_cost < 0.2).mean():.2f} of which within 0.05: {(np.abs(err[best_cost < 0.2]) < 0.05).mean():.2f}", flush=True)
