"""Propagating the UVAE-SSM's uncertainty over the horizon: sigma points, and Monte Carlo as the reference.

The predictive distribution of ``y[k+j]`` mixes two sources (law of total variance, as in
``UVAESSM.predict``): the encoder posterior ``x_k ~ N(mu_x, diag(std_x^2))`` pushed through the
transition, and the decoder's aleatoric ``sigma_y``:

    mean_j = E[mu_y(x_j)],    var_j = Var[mu_y(x_j)] + E[sigma_y(x_j)^2] + j q,

where ``j q`` is the learned process noise accumulated over j steps. The std is then multiplied by the
checkpoint's per-step split-conformal scale ``c_j`` (fitted on the validation animals), so that the
lower bound ``mean - z sigma`` is violated at its nominal rate at every horizon step.

The paper estimates both with T = 50 Monte Carlo draws.  The controller uses the unscented transform
instead: ``2L + 1`` deterministic sigma points (13 for L = 6) give the same two moments without
sampling noise and with exact derivatives in the planned rates, which Monte Carlo cannot give cheaply.
``monte_carlo_moments`` is kept as the reference the tests validate against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.control.network import NumpyUVAESSM

# Unscented-transform spread: points at mu +- sqrt(L + kappa) std_i; centre weight kappa / (L + kappa).
SIGMA_POINT_KAPPA = 1.0


def sigma_points(
    mu_x: np.ndarray, std_x: np.ndarray, kappa: float = SIGMA_POINT_KAPPA
) -> tuple[np.ndarray, np.ndarray]:
    """``(points (2L+1, L), weights (2L+1,))``; row 0 is the posterior mean itself."""
    n = mu_x.shape[0]
    spread = np.sqrt(n + kappa) * std_x
    offsets = np.vstack((np.zeros(n), np.diag(spread), -np.diag(spread)))
    weights = np.full(2 * n + 1, 1.0 / (2.0 * (n + kappa)))
    weights[0] = kappa / (n + kappa)
    return mu_x[None, :] + offsets, weights


@dataclass
class PredictiveMoments:
    """Mean and std of ``y[k+1..k+Nh]`` (mmHg) and, when asked for, their derivatives in the rates."""

    mean_mmhg: np.ndarray  # (Nh,)
    sigma_mmhg: np.ndarray  # (Nh,)
    centre_mmhg: np.ndarray  # (Nh,) decoder mean along the posterior-mean trajectory (sigma point 0)
    dmean_du: np.ndarray | None  # (Nh, Nh): d mean[k] / d u[j]
    dsigma_du: np.ndarray | None
    dcentre_du: np.ndarray | None


def _noise_and_scale(model: NumpyUVAESSM, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Process-noise variance and calibration scale for steps 1..horizon (the last value beyond the table)."""
    index = np.minimum(np.arange(horizon), model.sigma_scale.shape[0] - 1)
    extra = np.maximum(np.arange(horizon) - index, 0) * (model.process_var_mmhg2[0] if horizon else 0.0)
    return model.process_var_mmhg2[index] + extra, model.sigma_scale[index]


def unscented_moments(
    model: NumpyUVAESSM,
    mu_x: np.ndarray,
    std_x: np.ndarray,
    u_ml_min: np.ndarray,
    *,
    with_jacobian: bool,
    kappa: float = SIGMA_POINT_KAPPA,
    disturbance_ml_min: float = 0.0,
) -> PredictiveMoments:
    """Sigma-point estimate of the predictive mean and std, with exact derivatives if requested."""
    points, weights = sigma_points(mu_x, std_x, kappa)
    roll = model.rollout(points, u_ml_min, with_jacobian=with_jacobian, disturbance_ml_min=disturbance_ml_min)
    process_var, scale = _noise_and_scale(model, roll.mu_mmhg.shape[1])
    mean = weights @ roll.mu_mmhg
    deviation = roll.mu_mmhg - mean[None, :]
    var = weights @ (deviation**2) + weights @ (roll.sigma_mmhg**2) + process_var
    raw_sigma = np.sqrt(np.maximum(var, 1e-12))
    sigma = scale * raw_sigma
    if not with_jacobian:
        return PredictiveMoments(mean, sigma, roll.mu_mmhg[0].copy(), None, None, None)
    assert roll.dmu_du is not None and roll.dsigma_du is not None
    dmean = np.einsum("p,pkj->kj", weights, roll.dmu_du)
    # d var = sum_p w_p 2 (mu_p - mean) d mu_p + sum_p w_p 2 sigma_p d sigma_p (the d mean term sums to 0)
    dvar = 2.0 * np.einsum("p,pk,pkj->kj", weights, deviation, roll.dmu_du)
    dvar += 2.0 * np.einsum("p,pk,pkj->kj", weights, roll.sigma_mmhg, roll.dsigma_du)
    dsigma = scale[:, None] * dvar / (2.0 * raw_sigma[:, None])
    return PredictiveMoments(mean, sigma, roll.mu_mmhg[0].copy(), dmean, dsigma, roll.dmu_du[0].copy())


def monte_carlo_moments(
    model: NumpyUVAESSM,
    mu_x: np.ndarray,
    std_x: np.ndarray,
    u_ml_min: np.ndarray,
    *,
    n_draws: int = 50,
    seed: int = 0,
    disturbance_ml_min: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's estimate: ``n_draws`` encoder-posterior draws through the horizon, ``(mean, std)``
    (with the same process noise and calibration scale as ``unscented_moments``)."""
    rng = np.random.default_rng(seed)
    draws = mu_x[None, :] + std_x[None, :] * rng.standard_normal((n_draws, mu_x.shape[0]))
    roll = model.rollout(draws, u_ml_min, with_jacobian=False, disturbance_ml_min=disturbance_ml_min)
    process_var, scale = _noise_and_scale(model, roll.mu_mmhg.shape[1])
    mean = roll.mu_mmhg.mean(axis=0)
    var = roll.mu_mmhg.var(axis=0) + (roll.sigma_mmhg**2).mean(axis=0) + process_var
    return mean, scale * np.sqrt(var)
