"""Adam with explicit, serialisable state (so ``--resume`` continues bit for bit).

Learning rate and bias corrections enter the kernel as opaque scalars, so changing them
every step does not recompile anything."""

from __future__ import annotations

import numpy as np

from ..variant import jit


class Adam:
    """Adam (Kingma & Ba) over a dict of Dr.Jit arrays (Float or TensorXf)."""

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
        """One update from the gradients accumulated on ``self.params``."""
        import drjit as dr

        ns = jit()
        self.t += 1
        lr = self.lr if lr is None else lr
        b1, b2 = self.betas
        corr = np.sqrt(1 - b2**self.t) / (1 - b1**self.t)
        for k, p in self.params.items():
            g = dr.grad(p)
            step = dr.opaque(ns.Float, lr * self.lr_scale[k] * corr)
            m = dr.fma(self.m[k], b1, g * (1 - b1))
            v = dr.fma(self.v[k], b2, dr.square(g) * (1 - b2))
            new = dr.detach(p) - step * m / (dr.sqrt(v) + self.eps)
            new = type(p)(new)
            dr.enable_grad(new)
            self.params[k], self.m[k], self.v[k] = new, m, v
        dr.eval(self.params, self.m, self.v)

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
                return cls(a.reshape(shape)) if len(shape) > 1 else cls(a.ravel())

            new = conv(state[f"param/{k}"])
            dr.enable_grad(new)
            self.params[k] = new
            self.m[k] = conv(state[f"adam.m/{k}"])
            self.v[k] = conv(state[f"adam.v/{k}"])
