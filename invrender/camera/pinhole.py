"""Pinhole cameras of a ViewSet as Dr.Jit data, and differentiable ray generation.

Rays are generated in *normalised* coordinates (object in the unit sphere) from OpenCV
intrinsics (pixel centres at integer coordinates) and camera-to-world matrices. With pose
refinement on (IDR's ``--train_cameras``), each view gets a rotation ``omega`` (axis-angle,
applied in the camera frame: ``R' = R exp([omega]x)``) and a translation ``tau`` of its centre,
both zero-initialised Dr.Jit parameters that receive gradients through the rays.
"""

from __future__ import annotations

import numpy as np

from ..variant import jit


def _rodrigues(w):
    """Rotation matrix (Matrix3f) of axis-angle vectors w (Array3f), stable near 0."""
    import drjit as dr

    ns = jit()
    theta2 = dr.squared_norm(w)
    theta = dr.sqrt(theta2 + 1e-20)
    small = theta2 < 1e-8
    a = dr.select(small, 1.0 - theta2 / 6.0, dr.sin(theta) / theta)
    b = dr.select(small, 0.5 - theta2 / 24.0, (1.0 - dr.cos(theta)) / (theta2 + 1e-20))
    x, y, z = w[0], w[1], w[2]
    K = ns.Matrix3f(0.0, -z, y, z, 0.0, -x, -y, x, 0.0)
    I = ns.Matrix3f(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    return I + a * K + b * (K @ K)


def rig_similarity(R_src: np.ndarray, c_src: np.ndarray, R_dst: np.ndarray, c_dst: np.ndarray,
                   reach: float = 1.0) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (scale s, rotation Q ``[3, 3]``, translation t) that best maps the camera
    rig (R_src ``[n, 3, 3]`` camera-to-world rotations, c_src ``[n, 3]`` centres) onto the rig
    (R_dst, c_dst): least squares over the centres (s Q c_src + t against c_dst) and the
    orientations (Q R_src against R_dst, weighted by *reach*^2: a turn of the camera by a
    small angle a moves what it sees at distance *reach* by about reach a). Umeyama's
    solution (1991) with the orientations' cross-covariance added to the centres', so that a
    rig whose centres are (nearly) collinear still fixes the rotation."""
    ms, md = c_src.mean(0), c_dst.mean(0)
    a, b = c_src - ms, c_dst - md
    cross = b.T @ a / len(a)
    H = cross + reach**2 * np.einsum("nij,nkj->ik", R_dst, R_src) / len(a)
    U, _, Vt = np.linalg.svd(H)
    Q = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    var = float((a**2).sum(1).mean())
    # one camera (or all at one place) fixes no scale
    s = float(np.trace(Q.T @ cross) / var) if var > 1e-12 else 1.0
    return s, Q, md - s * Q @ ms


def rig_reprojection_px(c2w: np.ndarray, true_c2w: np.ndarray, K: np.ndarray, radius: float = 0.5,
                        n_points: int = 512) -> np.ndarray:
    """``[n]`` per camera, the median px between where the cameras *c2w* (``[n, 4, 4]``,
    camera-to-world, OpenCV) and *true_c2w* image the same points: *n_points* on the sphere of
    *radius* about the origin (normalised frame), with the intrinsics *K* (``[n, 3, 3]``).
    The rig *c2w* is first mapped onto the true one by :func:`rig_similarity` (photos fix no
    motion of the whole rig). How far estimated or refined cameras are from the true ones."""
    s, Q, t = rig_similarity(c2w[:, :3, :3], c2w[:, :3, 3], true_c2w[:, :3, :3], true_c2w[:, :3, 3])
    pts = np.random.default_rng(0).normal(size=(n_points, 3))
    pts *= radius / np.linalg.norm(pts, axis=1, keepdims=True)
    out = []
    for k in range(len(c2w)):
        uv = []
        for R, c in ((Q @ c2w[k, :3, :3], s * Q @ c2w[k, :3, 3] + t), (true_c2w[k, :3, :3], true_c2w[k, :3, 3])):
            x = (pts - c) @ R @ K[k].T
            uv.append(x[:, :2] / x[:, 2:3])
        out.append(np.median(np.linalg.norm(uv[0] - uv[1], axis=1)))
    return np.array(out)


def apply_pose_corrections(c2w: np.ndarray, omega: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``[n, 4, 4]`` camera-to-world *c2w* with per-view corrections applied, the convention
    of :class:`CameraRig`: rotation ``R @ rotvec(omega)``, centre ``c + tau`` (*omega*,
    *tau* ``[n, 3]``; *tau* in the frame of *c2w*'s centres)."""
    from scipy.spatial.transform import Rotation

    out = np.array(c2w, np.float64, copy=True)
    out[:, :3, :3] = out[:, :3, :3] @ Rotation.from_rotvec(np.asarray(omega, np.float64)).as_matrix()
    out[:, :3, 3] += np.asarray(tau, np.float64)
    return out


def remove_rig_motion(R: np.ndarray, centre: np.ndarray, omega: np.ndarray, tau: np.ndarray,
                      reach: float = 1.0) -> tuple[np.ndarray, np.ndarray, dict]:
    """Fix the gauge of pose refinement. Photos cannot tell a rig that moved as a whole
    (rotated, shifted or scaled together with the object) from one that stayed: left free,
    the corrections drift together (on the real head, every camera 0.095 units back: the
    object 2.5 % larger against the written cameras, whose poses the held-out views keep).
    The similarity that best maps the refined rig back onto the written one
    (:func:`rig_similarity`) is applied to the refined rig, so the corrections keep no
    common motion and the written cameras fix the frame and its scale.

    R ``[n, 3, 3]`` and centre ``[n, 3]``: the written poses; omega, tau ``[n, 3]``: the
    corrections (``R' = R exp([omega]x)``, ``c' = c + tau``). Returns the new (omega, tau)
    and the removed motion (``scale``, ``rotation_deg``, ``translation``)."""
    from scipy.spatial.transform import Rotation

    R_ref = R @ Rotation.from_rotvec(omega).as_matrix()
    c_ref = centre + tau
    s, Q, t = rig_similarity(R_ref, c_ref, R, centre, reach)
    c_new = s * c_ref @ Q.T + t
    R_new = Q @ R_ref
    omega_new = Rotation.from_matrix(np.transpose(R, (0, 2, 1)) @ R_new).as_rotvec()
    removed = {"scale": s, "rotation_deg": float(np.degrees(Rotation.from_matrix(Q).magnitude())),
               "translation": float(np.linalg.norm(t))}
    return omega_new, c_new - centre, removed


class CameraRig:
    """Intrinsics and poses of n views, with optional per-view pose corrections."""

    def __init__(self, K: np.ndarray, c2w: np.ndarray, refine: bool = False):
        ns = jit()
        self.n_views = len(K)
        Kinv = np.linalg.inv(K).astype(np.float32)  # [n, 3, 3]
        self.Kinv = ns.Float(Kinv.reshape(-1))
        self.R = ns.Float(c2w[:, :3, :3].astype(np.float32).reshape(-1))
        self.center = ns.Float(c2w[:, :3, 3].astype(np.float32).reshape(-1))
        # the written poses on the host, as the Dr.Jit arrays hold them (float32)
        self._R_host = c2w[:, :3, :3].astype(np.float32).astype(np.float64)
        self._centre_host = c2w[:, :3, 3].astype(np.float32).astype(np.float64)
        self.refine = refine
        self.omega = ns.Float(np.zeros(3 * self.n_views, np.float32))
        self.tau = ns.Float(np.zeros(3 * self.n_views, np.float32))

    def params(self) -> dict:
        return {"camera.omega": self.omega, "camera.tau": self.tau} if self.refine else {}

    def load_params(self, p: dict) -> None:
        if self.refine:
            self.omega, self.tau = p["camera.omega"], p["camera.tau"]

    def _mat(self, flat, view, n):
        import drjit as dr

        ns = jit()
        e = [dr.gather(ns.Float, flat, view * 9 + k) for k in range(9)]
        return ns.Matrix3f(*e)

    def _vec(self, flat, view):
        import drjit as dr

        ns = jit()
        return ns.Array3f(*[dr.gather(ns.Float, flat, view * 3 + k) for k in range(3)])

    def rays(self, view, col, row):
        """Rays through pixel coordinates (col, row) (Float, OpenCV convention) of *view*
        (UInt32 per lane) -> (origin Array3f, unit direction Array3f), normalised coordinates."""
        import drjit as dr

        ns = jit()
        n = dr.width(col)
        Kinv = self._mat(self.Kinv, view, n)
        R = self._mat(self.R, view, n)
        c = self._vec(self.center, view)
        d_cam = Kinv @ ns.Array3f(col, row, 1.0)
        if self.refine:
            R = R @ _rodrigues(self._vec(self.omega, view))
            c = c + self._vec(self.tau, view)
        d = dr.normalize(R @ d_cam)
        return c, d

    def fix_gauge(self, omega: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
        """:func:`remove_rig_motion` for this rig's written poses; *omega*, *tau* ``[n, 3]``."""
        R, c = self._R_host, self._centre_host
        return remove_rig_motion(R, c, np.asarray(omega, np.float64).reshape(-1, 3),
                                 np.asarray(tau, np.float64).reshape(-1, 3), float(np.linalg.norm(c, axis=1).mean()))

    def corrected_c2w(self) -> np.ndarray:
        """Camera-to-world matrices with the fitted corrections applied, ``[n, 4, 4]``."""
        written = np.tile(np.eye(4), (self.n_views, 1, 1))
        written[:, :3, :3], written[:, :3, 3] = self._R_host, self._centre_host
        return apply_pose_corrections(written, np.array(self.omega).reshape(-1, 3), np.array(self.tau).reshape(-1, 3))
