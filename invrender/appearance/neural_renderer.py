"""IDR's neural renderer M(x, n, v, z): colour from position, normal, view direction and the
geometry feature. The baseline appearance that lets geometry be fitted before physical
materials exist. Output is sRGB-encoded colour in [0, 1] (sigmoid), like IDR's LDR targets."""

from __future__ import annotations

from dataclasses import dataclass

from ..nn import concat_rows, positional_rows, relu_mlp, row, rows_to_tensor
from ..variant import jit


@dataclass
class NeuralRendererConfig:
    """The ``[renderer]`` table of a run config."""

    hidden: int = 64
    """Width of the hidden layers (IDR: 512)."""
    layers: int = 2
    """Hidden layers (IDR: 4)."""
    view_frequencies: int = 4
    """Positional-encoding frequencies of the view direction (IDR: 4)."""
    position_frequencies: int = 6
    """Positional-encoding frequencies of the position (IDR: 0, raw x only). Spatially
    varying albedo is much easier to represent with them."""
    reflection_frequencies: int = 4
    """Positional-encoding frequencies of the view direction reflected about the normal,
    plus a row n . v (0: off, as IDR). A highlight sits at a fixed reflected direction, so
    the network interpolates it between training views instead of learning the reflection
    from (n, v) itself (the reparameterisation of Ref-NeRF, Verbin et al. 2022). Runs
    written before this field existed load with 0."""
    seed: int = 1
    """Seed of the weight initialisation."""


class NeuralRenderer:
    """MLP over ``[PE(x), PE(v), n, PE(r), n.v, z]`` -> sRGB colour (sigmoid), ReLU hidden
    layers; ``r`` is the view direction reflected about the normal (when enabled)."""

    def __init__(self, cfg: NeuralRendererConfig, feature_dim: int):
        self.cfg = cfg
        self.feature_dim = feature_dim
        in_dim = 3 * (1 + 2 * cfg.position_frequencies) + 3 * (1 + 2 * cfg.view_frequencies) + 3 + feature_dim
        if cfg.reflection_frequencies > 0:
            in_dim += 3 * (1 + 2 * cfg.reflection_frequencies) + 1
        dims = [in_dim] + [cfg.hidden] * cfg.layers + [3]
        self.mlp = relu_mlp(dims, "renderer", cfg.seed)

    def params(self) -> dict:
        return self.mlp.params()

    def load_params(self, p: dict) -> None:
        self.mlp.load_params(p)

    def __call__(self, x, normal, view_dir, feature):
        """x, normal, view_dir: Array3f [N]; feature: TensorXf [Z, N] -> sRGB Array3f [N]."""
        import drjit as dr

        ns = jit()
        n = dr.width(x)
        rows = positional_rows(x, self.cfg.position_frequencies) + positional_rows(view_dir, self.cfg.view_frequencies)
        rows += [normal[0], normal[1], normal[2]]
        if self.cfg.reflection_frequencies > 0:
            d_dot_n = dr.dot(view_dir, normal)  # view_dir points from the camera to the surface
            reflected = view_dir - 2.0 * d_dot_n * normal
            rows += positional_rows(reflected, self.cfg.reflection_frequencies) + [-d_dot_n]
        inp = rows_to_tensor(rows, n)
        if self.feature_dim > 0:
            inp = concat_rows(inp, feature, 1.0)
        out, _ = self.mlp(inp, None, n)
        rgb = [1.0 / (1.0 + dr.exp(-row(out, c, n))) for c in range(3)]
        return ns.Array3f(*rgb)
