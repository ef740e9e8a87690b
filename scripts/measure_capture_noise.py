"""Monte Carlo noise of synthetic photos: clean, with the subsurface effect, with the near light.

    python scripts/measure_capture_noise.py [--scene scenes/knot.toml] [--views 4] [--res 128]

Each configuration is rendered twice with different sampler seeds (same cameras, same
effect parameters). The noise is the
std of the difference over sqrt(2), inside the mask, divided by the mean radiance there.
Subsurface is measured with ``render.medium_spp_factor`` 1 and at its default, which is the
check that the factor keeps a medium's photos as noisy as a clean capture's. The near light
is measured too: ``synth`` renders it apart from the environment (see ``_Renderer.scene``).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

import invrender  # noqa: F401  (sets up libLLVM before drjit)
from invrender.data.image_io import read_exr
from invrender.synthetic.capture import synth
from invrender.synthetic.spec import RenderSpec, load_scene_spec


def capture(scene: str, effects, sampler_seed: int, factor: int, views: int, res: int, out: Path) -> None:
    spec = load_scene_spec(scene)
    spec.render = dataclasses.replace(spec.render, medium_spp_factor=factor)
    synth(spec, out, effects=effects, seed=1, sampler_seed=sampler_seed, views=views, res=res, quiet=True, overwrite=True)


def noise(a: Path, b: Path, views: int) -> tuple[float, float]:
    """(relative, absolute) noise of the photos in *a* and *b* inside the mask."""
    import imageio.v3 as iio

    A = np.stack([read_exr(a / "image_hdr" / f"{i:04d}.exr")[..., :3] for i in range(views)])
    B = np.stack([read_exr(b / "image_hdr" / f"{i:04d}.exr")[..., :3] for i in range(views)])
    m = np.stack([np.asarray(iio.imread(a / "mask" / f"{i:04d}.png")) > 127 for i in range(views)])
    if m.ndim == 4:
        m = m[..., 0]
    d, mu = (A - B)[m], 0.5 * (A + B)[m]
    sigma = float(np.sqrt((d**2).mean() / 2))
    return sigma / float(mu.mean()), sigma


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="scenes/knot.toml")
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--res", type=int, default=128)
    args = ap.parse_args()
    default = RenderSpec().medium_spp_factor
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        for label, effects, factor in [("clean", None, 1), ("subsurface, factor 1", ["subsurface"], 1),
                                       (f"subsurface, factor {default}", ["subsurface"], default),
                                       ("near light", ["near_light"], 1)]:
            capture(args.scene, effects, 1, factor, args.views, args.res, t / "a")
            capture(args.scene, effects, 2, factor, args.views, args.res, t / "b")
            rel, sigma = noise(t / "a", t / "b", args.views)
            print(f"{label:24s} relative noise {rel:.3f}, absolute {sigma:.4f}", flush=True)


if __name__ == "__main__":
    main()
