"""The equirect convention of invrender.light.envmap is the one Mitsuba's envmap uses."""

from __future__ import annotations

import numpy as np

from invrender.light.envmap import direction_to_uv, equirect_directions, pixel_solid_angles


def test_directions_and_solid_angles():
    d = equirect_directions(16, 32)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    uv = direction_to_uv(d)
    assert np.allclose(uv[1:-1, :, 0], (np.arange(32) + 0.5) / 32)  # u is undefined on the pole rows
    assert np.allclose(uv[1:-1, :, 1], (np.arange(1, 15) / 15)[:, None])
    assert np.isclose(pixel_solid_angles(16, 32).sum(), 4 * np.pi)


def test_matches_mitsuba_envmap():
    """Looking along a direction d with a narrow camera sees the map's value at d."""
    from invrender.variant import set_variant

    mi = set_variant()
    h, w = 32, 64
    rng = np.random.default_rng(0)
    env = rng.uniform(0.1, 1.0, (h, w, 3)).astype(np.float32)
    scene = mi.load_dict({"type": "scene", "env": {"type": "envmap", "bitmap": mi.Bitmap(env)}})
    dirs = equirect_directions(h, w)
    for row, col in [(5, 3), (16, 40), (25, 60), (10, 31), (1, 7), (30, 50)]:
        d = dirs[row, col]
        ray = mi.Ray3f(mi.Point3f(0, 0, 0), mi.Vector3f(*d.tolist()))
        si = scene.ray_intersect(ray)
        emitter = scene.environment()
        val = np.array(emitter.eval(si)).ravel()
        assert np.allclose(val, env[row, col], rtol=1e-4), (row, col, val, env[row, col])
