"""The fitted SDF inside Mitsuba: the ``neural_sdf`` shape (proxy mesh for stock integrators)
and the ``invrender_idr`` integrator (exact sphere tracing, differentiable through mi.render)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def mitsuba_setup(blob_run, blob_capture):
    from invrender import load_dataset
    from invrender.render.integrator import register
    from invrender.variant import set_variant

    mi = set_variant()
    register()
    run, _, _ = blob_run
    vs = load_dataset(blob_capture)
    return mi, run, vs


def _sensor(mi, vs, view, spp=4):
    from invrender.render.scene import perspective_sensor, world_c2w

    h, w = vs.resolution
    return perspective_sensor(mi, vs.K[view], world_c2w(vs, view), w, h, spp=spp)


def test_proxy_mesh_renders_with_stock_path_tracer(mitsuba_setup):
    mi, run, vs = mitsuba_setup
    scene = mi.load_dict({"type": "scene", "sensor": _sensor(mi, vs, 0, spp=16),
                          "integrator": {"type": "path", "max_depth": 3, "hide_emitters": True},
                          "obj": {"type": "neural_sdf", "checkpoint": str(run), "resolution": 96},
                          "env": {"type": "constant"}})
    img = np.array(mi.render(scene))
    alpha = img[..., 3] > 0.5
    from invrender.metrics import iou

    # the proxy sits where the object is in the photo: it overlays the dataset's cameras
    assert iou(alpha, vs.masks[0]) > 0.85
    assert img[alpha][:, :3].mean() > 0.1


def test_idr_integrator_matches_direct_rendering_and_occlusion(mitsuba_setup):
    from invrender.data.image_io import srgb_to_linear
    from invrender.render.shape import find_neural_sdf

    mi, run, vs = mitsuba_setup
    scene = mi.load_dict({"type": "scene", "sensor": _sensor(mi, vs, 0, spp=1),
                          "integrator": {"type": "invrender_idr"},
                          "obj": {"type": "neural_sdf", "checkpoint": str(run), "resolution": 64}})
    img = np.array(mi.render(scene, seed=0))
    _, loaded = find_neural_sdf(scene)
    model = loaded.model
    h, w = vs.resolution
    ref = model.render_camera(vs.K[0], vs.c2w[0], h, w)
    inside = ref["hit"] > 0.999
    # same surface and colour as the trainer's renderer (1 spp: Mitsuba jitters within the pixel)
    from invrender.metrics import iou

    assert iou(img[..., 3] > 0.5, ref["hit"] > 0.5) > 0.85
    diff = np.abs(img[..., :3][inside] - srgb_to_linear(ref["rgb_srgb"])[inside])
    assert np.median(diff) < 0.05

    # a rectangle between the camera and the object hides it where it is nearer
    c2w = vs.c2w[0]
    centre_world = vs.to_world(np.zeros((1, 3)))[0]
    cam_world = vs.to_world(c2w[None, :3, 3])[0]
    p = cam_world + 0.5 * (centre_world - cam_world)
    blocker = {"type": "rectangle", "to_world": mi.ScalarTransform4f().look_at(p.tolist(), cam_world.tolist(), [0, 1, 0])
               @ mi.ScalarTransform4f().scale([0.05, 5.0, 1.0]),
               "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.9, 0.1, 0.1]}}}
    scene2 = mi.load_dict({"type": "scene", "sensor": _sensor(mi, vs, 0, spp=1),
                           "integrator": {"type": "invrender_idr"},
                           "obj": {"type": "neural_sdf", "checkpoint": str(run), "resolution": 64},
                           "blocker": blocker})
    img2 = np.array(mi.render(scene2, seed=0))
    red = (img2[..., 0] > 0.85) & (img2[..., 1] < 0.15)
    assert red.sum() > 10 and (red & inside).sum() > 0  # the bar covers part of the object

    # a camera turned away from the object: no ray hits it, and the image is empty (it raised
    # a ZeroDivisionError in the hash grid)
    from invrender.render.scene import perspective_sensor, world_c2w

    away = world_c2w(vs, 0).copy()
    away[:3, :3] = away[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    scene3 = mi.load_dict({"type": "scene", "sensor": perspective_sensor(mi, vs.K[0], away, w, h, spp=1),
                           "integrator": {"type": "invrender_idr"},
                           "obj": {"type": "neural_sdf", "checkpoint": str(run), "resolution": 64}})
    assert not np.array(mi.render(scene3, seed=0)).any()


def test_adjoint_rendering_matches_finite_differences(mitsuba_setup):
    """Mitsuba's adjoint pass (``render_backward``) through invrender_idr's sample() reaches the
    network weights. (``mi.render(scene, params)`` wants the parameters in ``mi.traverse``;
    the network's are not exposed there yet, so this calls the integrator's adjoint directly.)"""
    import drjit as dr

    from invrender.render.shape import find_neural_sdf

    mi, run, vs = mitsuba_setup
    scene = mi.load_dict({"type": "scene", "sensor": _sensor(mi, vs, 0, spp=1),
                          "integrator": {"type": "invrender_idr"},
                          "obj": {"type": "neural_sdf", "checkpoint": str(run), "resolution": 64}})
    _, loaded = find_neural_sdf(scene)
    mlp = loaded.model.renderer.mlp
    b0 = np.array(mlp.biases[-1])
    ns_t = type(mlp.biases[-1])

    def loss_at(bias) -> float:
        mlp.biases[-1] = ns_t(bias.astype(np.float32))
        return float(np.array(dr.mean(mi.render(scene, seed=3, spp=1).array)).ravel()[0])

    b = ns_t(b0.astype(np.float32))
    dr.enable_grad(b)
    mlp.biases[-1] = b
    img = mi.render(scene, seed=3, spp=1)
    grad_in = mi.TensorXf(dr.full(mi.Float, 1.0 / dr.width(img.array), dr.width(img.array)), img.shape)
    scene.integrator().render_backward(scene, None, grad_in, seed=3, spp=1)
    g = np.array(dr.grad(b)).ravel()
    h = 1e-3
    fd = []
    for c in range(3):
        e = np.zeros_like(b0)
        e.reshape(-1)[c] = h
        fd.append((loss_at(b0 + e) - loss_at(b0 - e)) / (2 * h))
    mlp.biases[-1] = ns_t(b0.astype(np.float32))
    assert np.all(np.abs(g[:3]) > 0)
    assert np.allclose(g[:3], fd, rtol=0.03, atol=1e-6), (g[:3], fd)
