"""What bounds the diagnosis of a synthetic capture against another capture's fit: the
measurements behind docs/benchmarks.md, twenty-second session, items 3-5 (the polished-metal
`knot`'s tone curve, near light and noise floor).

    python scripts/glossy_limits_probe.py RUN CAPTURE [CAPTURE ...] [--clean CLEAN]
        [--second SECOND] [--near-light-seed S] [--buffers DIR]

For each CAPTURE (made by `invrender synth`, diagnosed against RUN as `diagnose` does):

* **tone**: the median photo / model ratio per decile of the model's radiance (interior
  training pixels), beside the curve the `tone_curve` signature fits, and with ``--clean``
  (a clean capture of the same scene through the same cameras) the ratio of the two
  captures' ratios: the response the capture adds to the model's own error.
* **near** (captures with a `near_light` effect): how concentrated the true effect is
  (`gt/effect`), what the true effect map would explain of the training L1 beside a gain,
  what the model's point light explains at the true position (``--near-light-seed``: the
  capture's synth seed, from which the position is drawn as `invrender synth` draws it),
  with 4 and 12 reweightings of the L1 solver, and how the model's highlights correlate
  with the true ones with the fitted or the true normals and roughness.
* **noise** (with ``--second``: the same capture rendered again with another sampler seed,
  ``invrender.synth(SCENE, OUT, seed=S, sampler_seed=7)``): per intensity bin, the true
  noise (median-based and mean-square variance), the residual's pixel-scale variance at
  three scales (full, 2 x 2 and 4 x 4 averages) and the two- and three-scale white-noise
  estimates.

``--buffers DIR``: keep the renders there (``NAME.pkl``) and reuse them on the next run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (libLLVM before drjit)
from invrender.data import load_dataset
from invrender.data.image_io import read_exr
from invrender.diagnose.core import DiagnoseConfig, SharedRenders, prepare
from invrender.diagnose.effects import LIBRARY
from invrender.diagnose.effects.base import _interior, channel_gain, l1_lstsq
from invrender.diagnose.effects.noise import _noise_pixels
from invrender.diagnose.where import _binned, _highpass_variance, luminance


def load(run: str, capture: Path, shared: SharedRenders, keep: Path | None):
    """The analysis context of *capture* against *run* (renders reused from *keep*)."""
    cache = keep / f"{capture.name}.pkl" if keep else None
    if cache is not None and cache.exists():
        kw = pickle.loads(cache.read_bytes())
    else:
        kw = shared.inputs(str(capture))
        if cache is not None:
            keep.mkdir(parents=True, exist_ok=True)
            cache.write_bytes(pickle.dumps(kw, protocol=4))
    prep = prepare(run, str(capture), DiagnoseConfig(), buffers=kw["buffers"], layers=kw["layers"])
    return prep, prep.context()


def decile_ratios(ctx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(decile median radiance, median photo / median model, the fitted curve's the same)."""
    m = ctx.split.train_mask() & _interior(ctx)
    x, y = ctx.buf.radiance[m].reshape(-1), ctx.buf.photo[m].reshape(-1)
    curve = LIBRARY["tone_curve"]._fit(ctx)[0]
    lx = np.log10(np.maximum(x, 1e-5))
    edges = np.quantile(lx, np.linspace(0, 1, 11))
    mids, data, fitted = [], [], []
    for a, b in zip(edges[:-1], edges[1:]):
        k = (lx >= a) & (lx <= b)
        mids.append(np.median(x[k]))
        data.append(np.median(y[k]) / np.median(x[k]))
        fitted.append(np.median(curve(x[k])) / np.median(x[k]))
    return np.array(mids), np.array(data), np.array(fitted)


def tone(name: str, ctx, clean_ratio: np.ndarray | None) -> None:
    sig = LIBRARY["tone_curve"].signature(ctx)
    mids, data, fitted = decile_ratios(ctx)
    print(f"[tone] {name}: supported {sig.supported}, beyond the gain {sig.stats['explained_beyond_gain']:.4f}, "
          f"noise log slopes {sig.stats['noise_log_slopes_dark_bright']}")
    print("  model radiance   " + " ".join(f"{v:7.3f}" for v in mids))
    print("  photo / model    " + " ".join(f"{v:7.2f}" for v in data))
    print("  fitted curve     " + " ".join(f"{v:7.2f}" for v in fitted))
    if clean_ratio is not None:
        print("  / clean capture's" + " ".join(f"{v:7.2f}" for v in data / clean_ratio))


def near_light_position(seed: int) -> np.ndarray:
    """The near light's position in normalised coordinates as `invrender synth` draws it
    (no pose error in the capture: the direction is the generator's first draw)."""
    d = np.random.default_rng(seed).normal(size=3)
    d[1] = abs(d[1]) + 0.5
    return 1.6 * d / np.linalg.norm(d)


def near(name: str, ctx, capture: Path, seed: int | None) -> None:
    nl = LIBRARY["near_light"]
    b = ctx.buf
    gt = np.stack([read_exr(capture / "gt" / "effect" / f"{v:04d}.exr")[..., :3] for v in b.view_ids]).astype(np.float32)
    pos, coef, explained = nl._fit(ctx)
    eff = luminance(gt)[b.hit]
    e = np.sort(eff)[::-1]
    c = np.cumsum(e) / max(e.sum(), 1e-12)
    res = luminance(ctx.residual)[b.hit]
    print(f"[near] {name}: signature {explained:.4f}, light found at {np.round(pos, 3).tolist()}; half the effect's "
          f"energy in {np.searchsorted(c, 0.5) / len(e):.3%} of the object's pixels, 90 % in "
          f"{np.searchsorted(c, 0.9) / len(e):.3%}; corr(residual, effect) {np.corrcoef(res, eff)[0, 1]:.3f}")
    tm = ctx.split.train_mask() & b.hit
    obj, t, g_e = ctx.obj[tm], ctx.target_obj[tm], gt[tm]
    e_gain = e_map = 0.0
    for ch in range(3):
        x0 = l1_lstsq(obj[:, ch:ch + 1], t[:, ch], iters=12)
        e_gain += np.abs(obj[:, ch:ch + 1] @ x0 - t[:, ch]).mean()
        A = np.stack([obj[:, ch], g_e[:, ch]], -1)
        e_map += np.abs(A @ l1_lstsq(A, t[:, ch], iters=12) - t[:, ch]).mean()
    print(f"  the true effect map beside a gain explains {1 - e_map / e_gain:.3f} of the training L1")
    cands = nl._mirror_ray_candidates(ctx, ctx.split.train_mask())
    if seed is None:
        return
    true = near_light_position(seed)
    print(f"  true position {np.round(true, 3).tolist()}: the found light {np.linalg.norm(pos - true):.2f} from it, "
          f"the mirror-ray candidates {sorted(round(float(np.linalg.norm(q - true)), 2) for q in cands)}")

    def explained_at(c2, iters: int) -> float:
        idx = np.flatnonzero((c2.split.train_mask() & c2.buf.hit).reshape(-1))
        sub = np.random.default_rng(0).choice(idx, min(len(idx), 30000), replace=False)
        ms = np.zeros(c2.buf.hit.size, bool)
        ms[sub] = True
        ms = ms.reshape(c2.buf.hit.shape)
        o, tt, cov = c2.obj[ms], c2.target_obj[ms], c2.buf.coverage[ms][:, None]
        g = channel_gain(o, tt)
        eg = sum(float(np.abs(g[k] * o[:, k] - tt[:, k]).mean()) for k in range(3))
        sd, ss = (cov * s for s in nl._shading(c2, true, ms))
        err = 0.0
        for k in range(3):
            A = np.stack([o[:, k], sd[:, k], ss[:, k]], -1)
            err += float(np.abs(A @ l1_lstsq(A, tt[:, k], iters=iters, nonneg=(1, 2)) - tt[:, k]).mean())
        return 1.0 - err / eg

    for floor in (None, 0.1, 0.2, 0.3):
        c2 = ctx if floor is None else dataclasses.replace(
            ctx, buf=dataclasses.replace(b, roughness=np.maximum(b.roughness, floor)), cache={})
        print(f"  at the true position, roughness floor {floor}: explained {explained_at(c2, 4):.4f} "
              f"(4 reweightings), {explained_at(c2, 12):.4f} (12)")

    def gt_layer(kind, n):
        return np.stack([read_exr(capture / "gt" / kind / f"{v:04d}.exr")[..., :n] for v in b.view_ids]).astype(np.float32)

    normal, rough = gt_layer("normal", 3), gt_layer("roughness", 1)[..., 0]
    cosang = (normal[b.hit] * b.normal[b.hit]).sum(-1) / np.maximum(np.linalg.norm(normal[b.hit], axis=-1), 1e-6)
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    print(f"  normal error (deg) median {np.median(ang):.2f}, 90th percentile {np.quantile(ang, 0.9):.2f}; roughness "
          f"fitted median {np.median(b.roughness[b.hit]):.3f}, true {np.quantile(rough[b.hit], [0.1, 0.9]).round(3).tolist()}")
    for label, repl in (("fitted", {}), ("true normals", {"normal": normal}),
                        ("true normals and roughness", {"normal": normal, "roughness": rough})):
        c3 = dataclasses.replace(ctx, buf=dataclasses.replace(b, **repl), cache={})
        _, spec = nl._shading(c3, true, b.hit)
        print(f"  corr(model highlight at the true position, true effect), {label}: "
              f"{np.corrcoef(spec.mean(-1), gt.mean(-1)[b.hit])[0, 1]:.3f}")


def noise(name: str, ctx, second: Path) -> None:
    res, inten, valid = ctx.residual, ctx.base, _noise_pixels(ctx)
    from scipy import ndimage

    v, h, w = res.shape[:3]

    def down(a, k):
        a = a[:, :k * (h // k), :k * (w // k)]
        return a.reshape(v, h // k, k, w // k, k, *a.shape[3:]).mean((2, 4))

    ok = np.stack([ndimage.binary_erosion(m, iterations=2) for m in valid])
    x1 = inten[ok].reshape(-1)
    edges = np.quantile(x1, np.linspace(0, 1, 13))
    scales = []
    for k in (1, 2, 4):
        okk, r, x = ok, res, inten
        if k > 1:
            okk = np.stack([ndimage.binary_erosion(m, iterations=1) for m in down(ok.astype(np.float32), k) >= 1.0])
            r, x = down(res, k), down(inten, k)
        xs, vk, _ = _binned(x[okk].reshape(-1), _highpass_variance(r, okk).reshape(-1), edges)
        scales.append((xs, vk))
    (xs, v0), (_, v1), (_, v2) = scales
    two = np.maximum(4 * (v0 - v1) / 3, 0)
    three = (v0 * v2 - v1 ** 2) / (v0 / 16 + v2 - v1 / 2)
    photo2 = np.asarray(load_dataset(str(second)).images, np.float64)[..., :3]
    tv = (0.5 * (ctx.buf.photo.astype(np.float64) - photo2) ** 2)[ok].reshape(-1)
    _, t_med, _ = _binned(x1, tv, edges)
    t_mean = np.array([tv[(x1 >= a) & (x1 <= b)].mean() for a, b in zip(edges[:-1], edges[1:])])
    print(f"[noise] {name}: per intensity bin (variances)")
    print("  intensity  true(median) true(mean)  v(1x1)     v(2x2)     v(4x4)     two-scale  three-scale")
    for row in zip(xs, t_med, t_mean, v0, v1, v2, two, three):
        print("  " + " ".join(f"{q:10.3e}" for q in row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("captures", nargs="+", type=Path)
    ap.add_argument("--clean", type=Path, default=None, help="a clean capture through the same cameras")
    ap.add_argument("--second", type=Path, default=None, help="the clean capture rendered again (another sampler seed)")
    ap.add_argument("--near-light-seed", type=int, default=None, help="the near-light capture's synth seed")
    ap.add_argument("--buffers", type=Path, default=None, help="keep / reuse the renders in this directory")
    args = ap.parse_args()
    shared = SharedRenders(args.run)
    clean_ratio = None
    if args.clean is not None:
        _, ctx = load(args.run, args.clean, shared, args.buffers)
        clean_ratio = decile_ratios(ctx)[1]
        tone(args.clean.name, ctx, None)
        if args.second is not None:
            noise(args.clean.name, ctx, args.second)
    for cap in args.captures:
        _, ctx = load(args.run, cap, shared, args.buffers)
        tone(cap.name, ctx, clean_ratio)
        effects = json.loads((cap / "gt" / "scene.json").read_text()).get("effects", {})
        if "near_light" in effects:
            near(cap.name, ctx, cap, args.near_light_seed)


if __name__ == "__main__":
    main()
