"""Named run configurations (``invrender fit --preset NAME``)."""

from __future__ import annotations

import dataclasses

from .errors import InvRenderError
from .geometry.sdf import SDFConfig
from .optim.trainer import RunConfig


def fast() -> RunConfig:
    """Default: hash-grid SDF (12 levels, 2 x 64 MLP), 3000 steps of 2048 rays."""
    return RunConfig()


def quality() -> RunConfig:
    """Longer and wider batches of the default network (about 3x the time of ``fast``)."""
    cfg = RunConfig()
    cfg.fit = dataclasses.replace(cfg.fit, iters=6000, batch_rays=4096)
    return cfg


def idr() -> RunConfig:
    """IDR's reference network (positional encoding, 8 x 256, skip at 4) with IDR's learning
    rate. Slow on a CPU (see docs/benchmarks.md): meant as the reference, not the default."""
    cfg = RunConfig()
    cfg.sdf = SDFConfig.idr()
    cfg.renderer = dataclasses.replace(cfg.renderer, hidden=256, layers=4, position_frequencies=0,
                                       reflection_frequencies=0)
    cfg.fit = dataclasses.replace(cfg.fit, lr=5e-4, batch_rays=1024, iters=2000)
    return cfg


def tiny() -> RunConfig:
    """For tests and smoke runs on 32x32 captures: a small grid and short schedule."""
    cfg = RunConfig()
    cfg.sdf = dataclasses.replace(cfg.sdf, hash_levels=8, hash_log2_size=14, hash_max_resolution=128)
    cfg.fit = dataclasses.replace(cfg.fit, iters=300, batch_rays=1024, eikonal_points=1024,
                                  coarse_to_fine=(), log_every=50, checkpoint_every=100000,
                                  preview_every=0, mesh_resolution=128)
    cfg.trace = dataclasses.replace(cfg.trace, max_steps=32, n_samples=32)
    return cfg


PRESETS = {"fast": fast, "quality": quality, "idr": idr, "tiny": tiny}


def preset(name: str) -> RunConfig:
    if name not in PRESETS:
        raise InvRenderError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]()
