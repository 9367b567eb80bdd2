"""Prior values, with defaults derived from the hinge spacing s (documented in the README).

- weights: w_m ~ N(weight_mean, weight_var)
- inverse squared lengthscales: gamma_{m,d} ~ Gamma(alpha, beta) (beta a rate), with gamma = 1/(2 l^2).
  The default places the prior's mode at l = 0.7 s (LENGTHSCALE_PER_SPACING): mode = (alpha - 1) / beta
  = 1/(2 l^2). Neighbouring kernels then cross at exp(-1/(2 * 0.49)) = 0.36 of their peak: enough
  overlap for a smooth map, short enough for thin walls (on Intel, 0.7 s beat 1.0 s: AUC 0.985 vs
  0.979, MNLL 0.143 vs 0.181; benchmarks/results/defaults_selection.md).
- positions: x_m ~ N(initial position, position_var), default variance s^2.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from abhm_cli.config import LENGTHSCALE_PER_SPACING, PriorSettings

__all__ = ["LENGTHSCALE_PER_SPACING", "Priors", "derive_priors"]


@dataclass(frozen=True)
class Priors:
    weight_mean: float
    weight_var: float
    gamma_shape: float
    gamma_rate: float
    position_var: float
    lengthscale: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def derive_priors(settings: PriorSettings, spacing: float) -> Priors:
    lengthscale = settings.lengthscale if settings.lengthscale is not None else LENGTHSCALE_PER_SPACING * spacing
    gamma_mode = 1.0 / (2.0 * lengthscale**2)
    alpha = settings.gamma_shape
    # alpha <= 1 has its mode at 0; fall back to matching the mean instead.
    rate = (alpha - 1.0) / gamma_mode if alpha > 1.0 else alpha / gamma_mode
    position_var = settings.position_var if settings.position_var is not None else spacing**2
    return Priors(
        weight_mean=settings.weight_mean,
        weight_var=settings.weight_var,
        gamma_shape=alpha,
        gamma_rate=rate,
        position_var=position_var,
        lengthscale=lengthscale,
    )
