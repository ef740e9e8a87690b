"""Camera pose error: per-view flow of the model's image, refined as a small camera motion."""

from __future__ import annotations

import numpy as np

from ..buffers import ModelBuffers
from .base import Effect, Extension, Signature, refit_gain


class PoseError(Effect):
    name = "pose_error"
    SHIFT_PX = 0.35
    """Median per-view motion above 0.35 px that the outline and the whole image agree on
    (:meth:`agreed_motion`)."""

    @staticmethod
    def _grid(ctx):
        """(yy, xx, centre row, centre column, half size) of the image grid, made once per
        context: every warp evaluation of the least-squares fits reads it."""
        if "pose_grid" not in ctx.cache:
            n_v, h, w = ctx.buf.coverage.shape
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
            ctx.cache["pose_grid"] = (yy, xx, (h - 1) / 2, (w - 1) / 2, max(h, w) / 2)
        return ctx.cache["pose_grid"]

    @classmethod
    def _coords(cls, ctx, p):
        """``([2, H, W] sample coordinates, [H, W] displacement px)`` of the affine warp *p*
        (``tx, ty`` px, then the 2 x 2 matrix less the identity, in px at the half-size
        radius) about the image centre."""
        yy, xx, cy, cx, sc = cls._grid(ctx)
        a = np.asarray(p[2:]).reshape(2, 2) / sc + np.eye(2)
        X, Y = xx - cx, yy - cy
        sx = a[0, 0] * X + a[0, 1] * Y + cx + p[0]
        sy = a[1, 0] * X + a[1, 1] * Y + cy + p[1]
        return np.stack([sy, sx]), np.hypot(sx - xx, sy - yy)

    def _fit(self, ctx):
        """Per view, an affine warp (about the image centre) of the object layer and its
        coverage, least squares on the view's fit pixels: for small camera rotations the
        image moves by a near-affine map (a homography). The signature's whole-image warp
        (:meth:`agreed_motion`); the extension refines the cameras themselves
        (:meth:`refine_cameras`)."""
        from scipy import ndimage
        from scipy.optimize import least_squares

        if "pose" in ctx.cache:
            return ctx.cache["pose"]
        buf = ctx.buf
        obj_w = np.empty_like(ctx.obj)
        cov_w = np.empty_like(buf.coverage)
        params, shifts = [], []

        def warp(v, p):
            coords, disp = self._coords(ctx, p)
            o = np.stack([ndimage.map_coordinates(ctx.obj[v, ..., c], coords, order=1, mode="nearest") for c in range(3)], -1)
            c = ndimage.map_coordinates(buf.coverage[v], coords, order=1, mode="nearest")
            return o, c, disp

        for v in range(buf.n_views):
            m = ctx.split.fit_pixels(v)

            def resid(p):
                o, c, _ = warp(v, p)
                img = o + (1.0 - c)[..., None] * buf.background[v]
                return (img - buf.photo[v])[m].reshape(-1)

            sol = least_squares(resid, np.zeros(6), diff_step=1e-3, max_nfev=60, x_scale=np.ones(6))
            o, c, disp = warp(v, sol.x)
            obj_w[v], cov_w[v] = o, c
            params.append(sol.x.round(4).tolist())
            shifts.append(float(np.median(disp[buf.coverage[v] > 0])) if (buf.coverage[v] > 0).any() else 0.0)
        ctx.cache["pose"] = (obj_w, cov_w, params, np.array(shifts))
        return ctx.cache["pose"]

    BAND_PX = 3
    """Half-width of the band about the silhouettes the silhouette warp is fitted on."""
    RIDGE = 0.01
    """Weight of the pull of the silhouette warp to the identity, x sqrt(band pixels), per px
    of a warp parameter (the disc of the tests: a 1.5 px shift reads 1.45-1.58 px)."""

    def _outline_fit(self, ctx, v: int, band: np.ndarray, iters: int = 12) -> tuple[np.ndarray, float]:
        """(warp parameters [6], outline offset px) of view *v* (:meth:`silhouette_motion`).

        The offset first: the model's covered area less the mask's, over the mask's
        perimeter (:func:`invrender.metrics.outline_offset_px`); a motion (a shift, a
        rotation) keeps the area, a surface fitted too fat or too thin does not. The model's
        coverage is moved by it along the outline's normals, and then the warp is fitted by
        Gauss-Newton on the *band* pixels: both outlines blurred alike (a smooth objective;
        the alignment is unchanged), with a weak pull to the identity so the directions an
        outline does not fix (a disc's rotation) stay at zero."""
        from scipy import ndimage

        from ...metrics import outline_offset_px

        buf = ctx.buf
        offset = outline_offset_px(buf.coverage[v], buf.mask[v])
        # the outline's outward normal at each pixel, from a wide blur of the coverage;
        # sampling further out along it shrinks the outline by the offset
        gy, gx = np.gradient(ndimage.gaussian_filter(buf.coverage[v].astype(np.float64), 2.0))
        norm = np.hypot(gx, gy)
        nx, ny = (np.where(norm > 1e-4, -g / np.maximum(norm, 1e-12), 0.0) for g in (gx, gy))
        yy, xx, cy, cx, sc = self._grid(ctx)
        moved = ndimage.map_coordinates(buf.coverage[v].astype(np.float64),
                                        np.stack([yy + offset * ny, xx + offset * nx]), order=1, mode="nearest")
        cov = ndimage.gaussian_filter(moved, 1.0)
        cgy, cgx = np.gradient(cov)
        target = ndimage.gaussian_filter(buf.mask[v].astype(np.float64), 1.0)[band]
        X, Y = (xx - cx)[band] / sc, (yy - cy)[band] / sc
        zero, one = np.zeros_like(X), np.ones_like(X)
        # d(sample x, sample y) / d(tx, ty, a00, a01, a10, a11)
        dx = np.stack([one, zero, X, Y, zero, zero], 1)
        dy = np.stack([zero, one, zero, zero, X, Y], 1)
        reg = self.RIDGE ** 2 * band.sum()
        p = np.zeros(6)
        for _ in range(iters):
            coords = self._coords(ctx, p)[0][:, band]
            r = ndimage.map_coordinates(cov, coords, order=1, mode="nearest") - target
            J = (ndimage.map_coordinates(cgx, coords, order=1, mode="nearest")[:, None] * dx
                 + ndimage.map_coordinates(cgy, coords, order=1, mode="nearest")[:, None] * dy)
            step = np.linalg.solve(J.T @ J + reg * np.eye(6), -(J.T @ r + reg * p))
            p = p + np.clip(step, -2.0, 2.0)  # trust region: 2 px a step
            if np.abs(step).max() < 1e-4:
                break
        return p, offset

    def silhouette_motion(self, ctx) -> dict:
        """Per view, the offset of the model's outline from the photo's mask, and the affine
        warp (as :meth:`_fit`'s) that then carries the model's coverage onto the mask, least
        squares on a band of :attr:`BAND_PX` px about both outlines (the view's fit pixels;
        :meth:`_outline_fit`). Returns the warps ``params [V, 6]``, the offsets
        ``offset_px [V]`` (positive: the model's outline lies outside the mask's), and the
        median motion of the object's pixels under the warp, per view (``shift_px``, the
        signature's).

        This is one of the two warps the signature compares (:meth:`agreed_motion`); the
        other, the whole image's, also aligns a shading the model gets wrong, while a
        camera that is off moves the outline with everything else. The offset is taken
        out first: a fit whose surface lies outside (or inside) the
        true one grows (shrinks) its outline all round, which shifts and rotations do not;
        an affine warp would take it up as a scale and, on an object off the image centre,
        a shift (docs/benchmarks.md, round of 2026-12-17, fourth session)."""
        from scipy import ndimage

        if "pose_silhouette" in ctx.cache:
            return ctx.cache["pose_silhouette"]
        buf = ctx.buf
        params, offsets, valid = [], [], []
        for v in range(buf.n_views):
            inside = buf.mask[v] & (buf.coverage[v] >= 1.0)
            outside = ~buf.mask[v] & (buf.coverage[v] <= 0.0)
            band = (~ndimage.binary_erosion(inside, iterations=self.BAND_PX, border_value=1)
                    & ~ndimage.binary_erosion(outside, iterations=self.BAND_PX, border_value=1)
                    & ctx.split.fit_pixels(v))
            ok = band.sum() >= 24 and (buf.coverage[v] > 0).any()
            p, offset = self._outline_fit(ctx, v, band) if ok else (np.zeros(6), 0.0)
            params.append(p)
            offsets.append(offset)
            valid.append(ok)
        params, valid = np.array(params), np.array(valid)

        def median_motion(p, v):
            disp = self._coords(ctx, p)[1][buf.coverage[v] > 0]
            return float(np.median(disp)) if len(disp) else 0.0

        out = {"params": params, "offset_px": np.array(offsets), "valid": valid,
               "shift_px": np.array([median_motion(p, v) if valid[v] else 0.0 for v, p in enumerate(params)])}
        ctx.cache["pose_silhouette"] = out
        return out

    @classmethod
    def _displacement(cls, ctx, p) -> np.ndarray:
        """``[2, H, W]`` (x, y) pixel displacement of the warp *p*."""
        yy, xx = cls._grid(ctx)[:2]
        coords = cls._coords(ctx, p)[0]
        return np.stack([coords[1] - xx, coords[0] - yy])

    def agreed_motion(self, ctx) -> np.ndarray:
        """``[V]`` per view, the median over the object's pixels of the motion the outline's
        warp and the whole image's warp agree on: d_outline . d_image / max(|d_outline|,
        |d_image|), the smaller motion times the cosine between them (0 when they
        disagree). A camera that is off moves the outline and the shading inside it
        alike; a fit's own error moves them apart. Each alone lets that error through: the
        whole image's warp aligns the shading the model gets wrong (clean ``knot``: 0.26
        px), the outline's the outline's own error (clean ``bowl``: 0.37 px); they agree on
        0.07 and 0.20 px there, and on 1.21 px for ``pose_error`` 0.5x (docs/benchmarks.md,
        round of 2026-12-17, fourth session)."""
        sil = self.silhouette_motion(ctx)
        img_params = self._fit(ctx)[2]
        out = np.zeros(ctx.buf.n_views)
        for v in range(ctx.buf.n_views):
            covered = ctx.buf.coverage[v] > 0
            if not sil["valid"][v] or not covered.any():
                continue
            a = self._displacement(ctx, sil["params"][v])[:, covered]
            b = self._displacement(ctx, img_params[v])[:, covered]
            big = np.maximum(np.maximum(np.hypot(*a), np.hypot(*b)), 1e-9)
            out[v] = float(np.median(np.maximum((a * b).sum(0), 0.0) / big))
        return out

    def signature(self, ctx):
        """The median over the views of :meth:`agreed_motion`; over the held-out views only
        when the fit refined the training views' poses (``ModelBuffers.poses_fitted``: those
        are rendered through the poses fitted to them)."""
        sil = self.silhouette_motion(ctx)
        ok = sil["valid"].copy()
        if ctx.buf.poses_fitted and not ctx.buf.independent:
            ok &= np.isin(np.arange(ctx.buf.n_views), ctx.split.held)
        agreed = self.agreed_motion(ctx)
        s = float(np.median(agreed[ok])) if ok.any() else 0.0
        _, _, _, shading = self._fit(ctx)
        return Signature(s, s > self.SHIFT_PX, {
            "median_shift_px": s, "per_view_shift_px": agreed.round(3).tolist(),
            "outline_median_shift_px": float(np.median(sil["shift_px"][ok])) if ok.any() else 0.0,
            "outline_per_view_shift_px": sil["shift_px"].round(3).tolist(),
            "outline_offset_px": float(np.median(sil["offset_px"][ok])) if ok.any() else 0.0,
            "per_view_outline_offset_px": sil["offset_px"].round(3).tolist(),
            "image_warp_median_shift_px": float(np.median(shading)),
            "image_warp_per_view_shift_px": shading.round(3).tolist()})

    RIGID_RIDGE = 0.002
    """Weight of the pull of each camera correction to zero, x sqrt(residuals), per px of
    image motion (a lateral shift and a rotation about the orthogonal axis differ only by
    the parallax across the object's depth; the pull keeps that direction bounded)."""

    @classmethod
    def _rays(cls, ctx):
        """Per view, what the rigid warp reads, made once per context: ``[V, H, W, 3]`` the
        camera-frame unit rays of the pixels, ``[V, H, W]`` the model's depth along them
        (pixels without a hit take the nearest hit's, so an outline can move onto them), and
        ``[V, 6]`` the px of image motion per unit of each correction (:meth:`camera_correction`)."""
        if "pose_rays" not in ctx.cache:
            from ..buffers import _fill_nearest

            buf = ctx.buf
            n_v, h, w = buf.coverage.shape
            yy, xx = cls._grid(ctx)[:2]
            pix = np.stack([xx, yy, np.ones_like(xx)], -1)  # [H, W, 3], the renderer's (col, row, 1)
            depth = _fill_nearest(buf.depth[..., None].astype(np.float64), buf.hit)[..., 0]
            rays, focal, z_ref = [], [], []
            for v in range(n_v):
                d = pix @ np.linalg.inv(buf.K[v]).T
                rays.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
                if not buf.hit[v].any():
                    depth[v] = float(np.linalg.norm(buf.c2w[v, :3, 3]))
                focal.append(float(np.sqrt(abs(np.linalg.det(buf.K[v][:2, :2])))))
                z_hits = (rays[-1] * depth[v][..., None])[buf.hit[v]][:, 2] if buf.hit[v].any() else depth[v].reshape(-1)
                z_ref.append(float(np.median(z_hits)))
            # px of motion per unit of each axis: a turn about x, y and a move along them by
            # the focal length (the move: at the median depth, before the orbit's turn); about
            # and along the optical axis by the half-size radius (a roll or a move closer
            # moves the image by its distance from the centre)
            f, z, r = np.array(focal), np.array(z_ref), max(h, w) / 2
            scale = np.stack([f, f, np.full_like(f, r), f / z, f / z, r / z], 1)
            ctx.cache["pose_rays"] = (np.stack(rays), depth, scale)
        return ctx.cache["pose_rays"]

    @classmethod
    def camera_correction(cls, ctx, v: int, p) -> tuple[np.ndarray, np.ndarray]:
        """``(omega [3], tau_cam [3])`` of the rigid warp's parameters *p*, the convention of
        :class:`invrender.camera.CameraRig`: the corrected camera-to-world rotation is ``R @
        rotvec(omega)``, its centre ``c + R @ tau_cam``.

        *p* (6, each in px of image motion): the camera turned about its x, y and z axes (the
        last at the half-size radius); then its centre moved along x and y while it turns to
        keep looking at the point on its axis at the view's median depth (an orbit, which
        moves the image only by the parallax of depths other than that one; in px of the
        move's motion before the turn), and along z (at the half-size radius). A sideways
        move and a turn image a shallow object almost alike; in these coordinates the photos
        fix the turn, and the orbit only as far as the parallax shows, so the weak pull to no
        correction settles what they leave open."""
        scale = cls._rays(ctx)[2][v]
        q = np.asarray(p, np.float64) / scale
        omega, tau = q[:3].copy(), q[3:]
        z_ref = scale[2] / scale[5]
        omega[0] += tau[1] / z_ref  # the turn that keeps (0, 0, z_ref) on the axis:
        omega[1] -= tau[0] / z_ref  # omega x (0, 0, z_ref) = -tau, sideways
        return omega, tau

    MAX_MOTION_PX = 12.0
    """Bound of each camera correction, px of image motion (:meth:`camera_correction`): a
    pose error is a small motion; the bound keeps a view whose model is wrong in other ways
    from sending its camera away."""
    WARP_ITERS = 1
    """Fixed-point steps of the depth each corrected ray meets the model at (a second one
    changed no reprojection by 0.001 px on the test's sphere)."""

    @classmethod
    def _rigid_warp(cls, ctx, v: int, p, layers, at: np.ndarray | None = None):
        """*layers* (each ``[H, W, ...]`` of view *v*) as the camera corrected by *p* would see
        them (:meth:`camera_correction`), and the image motion px: at every pixel, or
        (``[N, ...]``) at the pixels of the ``[H, W]`` mask *at*. A pixel of the corrected
        camera, along its ray ``d`` at depth ``t``, is the point ``X = rotvec(omega) t d +
        tau_cam`` in the written camera's frame, which images it at ``K X``; ``t`` starts at
        the model's depth at the same pixel and is then the distance to the model's surface
        point seen there (:attr:`WARP_ITERS` times; exact for the identity). The layers are
        sampled there (bilinear)."""
        from scipy import ndimage
        from scipy.spatial.transform import Rotation

        rays, depth, _ = cls._rays(ctx)
        yy, xx = cls._grid(ctx)[:2]
        sel = (slice(None), slice(None)) if at is None else np.nonzero(at)
        Kv = ctx.buf.K[v]
        Kinv = np.linalg.inv(Kv)
        omega, tau = cls.camera_correction(ctx, v, p)
        d = rays[v][sel] @ Rotation.from_rotvec(omega).as_matrix().T  # the corrected rays, written frame
        t = depth[v][sel]

        def project(X):
            u = X @ Kv.T
            z = np.where(np.abs(u[..., 2]) > 1e-9, u[..., 2], 1e-9)
            return u[..., 0] / z, u[..., 1] / z

        col, row = project(t[..., None] * d + tau)
        for _ in range(cls.WARP_ITERS):
            seen = ndimage.map_coordinates(depth[v], np.stack([row, col]), order=1, mode="nearest")
            q = np.stack([col, row, np.ones_like(col)], -1) @ Kinv.T
            Q = q / np.linalg.norm(q, axis=-1, keepdims=True) * seen[..., None]
            t = np.linalg.norm(Q - tau, axis=-1)
            col, row = project(t[..., None] * d + tau)
        coords = np.stack([row, col])
        out = []
        for layer in layers:
            if layer.ndim == 2:
                out.append(ndimage.map_coordinates(layer, coords, order=1, mode="nearest"))
            else:
                out.append(np.stack([ndimage.map_coordinates(layer[..., c], coords, order=1, mode="nearest")
                                     for c in range(layer.shape[-1])], -1))
        return out, np.hypot(col - xx[sel], row - yy[sel])

    def refine_cameras(self, ctx):
        """Camera refinement with the model held fixed, per view: the 6-DoF correction of the
        written camera (a rotation and a move of its centre) under which the model's object
        layer and coverage best match the photo, least squares on the view's fit pixels
        (:meth:`_rigid_warp`, with a weak pull to no correction, within
        :attr:`MAX_MOTION_PX`), the view's per-channel gain of the object profiled out (so
        that its exposure or colour cast is not matched by moving its camera). Unlike the
        affine warp of the signature it has the parallax of a moved camera and none of the
        shears no camera makes. Returns ``(obj [V, H, W, 3], coverage [V, H, W], per view:
        {rotation_deg, translation, omega, tau_world, median_motion_px}, [V] median motion
        px)``; the translation is in the normalised frame (the bounding sphere's radius 1).
        The corrections' warp parameters (``[V, 6]``, :meth:`camera_correction`'s *p*) are
        kept in ``ctx.cache["pose_rigid_warps"]``."""
        from scipy.optimize import least_squares

        if "pose_rigid" in ctx.cache:
            return ctx.cache["pose_rigid"]
        buf = ctx.buf
        obj_w = np.empty_like(ctx.obj)
        cov_w = np.empty_like(buf.coverage)
        per_view, shifts, warps = [], [], []
        for v in range(buf.n_views):
            m = ctx.split.fit_pixels(v)
            ridge = self.RIGID_RIDGE * np.sqrt(3.0 * max(int(m.sum()), 1))

            bg, photo = buf.background[v][m], buf.photo[v][m]

            def resid(p):
                (o, c), _ = self._rigid_warp(ctx, v, p, (ctx.obj[v], buf.coverage[v]), at=m)
                target = photo - (1.0 - c)[..., None] * bg
                # the view's best per-channel gain of the object, profiled out: a brightness
                # the model gets wrong in this view (an exposure, a colour cast) moves no camera
                gain = (o * target).sum(0) / np.maximum((o * o).sum(0), 1e-12)
                return np.concatenate([(o * gain - target).reshape(-1), ridge * np.asarray(p)])

            sol = least_squares(resid, np.zeros(6), diff_step=1e-3, max_nfev=60, x_scale=np.ones(6),
                                bounds=(-self.MAX_MOTION_PX, self.MAX_MOTION_PX))
            (o, c), disp = self._rigid_warp(ctx, v, sol.x, (ctx.obj[v], buf.coverage[v]))
            obj_w[v], cov_w[v] = o, c
            warps.append(sol.x)
            omega, tau_cam = self.camera_correction(ctx, v, sol.x)
            covered = buf.coverage[v] > 0
            shift = float(np.median(disp[covered])) if covered.any() else 0.0
            shifts.append(shift)
            per_view.append({"rotation_deg": round(float(np.degrees(np.linalg.norm(omega))), 4),
                             "translation": round(float(np.linalg.norm(tau_cam)), 5),
                             "omega": omega.round(6).tolist(),
                             "tau_world": (buf.c2w[v, :3, :3] @ tau_cam).round(6).tolist(),
                             "median_motion_px": round(shift, 3)})
        ctx.cache["pose_rigid"] = (obj_w, cov_w, per_view, np.array(shifts))
        ctx.cache["pose_rigid_warps"] = np.array(warps)  # [V, 6] the corrections' parameters
        return ctx.cache["pose_rigid"]

    @staticmethod
    def refined_c2w(buf: ModelBuffers, per_view: list[dict]) -> np.ndarray:
        """``[V, 4, 4]`` the written cameras (normalised frame) with :meth:`refine_cameras`'s
        corrections applied."""
        from ...camera.pinhole import apply_pose_corrections

        return apply_pose_corrections(buf.c2w, [c["omega"] for c in per_view], [c["tau_world"] for c in per_view])

    @classmethod
    def warps_to(cls, ctx, c2w: np.ndarray) -> np.ndarray:
        """``[V, 6]`` the corrections (:meth:`camera_correction`'s *p*) that carry each camera
        of ``ctx.buf`` onto *c2w* (``[V, 4, 4]``, normalised frame): the inverse of
        :meth:`camera_correction`, for cameras refined elsewhere (the ``pose_error`` refit's)."""
        from scipy.spatial.transform import Rotation

        out = np.zeros((ctx.buf.n_views, 6))
        for v in range(ctx.buf.n_views):
            R, c = ctx.buf.c2w[v, :3, :3], ctx.buf.c2w[v, :3, 3]
            omega = Rotation.from_matrix(R.T @ c2w[v, :3, :3]).as_rotvec()
            tau = R.T @ (c2w[v, :3, 3] - c)
            scale = cls._rays(ctx)[2][v]
            z_ref = scale[2] / scale[5]
            omega[0] -= tau[1] / z_ref  # the orbit's turn, taken out again
            omega[1] += tau[0] / z_ref
            out[v] = np.concatenate([omega, tau]) * scale
        return out

    def photo_change(self, ctx, warps: np.ndarray | None = None) -> np.ndarray:
        """``[V, H, W]`` where the pose error changes the photos: |the photo as the written
        camera would have taken it - the photo|, channel mean, within the analysis domain
        (elsewhere the model's image is the photo's own background plate). The photo was
        taken by the camera :meth:`refine_cameras` corrects the written one to, so the
        written camera's view of it is the photo warped by the inverse correction (-p, to
        first order; the depths are the model's). The extension's map: a pose error changes
        a photo where the photo has structure along its motion, the outline and the edges of
        its shading, whatever the model got wrong there. A fit made under the wrong cameras
        takes their error in as texture and bumps of its own, which move with any motion of
        its image: on the own-fit ``knot`` pose error 1x the model's change under the
        correction finds 0.31 of the effect's top 10 % of pixels (IoU), the photo's change
        0.54 (docs/benchmarks.md, round of 2026-12-25). *warps* (``[V, 6]``): other
        corrections than :meth:`refine_cameras`'s (:meth:`remapped`)."""
        if warps is None:
            self.refine_cameras(ctx)
            warps = ctx.cache["pose_rigid_warps"]
        photo = ctx.buf.photo
        out = np.zeros(ctx.buf.coverage.shape, np.float32)
        for v in range(ctx.buf.n_views):
            (seen,), _ = self._rigid_warp(ctx, v, -warps[v], (photo[v],))
            out[v] = np.abs(seen - photo[v]).mean(-1) * ctx.split.domain[v]
        return out

    def extend(self, ctx):
        """Camera refinement (:meth:`refine_cameras`), then a per-channel gain; mapped by
        :meth:`photo_change`."""
        obj_w, cov_w, per_view, shifts = self.refine_cameras(ctx)
        obj_w, g = refit_gain(ctx, obj_w, cov_w)
        pred = ctx.image(obj_w, cov_w)
        rot = np.array([c["rotation_deg"] for c in per_view])
        return Extension(pred, {"cameras": per_view, "median_rotation_deg": round(float(np.median(rot)), 4),
                                "median_translation": round(float(np.median([c["translation"] for c in per_view])), 5),
                                "per_view_shift_px": shifts.round(3).tolist(),
                                "rgb_gain": g.round(4).tolist()}, where=self.photo_change(ctx),
                         where_source="pose_error: |the photo as the written camera would have taken it - the photo| "
                                      "(the photo warped by the inverse of each view's refined camera correction)")

    def remapped(self, ctx, ext: Extension, refit: ModelBuffers, refit_ext: Extension) -> Extension:
        """*ext* (this extension on *ctx*) with its map made from the cameras refined on the
        ``pose_error`` refit's model (*refit*, its buffers, and *refit_ext*, this extension on
        them): the photo's change under the correction from each written camera of
        ``ctx.buf`` to the refit's (:meth:`photo_change`, :meth:`warps_to`). The refit's cameras
        are nearer the true ones (the full-mode `knot` pose error 1x: 0.3 px against the frozen
        refinement's 1.3), and the held-out IoU of the map goes from 0.54 to 0.70
        (docs/benchmarks.md, thirty-fourth session)."""
        import dataclasses

        target = self.refined_c2w(refit, refit_ext.params["cameras"])
        return dataclasses.replace(ext, where=self.photo_change(ctx, warps=self.warps_to(ctx, target)),
                                   where_source="pose_error: |the photo as the written camera would have taken it - "
                                                "the photo| (the photo warped by the inverse of the correction from "
                                                "each written camera to the one refined on the refit model)")
