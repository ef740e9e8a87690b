"""Small neural-network building blocks in Dr.Jit tensor mode, shared by geometry and appearance.

Batches are tensors with the point index last (``[C, N]``), so a linear layer is one tensor
matmul whose compiled kernel does not depend on the layer width. :class:`TangentMLP` can
also carry the Jacobian of its input with respect to a 3-D point (``[C, 3, N]``), which is how
the SDF's spatial gradient stays differentiable with respect to the weights (Dr.Jit has no
higher-order AD).
"""

from __future__ import annotations

import math

import numpy as np

from .variant import jit

_OPAQUE: dict = {}


def opaque_scalar(dtype, value):
    """``dr.opaque(dtype, value)``, cached: a scalar that enters kernels as a parameter, not
    a literal (so kernels do not depend on it). Each new opaque value costs a kernel launch
    (a memset), and the tracer asks for the same few sizes dozens of times per step."""
    import drjit as dr

    key = (dtype, value)
    hit = _OPAQUE.get(key)
    if hit is None:
        if len(_OPAQUE) > 4096:
            _OPAQUE.clear()
        hit = _OPAQUE[key] = dr.opaque(dtype, value)
    return hit


def udiv(k, n: int):
    """``k // n`` for UInt32 lanes *k* (below 2^31) and a Python int *n* that enters the
    kernel as an opaque value (so the kernel does not depend on it).

    LLVM has no vector integer division: an opaque divisor makes every lane run a scalar
    ``udiv``, which took 2-5.6 ms on 1.5M lanes against 0.57 ms here. The quotient is
    estimated in float (``k * (1/n)``, relative error below 2^-22) and corrected by one
    step either way, which makes it exact for quotients below 2^22."""
    import drjit as dr

    ns = jit()
    n_op = opaque_scalar(ns.UInt32, n)
    q = ns.UInt32(ns.Float(k) * opaque_scalar(ns.Float, 1.0 / n))
    q = dr.select(q * n_op > k, q - 1, q)
    return dr.select((q + 1) * n_op <= k, q + 1, q)


def concat_flat(arrays):
    """Concatenation of flat Dr.Jit arrays (of one type) whose kernels do not depend on the
    sizes.

    ``dr.concat`` scatters each piece at its offset, and the offset enters the kernel as a
    literal: every new batch size then compiles a new kernel (in a fit: hundreds of
    kernel-cache misses, 20-100 ms each, and the tracer's shrinking wavefront misses on
    every iteration). Here the pieces are evaluated together (one kernel, however many
    pieces), then each lane gathers from its piece with offsets passed as opaque values.
    Differentiable (gathers)."""
    import drjit as dr

    ns = jit()
    arrays = list(arrays)
    if len(arrays) == 1:
        return arrays[0]
    dr.eval(*arrays)
    sizes = [dr.width(a) for a in arrays]
    k = dr.arange(ns.UInt32, sum(sizes))
    out, start = None, 0
    for a, size in zip(arrays, sizes):
        if size == 0:
            continue
        lo = opaque_scalar(ns.UInt32, start)
        inside = (k >= lo) & (k < opaque_scalar(ns.UInt32, start + size))
        piece = dr.gather(type(a), a, k - lo, inside)
        out = piece if out is None else dr.select(inside, piece, out)
        start += size
    return out


def array3f(a):
    """Array3f from a NumPy array [3, N], one buffer per component.

    ``Array3f(a)`` on a [3, N] array keeps one flat buffer and reads component i at
    ``i * N + k``, with N as a literal in every kernel that uses the points (forward and
    backward): for point sets whose size changes each step, one compile per size."""
    ns = jit()
    a = np.asarray(a, np.float32)
    return ns.Array3f(*[ns.Float(np.ascontiguousarray(a[i])) for i in range(3)])


def rows_to_tensor(rows, n: int):
    """List of K Float arrays of size n -> TensorXf [K, n]."""
    ns = jit()

    return ns.TensorXf(concat_flat(rows), shape=(len(rows), n))


def tangent_rows_to_tensor(rows, n: int):
    """List of K triples of Float arrays -> TensorXf [K, 3, n]."""
    ns = jit()
    flat = [c for triple in rows for c in triple]
    return ns.TensorXf(concat_flat(flat), shape=(len(rows), 3, n))


def positional_rows(v, frequencies: int) -> list:
    """NeRF/IDR positional encoding of an Array3f as a list of Float rows:
    ``v, sin(2^k v), cos(2^k v)`` for ``k < frequencies`` (``3 (1 + 2 F)`` rows)."""
    import drjit as dr

    rows = [v[0], v[1], v[2]]
    for k in range(frequencies):
        f = 2.0**k
        rows += [dr.sin(f * v[i]) for i in range(3)] + [dr.cos(f * v[i]) for i in range(3)]
    return rows


def softplus(z, beta: float):
    """Softplus(beta) and its derivative sigmoid(beta z), elementwise on tensors."""
    import drjit as dr

    bz = beta * z
    value = dr.maximum(z, 0.0) + dr.log(1.0 + dr.exp(-dr.abs(bz))) / beta
    slope = 1.0 / (1.0 + dr.exp(-bz))
    return value, slope


def relu(z):
    """ReLU and its derivative (a step), elementwise on tensors."""
    import drjit as dr

    return dr.maximum(z, 0.0), dr.select(z > 0, 1.0, 0.0)


def init_linear(rng: np.random.Generator, fan_out: int, fan_in: int):
    """He-initialised weights [out, in] and zero bias [out, 1] as Dr.Jit tensors."""
    ns = jit()
    W = rng.normal(0.0, math.sqrt(2.0 / fan_in), (fan_out, fan_in)).astype(np.float32)
    return ns.TensorXf(W), ns.TensorXf(np.zeros((fan_out, 1), np.float32))


def slice_flat(flat, start: int, count: int):
    """Contiguous sub-range of a flat Float (a gather with a lane-sized index). The offset
    enters the kernel as an opaque value: batch sizes change every step, and a literal
    offset would recompile the kernel each time."""
    import drjit as dr

    ns = jit()
    idx = dr.arange(ns.UInt32, count)
    if start:
        idx = idx + opaque_scalar(ns.UInt32, start)
    return dr.gather(ns.Float, flat, idx)


def row(t, r: int, n: int):
    return slice_flat(t.array, r * n, n)


class TangentMLP:
    """MLP (softplus hidden layers, linear output) that maps (value, tangent) pairs.

    ``inputs`` are concatenated row-wise: e.g. ``[x (3 rows), encoding (E rows)]``.
    """

    def __init__(self, dims: list[int], skip: tuple[int, ...], beta: float, prefix: str, activation: str = "softplus"):
        self.dims, self.skip, self.beta, self.prefix = dims, skip, beta, prefix
        self.activation = activation
        self.weights: list = []
        self.biases: list = []

    def in_dim(self, layer: int, input_dim: int) -> int:
        return self.dims[layer] + (input_dim if layer in self.skip else 0)

    def params(self) -> dict:
        out = {}
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            out[f"{self.prefix}.l{i}.weight"] = w
            out[f"{self.prefix}.l{i}.bias"] = b
        return out

    def load_params(self, p: dict) -> None:
        self.weights = [p[f"{self.prefix}.l{i}.weight"] for i in range(len(self.weights))]
        self.biases = [p[f"{self.prefix}.l{i}.bias"] for i in range(len(self.biases))]

    def __call__(self, value, tangent, n: int, tangent_rows: int | None = None, value_rows: int | None = None):
        """value [C0, N], tangent [C0, 3, N] or None -> (value [Cout, N], tangent [Cout', 3, N] or None).

        ``tangent_rows`` / ``value_rows`` limit the output tangent / value to their first rows
        (e.g. 1: only f and grad f), which skips the rest of the last layer's work."""
        ns = jit()
        inp_v, inp_t = value, tangent
        h_v, h_t = value, tangent
        last = len(self.weights) - 1
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            if i in self.skip:
                h_v = concat_rows(h_v, inp_v, 1.0 / math.sqrt(2.0))
                if h_t is not None:
                    h_t = concat_rows(h_t, inp_t, 1.0 / math.sqrt(2.0))
            W_t = W
            if i == last and h_t is not None and tangent_rows is not None:
                W_t = first_rows(W, tangent_rows)
            if i == last and value_rows is not None:
                W, b = first_rows(W, value_rows), first_rows(b, value_rows)
            z_v = add_bias(W @ h_v, b, n)
            z_t = None
            if h_t is not None:
                c_in = h_t.shape[0]
                z_t = W_t @ ns.TensorXf(h_t.array, shape=(c_in, 3 * n))
                z_t = ns.TensorXf(z_t.array, shape=(W_t.shape[0], 3, n))
            if i < last:
                a_v, slope = softplus(z_v, self.beta) if self.activation == "softplus" else relu(z_v)
                h_v = a_v
                if z_t is not None:
                    h_t = scale_tangent(z_t, slope, n)
            else:
                h_v, h_t = z_v, z_t
        return h_v, h_t


def add_bias(z, b, n: int):
    """``z + b`` for z TensorXf [C, N] and a bias [C, 1].

    Tensor broadcasting would put N into the kernel as a literal (one compile per batch
    size); here the bias is gathered with N passed as an opaque value."""
    import drjit as dr

    ns = jit()
    rows = z.shape[0]
    k = dr.arange(ns.UInt32, rows * n)
    bias = dr.gather(ns.Float, b.array, udiv(k, n))
    return ns.TensorXf(z.array + bias, shape=z.shape)


def scale_tangent(t, s, n: int):
    """``t * s[:, None, :]`` for a tangent TensorXf [C, 3, N] and s [C, N], with N opaque
    (see :func:`add_bias`)."""
    import drjit as dr

    ns = jit()
    rows = t.shape[0]
    k = dr.arange(ns.UInt32, rows * 3 * n)
    n_op = opaque_scalar(ns.UInt32, n)
    rc = udiv(k, n)  # channel * 3 + axis
    point = k - rc * n_op
    channel = rc // 3
    return ns.TensorXf(t.array * dr.gather(ns.Float, s.array, channel * n_op + point), shape=t.shape)


def relu_mlp(dims: list[int], prefix: str, seed: int) -> TangentMLP:
    """A ReLU :class:`TangentMLP` with layer widths *dims*, He-initialised from *seed*
    (the appearance networks: neural renderer, SVBRDF)."""
    mlp = TangentMLP(dims, (), 0.0, prefix, activation="relu")
    rng = np.random.default_rng(seed)
    for l in range(len(dims) - 1):
        W, b = init_linear(rng, dims[l + 1], dims[l])
        mlp.weights.append(W)
        mlp.biases.append(b)
    return mlp


def first_rows(t, rows: int):
    """The first *rows* rows of a 2-D tensor."""
    ns = jit()
    if rows >= t.shape[0]:
        return t
    return ns.TensorXf(slice_flat(t.array, 0, rows * t.shape[1]), shape=(rows, t.shape[1]))


def concat_rows(a, b, scale: float):
    """Row-wise concatenation of two tensors with equal trailing shape, times *scale*."""
    ns = jit()
    shape = (a.shape[0] + b.shape[0],) + tuple(a.shape[1:])
    return ns.TensorXf(concat_flat([a.array, b.array]) * scale, shape=shape)


# ------------------------------------------------------------------ optimiser
class Adam:
    """Adam (Kingma & Ba) over a dict of Dr.Jit arrays (Float or TensorXf), with explicit,
    serialisable state (so ``--resume`` continues bit for bit). The learning rate and bias
    corrections enter the kernel as opaque scalars: changing them recompiles nothing."""

    def __init__(self, params: dict, lr: float, betas=(0.9, 0.999), eps: float = 1e-15):
        import drjit as dr

        self.params = {}
        self.m, self.v = {}, {}
        self.t = 0
        self.lr = lr
        self.lr_scale = {k: 1.0 for k in params}
        self.betas, self.eps = betas, eps
        for k, p in params.items():
            p = type(p)(p)
            dr.enable_grad(p)
            self.params[k] = p
            self.m[k] = dr.zeros(type(p), p.shape)
            self.v[k] = dr.zeros(type(p), p.shape)

    def step(self, lr: float | None = None) -> None:
        """One update from the gradients accumulated on ``self.params``. Non-finite gradient
        entries count as 0: one NaN (a 0/0 in a rare batch) would otherwise turn the
        parameter and both moments to NaN for the rest of the run."""
        import drjit as dr

        ns = jit()
        self.t += 1
        lr = self.lr if lr is None else lr
        b1, b2 = self.betas
        corr = np.sqrt(1 - b2**self.t) / (1 - b1**self.t)
        for k, p in self.params.items():
            g = dr.grad(p)
            g = dr.select(dr.isfinite(g), g, 0.0)  # a NaN or inf entry would poison the moments for good
            step = dr.opaque(ns.Float, lr * self.lr_scale[k] * corr)
            m = dr.fma(self.m[k], b1, g * (1 - b1))
            v = dr.fma(self.v[k], b2, dr.square(g) * (1 - b2))
            new = dr.detach(p) - step * m / (dr.sqrt(v) + self.eps)
            new = type(p)(new)
            dr.enable_grad(new)
            self.params[k], self.m[k], self.v[k] = new, m, v
        dr.eval(self.params, self.m, self.v)

    def replace(self, key: str, value) -> None:
        """Set parameter *key* to *value* (same type and shape), keeping its moments: a
        projection of the parameter after a step (e.g. a gauge fix)."""
        import drjit as dr

        p = self.params[key]
        new = type(p)(value)
        if dr.width(new) != dr.width(p):
            raise ValueError(f"Adam.replace({key!r}): {dr.width(new)} values for a parameter of {dr.width(p)}")
        dr.enable_grad(new)
        self.params[key] = new

    def state_numpy(self) -> dict[str, np.ndarray]:
        out = {"adam.t": np.array(self.t)}
        for k in self.params:
            out[f"param/{k}"] = np.array(self.params[k], np.float32)
            out[f"adam.m/{k}"] = np.array(self.m[k], np.float32)
            out[f"adam.v/{k}"] = np.array(self.v[k], np.float32)
        return out

    def load_numpy(self, state: dict) -> None:
        import drjit as dr

        self.t = int(state["adam.t"])
        for k, p in list(self.params.items()):
            cls = type(p)
            shape = p.shape

            def conv(a):
                a = np.asarray(a, np.float32)
                if a.size != int(np.prod(shape)):  # another model's (or view count's) state
                    from .errors import InvRenderError

                    raise InvRenderError(f"checkpoint parameter {k!r} has {a.size} values, the model's "
                                         f"{int(np.prod(shape))}: the checkpoint is of another model or "
                                         f"another set of views")
                return cls(a.reshape(shape)) if len(shape) > 1 else cls(a.ravel())

            new = conv(state[f"param/{k}"])
            dr.enable_grad(new)
            self.params[k] = new
            self.m[k] = conv(state[f"adam.m/{k}"])
            self.v[k] = conv(state[f"adam.v/{k}"])
