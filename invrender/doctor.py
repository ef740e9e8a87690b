"""Environment self-check (``invrender doctor``): versions, variant, libLLVM, threads, and a
32x32 white-furnace render whose answer is known in closed form."""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass


@dataclass
class DoctorReport:
    python: str
    mitsuba: str
    drjit: str
    variant: str
    llvm_path: str | None
    llvm_version: int | None
    llvm_source: str | None
    cuda: bool
    threads: int
    render_seconds: float
    render_mean: float
    render_expected: float
    render_ok: bool

    def to_dict(self) -> dict:
        return asdict(self)


def doctor(variant: str | None = None) -> DoctorReport:
    """Run the self-check. The test render is a diffuse sphere (albedo 0.5) under a uniform
    environment of radiance 1 with direct lighting: every visible point reflects exactly 0.5
    (a convex object sees the whole hemisphere), so the mean over the sphere must be 0.5."""
    from .variant import available_backends, llvm_library, set_variant

    mi = set_variant(variant)
    import drjit as dr

    lib = llvm_library()
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2, "hide_emitters": True},
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 4], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 32, "pixel_format": "rgba",
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 64}},
        "sphere": {"type": "sphere", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
    })
    import numpy as np

    t0 = time.perf_counter()
    img = np.array(mi.render(scene, seed=0))
    seconds = time.perf_counter() - t0
    inside = img[..., 3] > 0.999
    mean = float(img[inside][:, :3].mean()) if inside.any() else float("nan")
    ok = bool(np.isfinite(img).all() and inside.sum() > 100 and abs(mean - 0.5) < 0.02)
    return DoctorReport(
        python=platform.python_version(), mitsuba=mi.__version__, drjit=dr.__version__,
        variant=mi.variant(), llvm_path=str(lib.path) if lib else None,
        llvm_version=lib.major if lib else None, llvm_source=lib.source if lib else None,
        cuda=available_backends()["cuda"], threads=int(dr.thread_count()),
        render_seconds=seconds, render_mean=mean, render_expected=0.5, render_ok=ok,
    )
