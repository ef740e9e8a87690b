"""The model's side of the comparison: every view of a fitted run rendered with the
physical model (SVBRDF + SG light + traced shadows) into per-pixel buffers, beside the
photos.

Colour and G-buffer channels are taken at pixel centres; the silhouette coverage comes
from 2 x 2 primary rays per pixel. The object's radiance at partly covered pixels whose
centre misses is taken from the nearest covered pixel, and the model's image is the
coverage-weighted blend of the object over a *background plate* made from the photo itself
(the photo away from the object, filled inwards), since the model does not predict the
background. Everything is linear radiance; arrays are ``[V, H, W, ...]`` over all views.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..variant import jit


@dataclass
class LightProbe:
    """How a sample of the object's pixels would change under each lobe of a fine, fixed
    spherical-Gaussian basis added to the fitted light, geometry and material unchanged
    (the fitted BRDF, the shadows of the fitted SDF): the image is linear in the light, so
    these responses are all a light refit needs. It asks whether a light of finer detail
    than the fitted lobes explains the residual (a room reflected sharply in metal)."""

    pixels: np.ndarray
    """``[n, 3]`` int (view position, row, column) of each sampled pixel (interior pixels
    of the object: all 2 x 2 primary rays hit)."""
    response: np.ndarray
    """``[n, J, 3]`` float32 the linear radiance lobe ``j`` of ``lobes`` at unit (white)
    amplitude adds to each pixel (diffuse + specular, shadowed)."""
    lobes: object
    """The basis, :class:`invrender.light.sg.SGLobes` of unit amplitude (normalised frame)."""
    radius: float | None = None
    """None: the basis is a distant light. Else the lobes lie on a sphere of this radius
    about the origin of the normalised frame (the object's bounding sphere has radius 1),
    a near-field room seen with parallax (:func:`invrender.light.sg.proxy_sphere_lobes`)."""


LIGHT_PROBE_LOBES = 1024
"""Lobes of the probe's basis (:func:`probe_basis`): Fibonacci axes 6.3 degrees apart, each
as wide (sharpness 81); the default fitted light has 128 lobes, 18 degrees apart."""
LIGHT_PROBE_PIXELS = 384
"""Sampled interior pixels per view (32 views: 12 288 rows of the light refit's system); the
run's held-out views, which alone score it on its own capture, get four times as many."""


@dataclass
class ModelBuffers:
    """Photos and the fitted model's renders of every view (numpy, linear)."""

    photo: np.ndarray
    """``[V, H, W, 3]`` the captures (linear radiance)."""
    mask: np.ndarray
    """``[V, H, W]`` bool, the captures' object masks."""
    radiance: np.ndarray
    """``[V, H, W, 3]`` the model's object radiance (shadowed), filled over partly covered pixels."""
    radiance_unshadowed: np.ndarray
    """``[V, H, W, 3]`` the same without environment visibility (every lobe unoccluded)."""
    diffuse: np.ndarray
    """``[V, H, W, 3]`` diffuse part of ``radiance``."""
    specular: np.ndarray
    """``[V, H, W, 3]`` specular part of ``radiance``."""
    coverage: np.ndarray
    """``[V, H, W]`` fraction of 2 x 2 primary rays that hit the SDF."""
    hit: np.ndarray
    """``[V, H, W]`` bool, the pixel centre hits the SDF (G-buffer channels valid)."""
    p_norm: np.ndarray
    """``[V, H, W, 3]`` hit points, normalised coordinates (bounding sphere radius 1)."""
    normal: np.ndarray
    """``[V, H, W, 3]`` unit normals (normalised frame = world frame up to scale)."""
    view_dir: np.ndarray
    """``[V, H, W, 3]`` unit direction from the camera to the point."""
    depth: np.ndarray
    """``[V, H, W]`` distance along the ray, normalised units (0 at misses)."""
    albedo: np.ndarray
    """``[V, H, W, 3]`` fitted base colour."""
    roughness: np.ndarray
    """``[V, H, W]``."""
    metallic: np.ndarray
    """``[V, H, W]``."""
    ambient_occlusion: np.ndarray
    """``[V, H, W]`` cosine-weighted fraction of the hemisphere that sees the environment."""
    background: np.ndarray
    """``[V, H, W, 3]`` the background plate (photo away from the object, filled inwards)."""
    view_ids: list[int]
    """Dataset view index of each of the V views."""
    train: list[int]
    """Positions of the views the run was fitted on."""
    held: list[int]
    """Positions of the views held out of the fit."""
    K: np.ndarray
    """``[V, 3, 3]`` intrinsics."""
    c2w: np.ndarray
    """``[V, 4, 4]`` camera-to-world, normalised coordinates."""
    hdr: bool = True
    """The photos were read from float images (no 8-bit quantisation)."""
    scale_mat: np.ndarray | None = None
    """``[4, 4]`` normalised to dataset world coordinates (``p_world = scale_mat @ p_norm``,
    IDR's ``scale_mat``); None: unknown (the normalised frame is the world's)."""
    K_files: np.ndarray | None = None
    """``[V, 3, 3]`` the capture's intrinsics at its files' resolution, when the run was
    fitted at another (``--downscale``, ``--res``); None: ``K``."""
    timings: dict = field(default_factory=dict)
    """Seconds spent per part."""
    anisotropic_change: np.ndarray | None = None
    """``[F, V, H, W, 3]`` how much the object radiance would change were its specular lobe
    anisotropic (principled's ``anisotropic`` = :data:`PROBE_ANISOTROPIC`), per tangent field:
    the first A brushed around each axis of ``anisotropic_axes``, any further ones (render:
    A more) along the same axes, in order (:mod:`invrender.render.anisotropic`); None: not rendered."""
    anisotropic_axes: np.ndarray | None = None
    """``[A, 3]`` the object's principal axes (largest extent first), normalised frame."""
    light_probe: LightProbe | None = None
    """The sampled pixels' response to a finer light (:class:`LightProbe`); None: not rendered."""
    parallax_probes: list | None = None
    """The same pixels' responses to the basis on spheres about the object, one
    :class:`LightProbe` per radius (a near-field room); None: not rendered."""
    independent: bool = False
    """The run was fitted to other photos than these (another capture of the object, e.g.
    under another effect): the fit saw none of them, so every view is held out of it, and
    the diagnosis scores each extension on all views by two-fold cross-fitting
    (:meth:`invrender.diagnose.where.Split.folds`). False: the run's own capture, whose
    held-out views are the fit's."""

    poses_fitted: bool = False
    """The run refined its training views' poses (``fit --train-cameras``) and these are its
    own photos: those views are rendered through the fitted poses, so only the held-out
    views can show a pose error."""

    @property
    def n_views(self) -> int:
        return int(self.photo.shape[0])

    def composite(self, radiance: np.ndarray | None = None, coverage: np.ndarray | None = None) -> np.ndarray:
        """``[V, H, W, 3]`` the model's image: object radiance blended over the background plate."""
        rad = self.radiance if radiance is None else radiance
        cov = (self.coverage if coverage is None else coverage)[..., None]
        return cov * rad + (1.0 - cov) * self.background


def _fill_nearest(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per view, copy each invalid pixel's value from the nearest valid pixel."""
    from scipy import ndimage

    out = values.copy()
    for v in range(values.shape[0]):
        if valid[v].all() or not valid[v].any():
            continue
        _, (iy, ix) = ndimage.distance_transform_edt(~valid[v], return_indices=True)
        out[v] = values[v][iy, ix]
    return out


def background_plate(photo: np.ndarray, object_px: np.ndarray, margin_px: int = 2) -> np.ndarray:
    """The photo with the object (dilated by *margin_px*) replaced by the nearest background
    pixel: ``[V, H, W, 3]``."""
    from scipy import ndimage

    bg_valid = np.stack([~ndimage.binary_dilation(m, iterations=margin_px) for m in object_px])
    return _fill_nearest(photo, bg_valid)


@dataclass
class FittedRun:
    """A run's model, loaded once for every part of the diagnosis."""

    run: Path
    cfg: object
    """The run's ``RunConfig``."""
    vs: object
    """The captures, resampled as the run was fitted."""
    train: list[int]
    held: list[int]
    model: object
    """Geometry (``Model``)."""
    material: object
    """``MaterialFitConfig`` of the material stage."""
    phys: object
    """``PhysicalRenderer`` (SVBRDF + SG light)."""
    training_poses: str = "written"
    """``refined``: the training views are rendered through the poses the fit refined
    (``fit --train-cameras``, :func:`with_fitted_poses`); ``written``: as the capture has them."""
    own_capture: bool = True
    """*vs* is the capture the run was fitted to (:func:`is_fitted_capture`)."""


def load_fitted_run(run: str | Path, dataset=None) -> FittedRun:
    """Load *run* and the captures *dataset* (default: the run's) once."""
    from ..optim.material import load_material, run_views_and_geometry

    cfg, vs, train, held, model = run_views_and_geometry(Path(run), dataset)
    mc, phys = load_material(run, model)
    posed = with_fitted_poses(Path(run), vs, train, model)
    return FittedRun(Path(run), cfg, posed, list(train), list(held), model, mc, phys,
                     training_poses="refined" if posed is not vs else "written",
                     own_capture=is_fitted_capture(Path(run), vs))


def is_fitted_capture(run: Path, vs) -> bool:
    """Whether the captures *vs* are those *run* was fitted to: the directory its
    ``config.json`` records as ``dataset``, or photos byte for byte the same as that
    directory's under the same names (a copy of it elsewhere)."""
    import json

    fitted_on = json.loads((Path(run) / "config.json").read_text()).get("dataset")
    if fitted_on is None:
        return False
    root, here = Path(fitted_on).resolve(), Path(vs.root).resolve()
    return root == here or _same_files(root, here, vs.image_paths)


def _same_files(root: Path, here: Path, paths) -> bool:
    """Every file of *paths* (under *here*) has a byte-identical twin at the same place under *root*."""
    import filecmp

    if not paths or not root.is_dir():
        return False
    for p in paths:
        try:
            twin = root / Path(p).resolve().relative_to(here)
        except ValueError:
            return False
        if not twin.is_file() or not filecmp.cmp(p, twin, shallow=False):
            return False
    return True


def with_fitted_poses(run: Path, vs, train, model):
    """*vs* with its training views' poses as the fit refined them (``fit --train-cameras``),
    when *vs* is the capture the run was fitted to; else *vs* unchanged. The model was fitted
    through the refined cameras, so rendering those views from the written ones would put the
    fit's own pose corrections into the residual. Held-out views keep their written poses:
    the fit never saw them."""
    import dataclasses

    if not model.rig.refine or not is_fitted_capture(run, vs):
        return vs
    c2w = np.array(vs.c2w, copy=True)
    c2w[list(train)] = model.rig.corrected_c2w()
    return dataclasses.replace(vs, c2w=c2w)


PROBE_ANISOTROPIC = 0.8
"""Principled's ``anisotropic`` weight of the probe lobe behind ``anisotropic_change`` (the
extension scales the change, so only its shape matters: 0.8 makes ``alpha_u / alpha_v`` 3.6)."""


def principal_axes(model, resolution: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(centroid ``[3]``, principal axes ``[3, 3]`` as rows, largest extent first) of the
    fitted SDF's zero level set (marching cubes at *resolution*), normalised frame."""
    from ..errors import InvRenderError
    from ..geometry.mesh import extract_mesh, network_numpy_sdf

    try:
        verts, _ = extract_mesh(network_numpy_sdf(model.sdf), resolution, bound=1.0, lipschitz=2.0)
    except ValueError as e:
        raise InvRenderError(f"cannot find the fitted surface's axes: {e}") from None
    centre = verts.mean(0)
    _, _, vt = np.linalg.svd(verts - centre, full_matrices=False)
    return centre, vt


def render_buffers(fitted: FittedRun, quiet: bool = False, chunk: int = 1 << 14,
                   anisotropy: bool = True, light_probe: bool = True,
                   parallax_radii: tuple = ()) -> ModelBuffers:
    """Render every view of the captures with the run's physical model; with *anisotropy*
    also the change an anisotropic specular lobe would make (``anisotropic_change``), with
    *light_probe* the sampled pixels' response to a finer light (``light_probe``) and, for
    each of *parallax_radii*, to that light on a sphere of the radius (``parallax_probes``)."""
    import drjit as dr
    from tqdm import tqdm

    from ..camera.pinhole import CameraRig
    from ..geometry.trace import sphere_trace
    from ..render.anisotropic import azimuthal_tangent, meridional_tangent, specular_quadrature
    from ..render.idr import render_rays
    from ..render.sg_shading import shade_sg
    from ..render.visibility import lobe_visibility, trace_visibility

    ns = jit()
    cfg, vs, train, held, model = fitted.cfg, fitted.vs, fitted.train, fitted.held, fitted.model
    mc, phys = fitted.material, fitted.phys
    n_v, (h, w) = vs.n_views, vs.resolution
    shape3 = (n_v, h, w, 3)
    bufs = {k: np.zeros(shape3, np.float32) for k in
            ("radiance", "radiance_unshadowed", "diffuse", "specular", "p_norm", "normal", "view_dir", "albedo")}
    bufs.update({k: np.zeros((n_v, h, w), np.float32) for k in
                 ("coverage", "depth", "roughness", "metallic", "ambient_occlusion")})
    hit_all = np.zeros((n_v, h, w), bool)
    centre, axes = principal_axes(model) if anisotropy else (None, None)
    aniso = np.zeros((2 * len(axes), *shape3), np.float32) if anisotropy else None
    t_aniso = 0.0
    light = phys.light.light()
    spec_level = phys.svbrdf.cfg.specular
    cap: dict = {}

    class Recorder:
        """Appearance callback of :func:`render_rays` that keeps what the shading used."""

        def __call__(self, x, normal, view_dir, feature):
            p = phys.svbrdf(x, feature)
            samples = trace_visibility(model.sdf, x, normal, mc.visibility)
            m = mc.visibility.directions
            vis = lobe_visibility(light, normal, samples, mc.visibility)
            sh = shade_sg(light, p, normal, -view_dir, spec_level, visibility=vis if mc.shadows else None,
                          specular_model=phys.specular_model)
            sh0 = shade_sg(light, p, normal, -view_dir, spec_level, visibility=None, specular_model=phys.specular_model)
            # cosine-weighted ambient occlusion from the same samples
            from ..render.visibility import visibility_directions

            dirs = ns.Array3f(visibility_directions(mc.visibility).T.astype(np.float32))
            n_pts = dr.width(x)
            elem = dr.arange(ns.UInt32, n_pts * m)
            cosw = dr.maximum(dr.dot(dr.gather(ns.Array3f, normal, elem // m), dr.gather(ns.Array3f, dirs, elem % m)), 0.0)
            ao = dr.block_sum(cosw * samples, m) / dr.maximum(dr.block_sum(cosw, m), 1e-8)
            cap.update(p=p, sh=sh, sh0=sh0, ao=ao, x=x, normal=normal, view_dir=view_dir,
                       vis=vis if mc.shadows else None)
            return sh.total

    rec = Recorder()
    t1 = time.perf_counter()
    pix_all = np.arange(h * w)
    sub = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)]
    with dr.suspend_grad():
        for v in tqdm(range(n_v), desc="render model", disable=quiet, dynamic_ncols=True):
            rig = CameraRig(vs.K[v][None], vs.c2w[v][None])
            for s in range(0, h * w, chunk):
                pix = pix_all[s:s + chunk]
                col = (pix % w).astype(np.float32)
                row = (pix // w).astype(np.float32)
                view_idx = dr.zeros(ns.UInt32, len(pix))
                o, d = rig.rays(view_idx, ns.Float(col), ns.Float(row))
                cap.clear()
                out = render_rays(model.sdf, rec, o, d, cfg.trace)
                hi = np.array(out.hit_index, np.int64)
                yy, xx = pix[hi] // w, pix[hi] % w
                hit_all[v, yy, xx] = True
                if len(hi):  # a chunk with no surface in it keeps the zeros
                    sh, sh0, p = cap["sh"], cap["sh0"], cap["p"]

                    def put(name, value):
                        arr = np.array(value, np.float32)
                        bufs[name][v, yy, xx] = arr.T if arr.ndim == 2 else arr

                    put("radiance", sh.total)
                    put("radiance_unshadowed", sh0.total)
                    put("diffuse", sh.diffuse)
                    put("specular", sh.specular)
                    put("p_norm", cap["x"])
                    put("normal", cap["normal"])
                    put("view_dir", cap["view_dir"])
                    put("albedo", p.base_color)
                    put("roughness", p.roughness)
                    put("metallic", p.metallic)
                    put("ambient_occlusion", cap["ao"])
                    bufs["depth"][v, yy, xx] = np.array(out.t, np.float32)[hi]
                    if aniso is not None:
                        t2 = time.perf_counter()
                        tangents = [azimuthal_tangent(cap["x"], cap["normal"], a, centre) for a in axes]
                        tangents += [meridional_tangent(cap["x"], cap["normal"], a, centre) for a in axes]
                        iso, changed = specular_quadrature(light, p, cap["normal"], -cap["view_dir"], tangents,
                                                           PROBE_ANISOTROPIC, spec_level, visibility=cap["vis"])
                        for i, c in enumerate(changed):
                            aniso[i, v, yy, xx] = c - iso
                        t_aniso += time.perf_counter() - t2
                cov = np.zeros(len(pix), np.float32)
                for dx, dy in sub:
                    o2, d2 = rig.rays(view_idx, ns.Float(col + dx), ns.Float(row + dy))
                    cov += np.array(sphere_trace(model.sdf, o2, d2, cfg.trace).hit, np.float32) / len(sub)
                bufs["coverage"][v].reshape(-1)[pix] = cov
    t_render = time.perf_counter() - t1
    probe, near = None, []
    if light_probe:
        t3 = time.perf_counter()
        interior = hit_all & (bufs["coverage"] >= 1.0)
        for arr in bufs.values():
            interior &= np.isfinite(arr).reshape(*hit_all.shape, -1).all(-1)
        with dr.suspend_grad():
            probe = render_light_probe(fitted, interior, quiet=quiet)
            near = [render_light_probe(fitted, interior, quiet=quiet, radius=float(r)) for r in parallax_radii]
        t_probe = time.perf_counter() - t3
    bad = np.zeros(hit_all.shape, bool)
    for arr in bufs.values():
        bad |= ~np.isfinite(arr).reshape(*hit_all.shape, -1).all(-1)
    if aniso is not None:
        bad |= ~np.isfinite(aniso).all(axis=(0, -1))
    if bad.any():  # a shading failure must not poison the least-squares fits downstream
        import warnings

        warnings.warn(f"{int(bad.sum())} pixels of the model's renders are not finite; treated as misses")
        hit_all &= ~bad
        for arr in bufs.values():
            arr[bad] = 0.0
    covered = bufs["coverage"] > 0
    for name in ("radiance", "radiance_unshadowed", "diffuse", "specular", "albedo", "normal", "p_norm", "view_dir"):
        bufs[name] = _fill_nearest(bufs[name], hit_all)
    for name in ("roughness", "metallic", "ambient_occlusion", "depth"):
        bufs[name] = _fill_nearest(bufs[name][..., None], hit_all)[..., 0]
    if aniso is not None:
        aniso[:, bad] = 0.0
        aniso = np.stack([_fill_nearest(a, hit_all) for a in aniso])
    return ModelBuffers(**_photo_fields(vs, covered), hit=hit_all, view_ids=list(vs.view_ids),
                        train=list(train), held=list(held), K=vs.K.copy(), c2w=vs.c2w.copy(),
                        scale_mat=np.array(vs.scale_mat, np.float64), K_files=vs.K_files,
                        independent=not fitted.own_capture,
                        timings={"render": t_render, "anisotropic_quadrature": t_aniso,
                                 **({"light_probe": t_probe} if probe is not None else {})},
                        anisotropic_change=aniso, anisotropic_axes=axes, light_probe=probe,
                        parallax_probes=near if probe is not None and parallax_radii else None, **bufs)


def probe_basis(n_lobes: int = LIGHT_PROBE_LOBES):
    """The :class:`LightProbe`'s basis: *n_lobes* SG lobes of unit (white) amplitude on a
    Fibonacci sphere, each as wide as the spacing between axes (their sum is constant to
    within a percent, and detail down to the spacing is representable)."""
    from ..light.sg import initial_lobes

    basis = initial_lobes(n_lobes, radiance=1.0, overlap=1.0)
    basis.amplitude[:] = 1.0
    return basis


def render_light_probe(fitted: FittedRun, interior: np.ndarray, n_lobes: int = LIGHT_PROBE_LOBES,
                       per_view: int = LIGHT_PROBE_PIXELS, quiet: bool = True, basis=None,
                       radius: float | None = None) -> LightProbe:
    """:class:`LightProbe` of *fitted*: up to *per_view* pixels of each view drawn (seeded by
    the view's position) from *interior* ``[V, H, W]``, each traced through its centre and
    shaded under every lobe of an *n_lobes* basis, with the fitted BRDF and the per-lobe
    visibility of the fitted SDF, as the model's own render shades it. On the run's own
    capture its held-out views get 4 x *per_view* pixels (they alone score the refit).
    *basis*: other lobes (:class:`~invrender.light.sg.SGLobes`, their amplitudes ignored).
    *radius*: the basis on a sphere of that radius (normalised frame) instead of at
    infinity, a near-field room (:attr:`LightProbe.radius`)."""
    import drjit as dr
    from tqdm import tqdm

    from ..camera.pinhole import CameraRig
    from ..light.sg import SGLight, SGLobes, proxy_sphere_lobes
    from ..render.idr import render_rays
    from ..render.sg_shading import shade_sg_lobes
    from ..render.visibility import lobe_visibility, trace_visibility

    ns = jit()
    cfg, vs, model, mc, phys = fitted.cfg, fitted.vs, fitted.model, fitted.material, fitted.phys
    h, w = vs.resolution
    if basis is None:
        basis = probe_basis(n_lobes)
    else:
        basis = SGLobes(basis.axis, basis.sharpness, np.ones_like(basis.amplitude))
    n_lobes = len(basis.sharpness)
    light = SGLight.from_lobes(basis)
    spec_level = phys.svbrdf.cfg.specular
    pixels, responses = [], []
    held = set(fitted.held)
    cap: dict = {}

    def shade(x, normal, view_dir, feature):
        p = phys.svbrdf(x, feature)
        samples = trace_visibility(model.sdf, x, normal, mc.visibility)
        at = None if radius is None else proxy_sphere_lobes(light, x, radius)
        vis = lobe_visibility(light, normal, samples, mc.visibility, lobes_at=at) if mc.shadows else None
        per_lobe = shade_sg_lobes(light, p, normal, -view_dir, spec_level, visibility=vis,
                                  specular_model=phys.specular_model, lobes_at=at)
        total = per_lobe.diffuse + per_lobe.specular
        cap["response"] = np.array(total, np.float32).T.reshape(-1, n_lobes, 3)
        return dr.zeros(ns.Array3f, dr.width(x))

    for v in tqdm(range(vs.n_views), desc="light probe", disable=quiet, dynamic_ncols=True):
        flat = np.flatnonzero(interior[v].reshape(-1))
        if not len(flat):
            continue
        rng = np.random.default_rng(v)
        n_pix = per_view * (4 if fitted.own_capture and v in held else 1)
        pix = np.sort(rng.choice(flat, size=min(n_pix, len(flat)), replace=False))
        rig = CameraRig(vs.K[v][None], vs.c2w[v][None])
        o, d = rig.rays(dr.zeros(ns.UInt32, len(pix)), ns.Float((pix % w).astype(np.float32)),
                        ns.Float((pix // w).astype(np.float32)))
        out = render_rays(model.sdf, shade, o, d, cfg.trace)
        hi = np.array(out.hit_index, np.int64)
        if not len(hi):
            continue
        pixels.append(np.stack([np.full(len(hi), v), pix[hi] // w, pix[hi] % w], -1))
        responses.append(cap.pop("response"))
    if not pixels:
        return LightProbe(np.zeros((0, 3), np.int64), np.zeros((0, n_lobes, 3), np.float32), basis, radius)
    return LightProbe(np.concatenate(pixels), np.concatenate(responses), basis, radius)


def _photo_fields(vs, covered: np.ndarray) -> dict:
    """The capture side of :class:`ModelBuffers`: photos, masks, whether they are float
    images, and the background plate around the object (mask or model *covered*)."""
    photo = vs.images.astype(np.float32)
    masks = vs.masks.astype(bool)
    return {"photo": photo, "mask": masks, "background": background_plate(photo, masks | covered),
            "hdr": all(Path(q).suffix.lower() in (".exr", ".hdr", ".pfm") for q in vs.image_paths)}


def pixel_filtered(buf: ModelBuffers, sigma: float) -> ModelBuffers:
    """The buffers with the radiance layers integrated over a Gaussian pixel footprint of
    *sigma* pixels (a camera pixel and its optics are not point samples; Mitsuba's default
    film filter is a Gaussian of 0.5 px), within the object:
    ``radiance' = G * (coverage radiance) / G * coverage``.

    The coverage is left as it is: it is already an area sample (2 x 2 rays per pixel), and
    filtering it again blurred the model's silhouette beyond the photos'. That extra blur
    absorbed part of a defocused capture's blur, so the diffusion extension explained it
    better than the lens did; on a clean capture it raised the held-out L1 by 3.6 %
    (docs/benchmarks.md, "Pixel footprint")."""
    import dataclasses

    from scipy import ndimage

    if sigma <= 0:
        return buf
    s3, s2 = (0, sigma, sigma, 0), (0, sigma, sigma)
    den = ndimage.gaussian_filter(buf.coverage, s2, mode="nearest")[..., None]
    inside = (buf.coverage[..., None] > 0) & (den > 1e-4)

    def filtered(layer):
        num = ndimage.gaussian_filter(layer * buf.coverage[..., None], s3, mode="nearest")
        return np.where(inside, num / np.maximum(den, 1e-4), layer).astype(np.float32)

    out = {name: filtered(getattr(buf, name)) for name in ("radiance", "radiance_unshadowed", "diffuse", "specular")}
    if buf.anisotropic_change is not None:
        out["anisotropic_change"] = np.stack([filtered(a) for a in buf.anisotropic_change])
    return dataclasses.replace(buf, **out)


def with_photos(buf: ModelBuffers, vs) -> ModelBuffers:
    """The same model renders against other captures *vs* (a ViewSet with the same cameras,
    e.g. the same object under another effect): photos, masks and background plate swapped."""
    import dataclasses

    from ..errors import InvRenderError

    if vs.n_views != buf.n_views or not np.allclose(vs.c2w, buf.c2w, atol=1e-6) or not np.allclose(vs.K, buf.K, atol=1e-4):
        raise InvRenderError(f"{vs.root}: its cameras differ from the rendered ones; render the model for them")
    return dataclasses.replace(buf, **_photo_fields(vs, buf.coverage > 0))
