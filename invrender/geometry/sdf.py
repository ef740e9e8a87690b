"""SDF networks in Dr.Jit with analytic spatial gradients.

Dr.Jit has no higher-order AD, yet the eikonal loss and the shading normal need ``grad f``
*as a differentiable function of the weights*. So the networks here propagate, next to each
activation, its Jacobian with respect to the input point (forward-mode differentiation
written out, "dual numbers"): a layer maps ``(value [C, N], tangent [C, 3, N])`` to the same
for its outputs. Everything is ordinary Dr.Jit arithmetic, so reverse-mode AD through it gives
exact gradients of ``f``, ``grad f`` and the feature ``z`` with respect to every parameter.

Layout: a batch of N points is processed as tensors with the point index last
(``value[c, n]``, ``tangent[c, axis, n]``), so each linear layer is one tensor matmul
``W @ value`` (and one ``W @ tangent`` reshaped to ``[C, 3N]``), which Dr.Jit runs as a
dedicated kernel: compile time does not grow with the layer width.

Encodings (one config switch, :class:`SDFConfig`):

* ``frequency``: IDR's positional encoding ``[x, sin(2^k x), cos(2^k x)]``, k < n_frequencies;
* ``hashgrid``: a multi-resolution hash grid (instant-ngp), trilinear, written here in Dr.Jit
  (gathers) so that its spatial derivative is available analytically too.

Geometric initialisation (IDR, Atzmon & Lipman's SAL): the network starts as the SDF of a
sphere of radius ``init_radius``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..nn import (TangentMLP, array3f, concat_flat, concat_rows, opaque_scalar, row, rows_to_tensor, slice_flat,
                  tangent_rows_to_tensor, udiv)
from ..variant import jit


@dataclass
class SDFConfig:
    """Configuration of the SDF network (the ``[sdf]`` table of a run config)."""

    encoding: str = "hashgrid"
    """``hashgrid`` (fast default) or ``frequency`` (IDR's positional encoding)."""
    n_frequencies: int = 6
    """Frequencies of the positional encoding (IDR: 6)."""
    hash_levels: int = 12
    """Hash-grid levels."""
    hash_features: int = 2
    """Features per level."""
    hash_log2_size: int = 15
    """log2 of the table size per level (levels with fewer cells are stored densely)."""
    hash_base_resolution: int = 16
    """Grid resolution of the coarsest level over the [-1, 1]^3 cube."""
    hash_max_resolution: int = 512
    """Grid resolution of the finest level."""
    hash_init_scale: float = 1e-4
    """Hash features start uniform in [-scale, scale]."""
    hidden: int = 64
    """Width of the hidden layers (IDR: 256)."""
    layers: int = 2
    """Number of hidden layers (IDR: 8)."""
    skip: tuple[int, ...] = ()
    """Hidden layers that also receive the encoded input, concatenated and scaled by 1/sqrt(2) (IDR: (4,))."""
    feature_dim: int = 16
    """Size of the geometry feature z (IDR: 256)."""
    softplus_beta: float = 100.0
    """Softplus sharpness (IDR: 100)."""
    init_radius: float = 0.6
    """Radius of the sphere the network is initialised to (normalised units)."""
    seed: int = 0
    """Seed of the weight initialisation."""
    init_steps: int = 150
    """After the geometric initialisation, Adam steps fitting the network to the sphere's
    exact SDF (a narrow 2 x 64 network starts far from a sphere otherwise); 0 disables."""

    @staticmethod
    def idr() -> "SDFConfig":
        """IDR's reference network: positional encoding, 8 x 256, skip at 4, 256 features."""
        return SDFConfig(encoding="frequency", hidden=256, layers=8, skip=(4,), feature_dim=256, init_steps=30)


@dataclass
class SDFSample:
    """The SDF network's outputs at N points."""

    distance: object
    """Signed distance, Float [N]."""
    gradient: object | None
    """Spatial gradient of the distance, Array3f [N] (None when not requested)."""
    feature: object | None
    """Geometry feature z, TensorXf [feature_dim, N] (None when not requested)."""


# ------------------------------------------------------------------ encodings
class FrequencyEncoding:
    """IDR positional encoding ``[x, sin(2^k x), cos(2^k x)]`` with analytic tangents."""

    def __init__(self, n_frequencies: int):
        self.n_frequencies = n_frequencies
        self.out_dim = 3 + 6 * n_frequencies

    def params(self) -> dict:
        return {}

    def __call__(self, x, n: int, with_tangent: bool):
        import drjit as dr

        ns = jit()
        zero = dr.zeros(ns.Float, n)
        rows, tangents = [x[0], x[1], x[2]], []
        if with_tangent:
            for i in range(3):
                tangents.append(tuple(zero + (1.0 if j == i else 0.0) for j in range(3)))
        for k in range(self.n_frequencies):
            f = 2.0**k
            for fn, dfn in ((dr.sin, dr.cos), (dr.cos, lambda a: -dr.sin(a))):
                for i in range(3):
                    a = f * x[i]
                    rows.append(fn(a))
                    if with_tangent:
                        d = f * dfn(a)
                        tangents.append(tuple(d if j == i else zero for j in range(3)))
        value = rows_to_tensor(rows, n)
        tangent = tangent_rows_to_tensor(tangents, n) if with_tangent else None
        return value, tangent


_PRIMES = (1, 2654435761, 805459861)


class HashGridEncoding:
    """Multi-resolution hash grid (Mueller et al. 2022) over [-1, 1]^3, trilinear, with
    analytic derivatives of the interpolation weights. Table: Float [levels * size * F].

    All levels are evaluated in one vectorised pass over ``levels x N`` lanes; the 8 cell
    corners are unrolled in Python and summed in registers, with the F features of a table
    entry fetched in one packet gather. Building the computation costs about a hundred
    Python-side operations whatever the number of levels (the sphere tracer calls this dozens
    of times per step), and nothing wider than ``levels x N`` is ever stored: the earlier
    ``levels x N x 8`` layout with ``dr.block_sum`` over the corners was 9x slower (primal)
    and 4.6x slower (forward + backward), see docs/benchmarks.md."""

    def __init__(self, cfg: SDFConfig, rng: np.random.Generator):
        ns = jit()
        self.levels, self.F = cfg.hash_levels, cfg.hash_features
        self.size = 1 << cfg.hash_log2_size
        growth = math.exp((math.log(cfg.hash_max_resolution) - math.log(cfg.hash_base_resolution))
                          / max(1, cfg.hash_levels - 1))
        self.resolutions = [int(math.floor(cfg.hash_base_resolution * growth**l)) for l in range(cfg.hash_levels)]
        self.dense = [(r + 1) ** 3 <= self.size for r in self.resolutions]
        self.out_dim = self.levels * self.F
        init = rng.uniform(-cfg.hash_init_scale, cfg.hash_init_scale, self.levels * self.size * self.F)
        self.table = ns.Float(init.astype(np.float32))
        self._res = ns.UInt32(self.resolutions)
        self._dense = ns.Bool(self.dense)

    def params(self) -> dict:
        return {"hash.table": self.table}

    def load_params(self, p: dict) -> None:
        self.table = p["hash.table"]

    def _features(self, idx):
        """The F features of table entries *idx* (UInt32, in entries): a list of F Floats."""
        import drjit as dr

        ns = jit()
        packet = {2: ns.Array2f, 3: ns.Array3f, 4: ns.Array4f}.get(self.F)
        if packet is not None:
            g = dr.gather(packet, self.table, idx)
            return [g[f] for f in range(self.F)]
        if self.F == 1:
            return [dr.gather(ns.Float, self.table, idx)]
        return [dr.gather(ns.Float, self.table, idx * self.F + f) for f in range(self.F)]

    def __call__(self, x, n: int, with_tangent: bool):
        """-> value TensorXf [F * L, N] (rows ordered feature-major), tangent [F * L, 3, N]."""
        import drjit as dr

        ns = jit()
        U, L, F = ns.UInt32, self.levels, self.F
        n_op = opaque_scalar(U, n)
        k = dr.arange(U, L * n)  # level * N + point
        level = udiv(k, n)
        point = k - level * n_op
        res_u = dr.gather(U, self._res, level)
        res = ns.Float(res_u)
        scale = 0.5 * res
        base, frac = [], []
        for i in range(3):
            p = dr.clip((dr.gather(ns.Float, x[i], point) + 1.0) * scale, 0.0, res - 1e-4)
            c = dr.floor(p)
            base.append(U(c))
            frac.append(p - c)
        one_minus = [1.0 - f for f in frac]
        r1 = res_u + 1
        dense = dr.gather(ns.Bool, self._dense, level)
        offset = level * self.size
        value = [None] * F  # F x [L * N], level-major
        tangent = [[None] * 3 for _ in range(F)]  # F x 3 x [L * N]
        for corner in range(8):
            bit = [(corner >> i) & 1 for i in range(3)]
            cx, cy, cz = [base[i] + 1 if bit[i] else base[i] for i in range(3)]
            w_axis = [frac[i] if bit[i] else one_minus[i] for i in range(3)]
            w = w_axis[0] * w_axis[1] * w_axis[2]
            idx = dr.select(dense, cx + cy * r1 + cz * (r1 * r1),
                            ((cx * _PRIMES[0]) ^ (cy * _PRIMES[1]) ^ (cz * _PRIMES[2])) & (self.size - 1)) + offset
            g = self._features(idx)
            if with_tangent:
                sign = [scale if bit[i] else -scale for i in range(3)]
                dw = [sign[0] * w_axis[1] * w_axis[2], sign[1] * w_axis[0] * w_axis[2], sign[2] * w_axis[0] * w_axis[1]]
            for f in range(F):
                value[f] = w * g[f] if corner == 0 else value[f] + w * g[f]
                if with_tangent:
                    for i in range(3):
                        tangent[f][i] = dw[i] * g[f] if corner == 0 else tangent[f][i] + dw[i] * g[f]
        if with_tangent:  # values and tangents share the corner gathers: one kernel for all
            dr.eval(*value, *[t for per_feature in tangent for t in per_feature])
        value_t = ns.TensorXf(concat_flat(value), shape=(F * L, n))
        if not with_tangent:
            return value_t, None
        # per feature, [(i * L + l) * N + p] -> the [L, 3, N] layout of the tangent tensor
        j = dr.arange(U, L * 3 * n)  # target ((l * 3 + i) * N + p)
        lp3 = udiv(j, n)
        pp = j - lp3 * n_op
        ll = lp3 // 3
        ii = lp3 - ll * 3
        src = (ii * L + ll) * n_op + pp
        rows_t = [dr.gather(ns.Float, concat_flat(tangent[f]), src) for f in range(F)]
        return value_t, ns.TensorXf(concat_flat(rows_t), shape=(F * L, 3, n))


# ------------------------------------------------------------------ the SDF network
class SDFNetwork:
    """f(x) and z(x) for points in normalised coordinates (object inside the unit sphere)."""

    def __init__(self, cfg: SDFConfig):
        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        if cfg.encoding == "hashgrid":
            self.encoding = HashGridEncoding(cfg, rng)
        elif cfg.encoding == "frequency":
            self.encoding = FrequencyEncoding(cfg.n_frequencies)
        else:
            from ..errors import InvRenderError

            raise InvRenderError(f"sdf.encoding={cfg.encoding!r}: use 'hashgrid' or 'frequency'")
        # the MLP sees [x, encoding] for the hash grid (x carries the sphere init), and the
        # positional encoding (which starts with x) for IDR
        self.input_dim = (3 + self.encoding.out_dim) if cfg.encoding == "hashgrid" else self.encoding.out_dim
        dims = [self.input_dim] + [cfg.hidden] * cfg.layers + [1 + cfg.feature_dim]
        self.mlp = TangentMLP(dims, tuple(cfg.skip), cfg.softplus_beta, "sdf")
        self._geometric_init(dims, rng)
        if cfg.init_steps > 0:
            self._fit_sphere(cfg.init_steps, rng)

    def _geometric_init(self, dims: list[int], rng: np.random.Generator) -> None:
        ns = jit()
        cfg = self.cfg
        n_layers = len(dims) - 1
        for l in range(n_layers):
            fan_in = dims[l] + (self.input_dim if l in cfg.skip else 0)
            fan_out = dims[l + 1]
            if l == n_layers - 1:
                W = rng.normal(0.0, math.sqrt(2.0 / fan_in), (fan_out, fan_in)) * 0.1
                W[0] = rng.normal(math.sqrt(math.pi) / math.sqrt(fan_in), 1e-4, fan_in)
                b = np.zeros(fan_out)
                b[0] = -cfg.init_radius
            else:
                W = rng.normal(0.0, math.sqrt(2.0) / math.sqrt(fan_out), (fan_out, fan_in))
                b = np.zeros(fan_out)
                if l == 0:
                    W[:, 3:] = 0.0  # encoding beyond x starts switched off
                if l in cfg.skip:
                    W[:, dims[l] + 3:] = 0.0
            self.mlp.weights.append(ns.TensorXf(W.astype(np.float32)))
            self.mlp.biases.append(ns.TensorXf(b.astype(np.float32).reshape(-1, 1)))

    def _fit_sphere(self, steps: int, rng: np.random.Generator, points: int = 4096) -> None:
        """Adam on |f(x) - (|x| - r)| + eikonal, uniform points in [-1, 1]^3 (seeded)."""
        import drjit as dr

        from ..nn import Adam

        ns = jit()
        opt = Adam(self.params(), lr=1e-3 if self.cfg.encoding == "frequency" else 5e-3, eps=1e-12)
        for _ in range(steps):
            self.load_params(opt.params)
            p = rng.uniform(-1.0, 1.0, (3, points)).astype(np.float32)
            x = array3f(p)
            s = self(x, with_gradient=True)
            target = ns.Float(np.linalg.norm(p, axis=0) - self.cfg.init_radius)
            loss = dr.mean(dr.abs(s.distance - target)) + 0.1 * dr.mean(dr.square(dr.norm(s.gradient) - 1.0))
            dr.backward(loss)
            opt.step()
        self.load_params({k: dr.detach(v) for k, v in opt.params.items()})

    # -------------------------------------------------------------- parameters
    def params(self) -> dict:
        """Name -> Dr.Jit array of every trainable parameter."""
        return {**self.encoding.params(), **self.mlp.params()}

    def load_params(self, p: dict) -> None:
        if hasattr(self.encoding, "load_params"):
            self.encoding.load_params(p)
        self.mlp.load_params(p)

    def state_numpy(self) -> dict[str, np.ndarray]:
        return {k: np.array(v, dtype=np.float32) for k, v in self.params().items()}

    def load_numpy(self, state: dict[str, np.ndarray]) -> None:
        ns = jit()
        p = {}
        for k, v in self.params().items():
            arr = np.asarray(state[k], np.float32)
            p[k] = ns.TensorXf(arr) if isinstance(v, ns.TensorXf) else ns.Float(arr.ravel())
        self.load_params(p)

    # -------------------------------------------------------------- evaluation
    def __call__(self, x, with_gradient: bool = True, with_feature: bool = False) -> SDFSample:
        """Evaluate at points ``x`` (Array3f [N], normalised coordinates)."""
        import drjit as dr

        ns = jit()
        n = dr.width(x)
        enc_v, enc_t = self.encoding(x, n, with_gradient)
        if self.cfg.encoding == "hashgrid":
            xv = rows_to_tensor([x[0], x[1], x[2]], n)
            enc_v = concat_rows(xv, enc_v, 1.0)
            if with_gradient:
                zero = dr.zeros(ns.Float, n)
                eye = tangent_rows_to_tensor(
                    [tuple(zero + (1.0 if j == i else 0.0) for j in range(3)) for i in range(3)], n)
                enc_t = concat_rows(eye, enc_t, 1.0)
        out_v, out_t = self.mlp(enc_v, enc_t, n, tangent_rows=1 if with_gradient else None,
                                value_rows=None if with_feature else 1)
        distance = row(out_v, 0, n)
        gradient = None
        if with_gradient:
            g = out_t.array  # [1, 3, N]
            gradient = ns.Array3f(slice_flat(g, 0, n), slice_flat(g, n, n), slice_flat(g, 2 * n, n))
        feature = None
        if with_feature and self.cfg.feature_dim > 0:
            feature = ns.TensorXf(slice_flat(out_v.array, n, self.cfg.feature_dim * n), shape=(self.cfg.feature_dim, n))
        return SDFSample(distance, gradient, feature)

    def distance(self, x):
        """Signed distance only (cheapest path: no tangents, no feature)."""
        return self(x, with_gradient=False).distance


# ------------------------------------------------------------------ analytic SDFs (tests, references)
class SphereSDF:
    """f(x) = |x - c| - r with differentiable centre and radius (a reference for tests)."""

    def __init__(self, center=(0.0, 0.0, 0.0), radius: float = 0.5):
        ns = jit()
        self.center = ns.Array3f(*[float(c) for c in center])
        self.radius = ns.Float(radius)

    def params(self) -> dict:
        return {"center": self.center, "radius": self.radius}

    def __call__(self, x, with_gradient: bool = True, with_feature: bool = False) -> SDFSample:
        import drjit as dr

        d = x - self.center
        length = dr.norm(d)
        return SDFSample(length - self.radius, d / dr.maximum(length, 1e-12) if with_gradient else None, None)

    def distance(self, x):
        return self(x, with_gradient=False).distance


class BoxSDF:
    """Exact SDF of an axis-aligned box with half extents *half* (a reference for tests)."""

    def __init__(self, half=(0.3, 0.4, 0.5)):
        self.half = tuple(float(h) for h in half)

    def params(self) -> dict:
        return {}

    def __call__(self, x, with_gradient: bool = True, with_feature: bool = False) -> SDFSample:
        import drjit as dr

        ns = jit()
        q = ns.Array3f(dr.abs(x[0]) - self.half[0], dr.abs(x[1]) - self.half[1], dr.abs(x[2]) - self.half[2])
        outside = dr.norm(dr.maximum(q, 0.0))
        inside = dr.minimum(dr.maximum(q[0], dr.maximum(q[1], q[2])), 0.0)
        grad = None
        if with_gradient:
            qa = dr.maximum(q, 0.0)
            g_out = qa / dr.maximum(dr.norm(qa), 1e-12)
            is_x = (q[0] >= q[1]) & (q[0] >= q[2])
            is_y = ~is_x & (q[1] >= q[2])
            g_in = ns.Array3f(dr.select(is_x, 1.0, 0.0), dr.select(is_y, 1.0, 0.0), dr.select(~is_x & ~is_y, 1.0, 0.0))
            g = dr.select(outside > 0, g_out, g_in)
            grad = ns.Array3f(dr.sign(x[0]) * g[0], dr.sign(x[1]) * g[1], dr.sign(x[2]) * g[2])
        return SDFSample(outside + inside, grad, None)

    def distance(self, x):
        return self(x, with_gradient=False).distance
