"""The curriculum's loss terms, in normalised MAP units ``(y - y_mean) / y_std``.

``L_y`` is the Gaussian NLL for the UVAE-SSM (its decoder is probabilistic) and MSE for the BNSSM.
Samples flagged as artefacts carry weight 0 (``WindowSet.valid``).
"""

from __future__ import annotations

import math

import torch

from models.ssm.bnssm import BNSSM
from models.ssm.nets import mlp_apply
from models.ssm.train_config import TrainConfig
from models.ssm.uvae_ssm import U_SCALE, UVAESSM
from models.ssm.windows import WindowSet

LOG_2PI = math.log(2.0 * math.pi)


def kl_beta(epoch: int, anneal_epochs: int) -> float:
    """Linear KL annealing: 0 at epoch 0, 1 from ``anneal_epochs`` on (epochs counted from 0)."""
    if anneal_epochs <= 0:
        return 1.0
    return min(1.0, epoch / anneal_epochs)


def gaussian_nll(
    y: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood over the samples with ``weight`` 1 (all in y_std units)."""
    nll = 0.5 * ((y - mu) / sigma) ** 2 + torch.log(sigma) + 0.5 * LOG_2PI
    return (nll * weight).sum() / weight.sum().clamp_min(1.0)


def masked_mse(a: torch.Tensor, b: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return (((a - b) ** 2) * weight).sum() / weight.sum().clamp_min(1.0)


def kl_standard_normal(mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of ``KL(N(mu, std^2) || N(0, I))`` summed over latent dimensions."""
    return (0.5 * (mu**2 + std**2 - 1.0) - torch.log(std)).sum(-1).mean()


def _norm(model: UVAESSM | BNSSM, y: torch.Tensor) -> torch.Tensor:
    return (y - model.y_mean) / model.y_std


# --- UVAE-SSM objectives ---------------------------------------------------------------------
def uvae_vae_loss(
    model: UVAESSM,
    data: WindowSet,
    idx: torch.Tensor,
    cfg: TrainConfig,
    beta: float,
    gen: torch.Generator | None,
) -> torch.Tensor:
    mu_x, std_x = model.encode(data.map_win[idx], data.inf_win[idx])
    x = model.sample_latent(mu_x, std_x, gen) if gen is not None else mu_x
    mu_y, sigma_y = model.decode(x)
    w = data.valid[idx].float()
    nll = gaussian_nll(_norm(model, data.y_now[idx]), _norm(model, mu_y), sigma_y / model.y_std, w)
    return cfg.w_nll * nll + cfg.w_kl * beta * kl_standard_normal(mu_x, std_x)


def uvae_rollout_loss(
    model: UVAESSM,
    data: WindowSet,
    idx: torch.Tensor,
    cfg: TrainConfig,
    steps: int,
    gen: torch.Generator | None,
    targets: torch.Tensor | None = None,
    disturbance: torch.Tensor | None = None,
    posterior: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """``w_t |x_hat_{k+j} - enc(window_{k+j})|^2 + w_o NLL(y_{k+j})`` averaged over j = 1..steps.

    The NLL's variance is the decoder's plus the process noise accumulated over j steps. The disturbance
    input is the record's bleeding (``data.h_now``) unless ``disturbance`` (one value per window) is given.
    ``targets`` may hold precomputed encoder means of every window of ``data`` (frozen encoder).
    """
    if posterior is None:
        mu_x, std_x = model.encode(data.map_win[idx], data.inf_win[idx])
    else:
        mu_x, std_x = posterior[0][idx], posterior[1][idx]
    x = model.sample_latent(mu_x, std_x, gen) if gen is not None else mu_x
    ahead = idx[:, None] + torch.arange(1, steps + 1)  # [B, steps]
    d_all = data.h_now if disturbance is None else disturbance
    # model.transition(x, u, d) = x + f(transition_input(x, u, d)); the scaled rates of every step are
    # gathered and divided once (the same element-wise float32 division), then sliced per step.
    u_in = data.u_now[ahead - 1].to(x.dtype) / U_SCALE
    d_in = d_all[ahead - 1].to(x.dtype) / U_SCALE
    net = model.transition_net.weights()
    states = []
    for j in range(steps):
        x = x + mlp_apply(net, torch.cat((x, u_in[:, j : j + 1], d_in[:, j : j + 1]), dim=-1))
        states.append(x)
    xs = torch.stack(states, dim=1)  # [B, steps, L]
    if targets is None:
        with torch.no_grad():
            flat = ahead.reshape(-1)
            target = model.encode(data.map_win[flat], data.inf_win[flat])[0].reshape(xs.shape)
    else:
        target = targets[ahead]
    mu_y, sigma_y = model.decode(xs)
    w = data.valid[ahead].float()
    l_x = ((xs - target) ** 2).sum(-1).mean()
    steps_ahead = torch.arange(1, steps + 1, dtype=sigma_y.dtype)
    sigma_total = torch.sqrt((sigma_y / model.y_std) ** 2 + steps_ahead * torch.exp(model.log_process_var))
    l_y = gaussian_nll(_norm(model, data.y_now[ahead]), _norm(model, mu_y), sigma_total, w)
    return cfg.w_t * l_x + cfg.w_o * l_y


# --- BNSSM objectives ------------------------------------------------------------------------
def bnssm_ae_loss(model: BNSSM, data: WindowSet, idx: torch.Tensor) -> torch.Tensor:
    x = model.encode(data.map_win[idx], data.inf_win[idx])
    y_hat = model.decode(x)
    return masked_mse(_norm(model, y_hat), _norm(model, data.y_now[idx]), data.valid[idx].float())


def bnssm_rollout_loss(
    model: BNSSM,
    data: WindowSet,
    idx: torch.Tensor,
    cfg: TrainConfig,
    steps: int,
    gen: torch.Generator | None,
    kl_weight: float = 0.0,
) -> torch.Tensor:
    """Negative ELBO per data point: expected transition loss over ``T`` weight draws (one draw per
    trajectory, Gaussian likelihood with the learned observation std) + ``kl_weight * KL``."""
    n_draws = cfg.bnn_mc_samples if gen is not None else 1
    weights = model.transition_net.sample_weights(n_draws, gen) if gen is not None else None
    x = model.encode(data.map_win[idx], data.inf_win[idx]).unsqueeze(0).expand(n_draws, -1, -1)
    ahead = idx[:, None] + torch.arange(1, steps + 1)  # [B, steps]
    states = []
    for j in range(steps):
        x = model.transition(
            x,
            data.u_now[ahead[:, j] - 1].unsqueeze(0).expand(n_draws, -1),
            weights,
            data.h_now[ahead[:, j] - 1].unsqueeze(0).expand(n_draws, -1),
        )
        states.append(x)
    xs = torch.stack(states, dim=2)  # [T, B, steps, L]
    with torch.no_grad():
        flat = ahead.reshape(-1)
        target = model.encode(data.map_win[flat], data.inf_win[flat]).reshape(xs.shape[1:])
    w = data.valid[ahead].float().expand(n_draws, -1, -1)
    l_x = ((xs - target) ** 2).sum(-1).mean()
    obs_std = torch.exp(model.log_obs_std).expand(w.shape)
    l_y = gaussian_nll(
        _norm(model, data.y_now[ahead]).expand(n_draws, -1, -1), _norm(model, model.decode(xs)), obs_std, w
    )
    return cfg.w_t * l_x + cfg.w_o * l_y + kl_weight * model.kl()


def bnssm_kl_weight(cfg: TrainConfig, n_fit_windows: int, steps: int) -> float:
    """The KL's weight per likelihood term in the ELBO: ``w_o`` (the likelihood's weight) / terms.

    The loss is a mean over windows and rollout steps, so the ELBO
    ``sum_{i,j} E_q[log p(y_{i+j} | w)] - KL(q || p)`` divided by its number of likelihood terms
    (``N`` windows x ``steps``) gives ``mean NLL + KL / (N steps)``.
    """
    return cfg.kl_scale * cfg.w_o / max(n_fit_windows * steps, 1)
