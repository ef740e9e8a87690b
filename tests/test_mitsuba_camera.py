"""Mitsuba's ``perspective`` sensor against the fit's own pinhole convention (OpenCV K, pixel
centres at integer coordinates): every Mitsuba render (relight, export, the diagnosis's
path-traced layers) must put the object where the fit's rays see it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

W, H = 64, 48
CENTRE = np.array([0.3, -0.2, 3.0])  # camera frame (OpenCV: +x right, +y down, +z forward)
RADIUS = 0.25


def _opencv_coverage(K: np.ndarray, sub: int = 8) -> np.ndarray:
    """``[H, W]`` fraction of each pixel whose rays K^-1 (u, v, 1) hit the sphere, pixel
    centres at integer (u, v), *sub* x *sub* rays per pixel."""
    offs = (np.arange(sub) + 0.5) / sub - 0.5
    u = (np.arange(W)[None, :, None, None] + offs[None, None, None, :])
    v = (np.arange(H)[:, None, None, None] + offs[None, None, :, None])
    u, v = np.broadcast_arrays(u, v)
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    b = d @ CENTRE
    hit = b * b - (CENTRE @ CENTRE - RADIUS ** 2) > 0
    return hit.mean((-1, -2))


def _mitsuba_coverage(mi, K: np.ndarray) -> np.ndarray:
    from invrender.render.scene import perspective_sensor

    sensor = perspective_sensor(mi, K, np.eye(4), W, H, spp=64)
    scene = mi.load_dict({"type": "scene", "sensor": sensor, "integrator": {"type": "direct"},
                          "ball": {"type": "sphere", "center": CENTRE.tolist(), "radius": RADIUS}})
    return np.array(mi.render(scene, seed=0))[..., 3]


def _centroid(a: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[:H, :W]
    return np.array([(xs * a).sum(), (ys * a).sum()]) / a.sum()


@pytest.mark.parametrize("cx, cy", [(31.5, 23.5), (40.0, 23.5), (31.5, 15.0), (25.0, 30.0)])
def test_mitsuba_sees_the_object_where_the_opencv_intrinsics_put_it(cx, cy):
    """An off-centre principal point moves the object by the same pixels in both (it moved
    the other way in Mitsuba before: the offset's sign was flipped)."""
    from invrender.variant import set_variant

    mi = set_variant()
    K = np.array([[60.0, 0.0, cx], [0.0, 60.0, cy], [0.0, 0.0, 1.0]])
    ref, got = _opencv_coverage(K), _mitsuba_coverage(mi, K)
    assert ref.sum() > 40  # the ball is in view, away from the border
    np.testing.assert_allclose(_centroid(got), _centroid(ref), atol=0.1)
    assert np.abs(got - ref).sum() / ref.sum() < 0.1


def test_unequal_focal_lengths_render_with_their_mean_or_fail_saying_why():
    """Mitsuba's camera has square pixels: fx != fy is rendered with the mean focal length when
    that moves no pixel by more than SQUARE_PIXEL_TOLERANCE_PX (with a warning above
    SQUARE_PIXEL_WARN_PX), else it is an InvRenderError naming the view and the values."""
    import math
    import warnings

    from invrender.errors import InvRenderError
    from invrender.render.scene import SQUARE_PIXEL_TOLERANCE_PX, mitsuba_intrinsics
    from invrender.variant import set_variant

    mi = set_variant()
    # IDR/DTU-like: fy 0.3 % under fx (1.3 px at the border of a 1600 x 1200 image; 0.05 px here)
    K = np.array([[60.0, 0.0, 33.0], [0.0, 60.0 * 2883.18 / 2892.33, 22.0], [0.0, 0.0, 1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # too small to warn about
        intr = mitsuba_intrinsics(K, W, H)
    assert intr["fov"] == pytest.approx(math.degrees(2 * math.atan(0.5 * W / (0.5 * (K[0, 0] + K[1, 1])))))
    ref, got = _opencv_coverage(K), _mitsuba_coverage(mi, K)
    np.testing.assert_allclose(_centroid(got), _centroid(ref), atol=0.1)

    K_big = np.array([[1000.0, 0.0, 799.5], [0.0, 997.0, 599.5], [0.0, 0.0, 1.0]])  # 1.2 px at 1600 x 1200
    with pytest.warns(UserWarning, match="camera 0007: .*mean focal length 998.5"):
        mitsuba_intrinsics(K_big, 1600, 1200, view="0007")
    K_bad = K_big.copy()
    K_bad[1, 1] = 990.0  # 4.0 px at the image's left and right edges
    assert SQUARE_PIXEL_TOLERANCE_PX < 4.0
    with pytest.raises(InvRenderError, match=r"camera 0007: fx = 1000, fy = 990.*square pixels.*resample"):
        mitsuba_intrinsics(K_bad, 1600, 1200, view="0007")


def test_the_environment_is_turned_to_the_cameras_up():
    """relight's environment map (+y up in Mitsuba's envmap frame) is put upright in the world
    the cameras hold: an orbit of cameras round +y keeps the map as it was, the same orbit with
    the world turned upside down (a structure-from-motion frame, as the real `ethiopian_head`
    capture's, whose cameras hold -y up) turns it over, and cameras that share no up fall back
    to +y with a warning."""
    import warnings

    from invrender.errors import InvRenderError
    from invrender.render.scene import envmap_to_world, world_up
    from invrender.synthetic.capture import camera_rig
    from invrender.synthetic.spec import load_scene_spec
    from invrender.variant import set_variant

    mi = set_variant()
    # +y up: the old behaviour, a turn about +y, is unchanged
    for deg in (0.0, 30.0, -115.0):
        np.testing.assert_allclose(envmap_to_world(np.array([0.0, 1.0, 0.0]), deg),
                                   np.array(mi.ScalarTransform4f().rotate([0, 1, 0], deg).matrix), atol=1e-6)
    for up in ([0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-0.06, -0.94, -0.35]):
        up = np.array(up) / np.linalg.norm(up)
        for deg in (0.0, 40.0):
            m = envmap_to_world(up, deg)
            np.testing.assert_allclose(m[:3, :3] @ [0.0, 1.0, 0.0], up, atol=1e-9)
            np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-9)
            assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)

    root = Path(__file__).resolve().parents[1]
    # the map's azimuth does not flip between ups just off -y: its +z goes nearly the same way
    near = [envmap_to_world(np.array([dx, -1.0, dz]) / np.linalg.norm([dx, -1.0, dz]))[:3, 2]
            for dx, dz in ((0.0, 0.0), (1e-3, 0.0), (0.0, 1e-3), (-1e-3, 1e-3))]
    assert min(float(np.dot(near[0], z)) for z in near) > 0.999

    _, c2w, _ = camera_rig(load_scene_spec(root / "scenes" / "knot.toml"), 16, 32, np.zeros(3), 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        up, how = world_up("auto", c2w)
    np.testing.assert_allclose(up, [0.0, 1.0, 0.0])
    assert how.startswith("+y")
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # the world turned about +x
    up, how = world_up("auto", flip @ c2w)
    np.testing.assert_allclose(up, [0.0, -1.0, 0.0])
    tilt = np.eye(4)
    a = np.radians(30.0)
    tilt[1:3, 1:3] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    up, how = world_up("auto", tilt @ c2w)  # 30 deg off every axis: the cameras' own up
    np.testing.assert_allclose(up, tilt[:3, :3] @ [0.0, 1.0, 0.0], atol=0.05)
    assert "mean up" in how
    np.testing.assert_allclose(world_up("-z", c2w)[0], [0.0, 0.0, -1.0])
    # every camera rolled a different way: no common up
    rolls = []
    for i, m in enumerate(c2w):
        r = np.radians(360.0 * i / len(c2w))
        roll = np.eye(4)
        roll[:2, :2] = [[np.cos(r), -np.sin(r)], [np.sin(r), np.cos(r)]]
        rolls.append(m @ roll)
    with pytest.warns(UserWarning, match="share no up"):
        up, _ = world_up("auto", np.stack(rolls))
    np.testing.assert_allclose(up, [0.0, 1.0, 0.0])
    with pytest.raises(InvRenderError, match="--up sideways: use auto or one of"):
        world_up("sideways", c2w)
