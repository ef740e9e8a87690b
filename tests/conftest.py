"""Shared fixtures. Every synthetic capture in the suite uses the same tiny configuration
(32x32, few views, same spp), so Mitsuba's kernels compile once and are reused."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

TINY = {"res": 32, "spp": 16}


def tiny_spec(scene: str = "knot", views: int = 8):
    """A built-in scene shrunk for tests: 32x32, 16 spp, 64-spp effect maps, 96^3 mesh."""
    from invrender.synthetic.spec import load_scene_spec

    spec = load_scene_spec(REPO / "scenes" / f"{scene}.toml")
    spec.render = dataclasses.replace(spec.render, effect_spp=64, aov_spp=4)
    spec.object = dataclasses.replace(spec.object, mesh_resolution=96)
    spec.camera = dataclasses.replace(spec.camera, views=views)
    return spec


@pytest.fixture(scope="session")
def knot_capture(tmp_path_factory) -> Path:
    """8 views of the default scene at 32x32, no effects."""
    from invrender import synth

    out = tmp_path_factory.mktemp("captures") / "knot"
    synth(tiny_spec("knot"), out, quiet=True, **TINY)
    return out


@pytest.fixture(scope="session")
def effect_capture(tmp_path_factory):
    """Factory: (scene, effect) -> capture dir with 4 views at 32x32 (cached per session)."""
    from invrender import synth

    cache: dict = {}
    root = tmp_path_factory.mktemp("effects")

    def make(scene: str, effect: str | None) -> Path:
        key = (scene, effect)
        if key not in cache:
            out = root / f"{scene}-{effect or 'clean'}"
            synth(tiny_spec(scene, views=4), out, effects=[effect] if effect else None, quiet=True, **TINY)
            cache[key] = out
        return cache[key]

    return make


@pytest.fixture(scope="session")
def blob_capture(tmp_path_factory):
    from invrender import synth
    from invrender.synthetic.spec import load_scene_spec

    spec = load_scene_spec(REPO / "scenes" / "blob.toml")
    spec.render = dataclasses.replace(spec.render, aov_spp=4)
    spec.object = dataclasses.replace(spec.object, mesh_resolution=96)
    out = tmp_path_factory.mktemp("fit") / "blob"
    synth(spec, out, views=16, res=32, spp=32, quiet=True)
    return out


@pytest.fixture(scope="session")
def blob_run(blob_capture, tmp_path_factory):
    """The tiny preset fitted to the blob capture for 300 steps (shared by fit/render tests)."""
    from invrender.optim.trainer import fit
    from invrender.presets import tiny

    run = tmp_path_factory.mktemp("runs") / "blob"
    cfg = tiny()
    metrics = fit(blob_capture, run, cfg, quiet=True)
    return run, metrics, cfg


@pytest.fixture(scope="session")
def blob_material_run(blob_run, blob_capture, tmp_path_factory):
    """A copy of ``blob_run`` with a short material-and-light stage (shared by the material,
    relight and export tests)."""
    import shutil

    from invrender.optim.material import MaterialFitConfig, fit_material

    src, _, _ = blob_run
    run = tmp_path_factory.mktemp("material") / "blob"
    shutil.copytree(src, run)
    metrics = fit_material(run, blob_capture, MaterialFitConfig(iters=200, batch_rays=1024, lobes=32, log_every=20),
                           quiet=True)
    return run, metrics
