"""The SVBRDF network: surface position (and the geometry feature ``z``) -> BRDF
parameters of :mod:`invrender.appearance.brdf`, bounded to physical ranges by sigmoids."""

from __future__ import annotations

from dataclasses import dataclass

from ..nn import concat_rows, positional_rows, relu_mlp, row, rows_to_tensor
from ..variant import jit
from .brdf import BRDFParams


@dataclass
class SVBRDFConfig:
    """The ``[svbrdf]`` table of a run config."""

    hidden: int = 64
    """Width of the hidden layers."""
    layers: int = 2
    """Hidden layers (ReLU)."""
    position_frequencies: int = 6
    """Positional-encoding frequencies of the surface position."""
    use_feature: bool = True
    """Also feed the SDF network's feature ``z`` (a learnt, spatially detailed code)."""
    roughness_range: tuple[float, float] = (0.05, 1.0)
    """Roughness is ``lo + (hi - lo) sigmoid(.)``."""
    fit_metallic: bool = True
    """Estimate metallic; when off it is 0 everywhere (dielectrics)."""
    specular: float = 0.5
    """Mitsuba principled's ``specular`` (dielectric F0 = 4 % at 0.5), shared by all points."""
    smoothness_weight: float = 0.02
    """Weight of the smoothness prior: L1 between the parameters at x and at x + N(0, smoothness_sigma)."""
    smoothness_sigma: float = 0.01
    """Offset of the smoothness prior (normalised coordinates; the object fits in the unit sphere)."""
    metallic_sparsity_weight: float = 0.01
    """Weight of the mean metallic (pulls towards dielectric unless the photos need metal)."""
    seed: int = 2
    """Seed of the weight initialisation."""


class SVBRDFNetwork:
    """MLP over ``[PE(x), z]`` -> base colour (3), roughness, metallic."""

    OUTPUTS = 5

    def __init__(self, cfg: SVBRDFConfig, feature_dim: int):
        self.cfg = cfg
        self.feature_dim = feature_dim if cfg.use_feature else 0
        in_dim = 3 * (1 + 2 * cfg.position_frequencies) + self.feature_dim
        dims = [in_dim] + [cfg.hidden] * cfg.layers + [self.OUTPUTS]
        self.mlp = relu_mlp(dims, "svbrdf", cfg.seed)

    def params(self) -> dict:
        return self.mlp.params()

    def load_params(self, p: dict) -> None:
        self.mlp.load_params(p)

    def __call__(self, x, feature=None) -> BRDFParams:
        """x: Array3f [N] (normalised coordinates); feature: TensorXf [Z, N] or None."""
        import drjit as dr

        ns = jit()
        n = dr.width(x)
        inp = rows_to_tensor(positional_rows(x, self.cfg.position_frequencies), n)
        if self.feature_dim > 0:
            if feature is None:
                raise ValueError("SVBRDFNetwork: the config uses the geometry feature z, but none was passed")
            inp = concat_rows(inp, feature, 1.0)
        out, _ = self.mlp(inp, None, n)

        def sig(r):
            return 1.0 / (1.0 + dr.exp(-row(out, r, n)))

        lo, hi = self.cfg.roughness_range
        metallic = sig(4) if self.cfg.fit_metallic else dr.zeros(ns.Float, n)
        return BRDFParams(ns.Array3f(sig(0), sig(1), sig(2)), lo + (hi - lo) * sig(3), metallic)
