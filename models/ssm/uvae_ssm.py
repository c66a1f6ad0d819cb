"""UVAE-SSM: the controller's probabilistic latent state-space model of MAP (paper section II-A-1).

Structure (docs/CONTRACTS.md; the controller's numpy exact-derivative code depends on it):

- encoder ``MLP(2N -> 2L)`` on ``concat((y - y_mean) / y_std, u / U_SCALE)`` for the window at step k
  (``map_window = y[k-N+1..k]``, ``infusion_window = u[k-N..k-1]``); output ``(mu_x, log_std_x)`` with
  ``std_x = exp(clamp(log_std_x, LOG_STD_MIN, LOG_STD_MAX))``;
- residual transition ``x_next = x + transition_net(concat(x, u / U_SCALE, d / U_SCALE))`` with ``u`` the
  infusion and ``d`` the disturbance rate in ml/min (blood loss positive). In training ``d`` is the study
  protocol's recorded bleeding; at the bedside it is unmeasured and estimated online from MAP and
  infusion only (``models.control.disturbance``), which makes predictions under a constant
  disturbance unbiased and the controller offset-free (docs/models.md);
- process noise ``v_k``: a learned per-step variance ``q`` (``log_process_var``, in y_std^2) that a
  j-step prediction accumulates as ``j q``, so that the predictive sigma grows along the horizon;
- probabilistic decoder ``MLP(L -> 2)``: ``mu_y = y_mean + y_std * o0``,
  ``sigma_y = y_std * (softplus(o1) + SIGMA_FLOOR)`` in mmHg.

``y_mean`` / ``y_std`` are buffers set from the training subjects only (``set_normalisation``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from models.ssm.nets import MLP

DT_MIN = 0.1
U_SCALE = 100.0  # ml/min: infusion rates enter every network as u / U_SCALE
SIGMA_FLOOR = 0.01  # in units of y_std: keeps the decoder likelihood finite
LOG_STD_MIN = -7.0
LOG_STD_MAX = 1.0

UVAE_SSM_FORMAT = "uvae-ssm-2"
MAX_SIGMA_STEPS = 100  # the longest horizon (10 min) the per-step sigma calibration covers


def encoder_input(
    map_window: torch.Tensor, infusion_window: torch.Tensor, y_mean: torch.Tensor, y_std: torch.Tensor
) -> torch.Tensor:
    """The encoders' common input: normalised MAP readings then scaled infusion rates, ``[B, 2N]``."""
    return torch.cat(((map_window - y_mean) / y_std, infusion_window / U_SCALE), dim=-1)


def as_batch(values: np.ndarray | torch.Tensor, width: int, name: str) -> torch.Tensor:
    """A ``[B, width]`` float32 tensor from a 1-D or 2-D array, or a ``ValueError`` naming the input."""
    tensor = torch.as_tensor(
        np.asarray(values, dtype=np.float32) if isinstance(values, np.ndarray) else values
    )
    tensor = tensor.to(torch.float32)
    if tensor.dim() == 1:
        tensor = tensor.unsqueeze(0)
    if tensor.dim() != 2 or tensor.shape[-1] != width:
        raise ValueError(f"{name} must have {width} values per row, got shape {tuple(tensor.shape)}")
    return tensor


def transition_input(x: torch.Tensor, u_ml_min: torch.Tensor, d_ml_min: torch.Tensor | None) -> torch.Tensor:
    """``concat(x, u / U_SCALE, d / U_SCALE)``: the transition networks' input (``d`` None means 0)."""
    u = u_ml_min.reshape(*x.shape[:-1], 1).to(x.dtype) / U_SCALE
    d = torch.zeros_like(u) if d_ml_min is None else d_ml_min.reshape(*x.shape[:-1], 1).to(x.dtype) / U_SCALE
    return torch.cat((x, u, d), dim=-1)


class LatentMAPModel(nn.Module):
    """What the UVAE-SSM and the BNSSM share: window and layer sizes, and the MAP normalisation buffers."""

    dt_min = DT_MIN
    y_mean: torch.Tensor  # buffers: MAP normalisation from the training subjects
    y_std: torch.Tensor

    def __init__(
        self, *, window: int, latent_dim: int, hidden: int, n_hidden_layers: int, y_mean: float, y_std: float
    ) -> None:
        super().__init__()
        self.window = window
        self.latent_dim = latent_dim
        self.hidden = hidden
        self.n_hidden_layers = n_hidden_layers
        self.register_buffer("y_mean", torch.tensor(float(y_mean)))
        self.register_buffer("y_std", torch.tensor(float(y_std)))

    def sizes(self) -> dict[str, int]:
        """The layer sizes, as every ``config`` records them (``sizes_of`` reads them back)."""
        return {
            "window": self.window,
            "latent_dim": self.latent_dim,
            "hidden": self.hidden,
            "n_hidden_layers": self.n_hidden_layers,
        }

    @staticmethod
    def sizes_of(config: dict[str, Any]) -> dict[str, int]:
        return {key: int(config[key]) for key in ("window", "latent_dim", "hidden", "n_hidden_layers")}

    def set_normalisation(self, y_mean: float, y_std: float) -> None:
        """Set the MAP normalisation (from training subjects only)."""
        if not np.isfinite(y_mean) or not np.isfinite(y_std) or y_std <= 0:
            raise ValueError(f"normalisation needs finite mean and positive std, got {y_mean}, {y_std}")
        self.y_mean.fill_(float(y_mean))
        self.y_std.fill_(float(y_std))


class UVAESSM(LatentMAPModel):
    """Encoder -> Gaussian latent (reparameterised) -> residual transition -> Gaussian MAP decoder."""

    def __init__(
        self,
        *,
        window: int = 20,
        latent_dim: int = 6,
        hidden: int = 48,
        n_hidden_layers: int = 2,
        y_mean: float = 80.0,
        y_std: float = 15.0,
    ) -> None:
        super().__init__(
            window=window,
            latent_dim=latent_dim,
            hidden=hidden,
            n_hidden_layers=n_hidden_layers,
            y_mean=y_mean,
            y_std=y_std,
        )
        self.encoder = MLP(2 * window, hidden, 2 * latent_dim, n_hidden_layers)
        self.transition_net = MLP(latent_dim + 2, hidden, latent_dim, n_hidden_layers)
        self.decoder = MLP(latent_dim, hidden, 2, n_hidden_layers)
        # process noise per 0.1-min step, log of the variance in y_std^2 units (learned in stages 2-3)
        self.log_process_var = nn.Parameter(torch.tensor(-9.0))
        # split-conformal scale of the predictive sigma per horizon step (1..MAX_SIGMA_STEPS), fitted on
        # the validation animals after training (models.ssm.sigma_calibration) and shipped in the checkpoint
        self.register_buffer("sigma_scale", torch.ones(MAX_SIGMA_STEPS))
        # A small last transition layer starts the dynamics near "state stays put".
        with torch.no_grad():
            self.transition_net.layers[-1].weight.mul_(0.1)
            self.transition_net.layers[-1].bias.zero_()

    @property
    def config(self) -> dict[str, Any]:
        """Everything needed to rebuild the architecture (weights and buffers live in the state dict)."""
        return {
            "format": UVAE_SSM_FORMAT,
            **self.sizes(),
            "u_scale": U_SCALE,
            "sigma_floor": SIGMA_FLOOR,
            "log_std_bounds": [LOG_STD_MIN, LOG_STD_MAX],
            "dt_min": DT_MIN,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> UVAESSM:
        return cls(**cls.sizes_of(config))

    # --- the three networks -------------------------------------------------------------------------
    def encode(
        self, map_window: torch.Tensor, infusion_window: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior ``(mu_x, std_x)``, each ``[B, L]``, of the latent state at the newest reading."""
        out = self.encoder(encoder_input(map_window, infusion_window, self.y_mean, self.y_std))
        mu_x, log_std_x = out[..., : self.latent_dim], out[..., self.latent_dim :]
        return mu_x, torch.exp(torch.clamp(log_std_x, LOG_STD_MIN, LOG_STD_MAX))

    def transition(
        self, x: torch.Tensor, u_ml_min: torch.Tensor, d_ml_min: torch.Tensor | None = None
    ) -> torch.Tensor:
        """One 0.1-min step: ``x + f(x, u, d)``, rates over the interval (``d`` None: no disturbance)."""
        return x + self.transition_net(transition_input(x, u_ml_min, d_ml_min))

    def process_var_mmhg2(self, steps: int) -> np.ndarray:
        """Accumulated process-noise variance of the predictions 1..steps ahead, mmHg^2."""
        q = float(torch.exp(self.log_process_var.detach())) * float(self.y_std) ** 2
        return q * np.arange(1, steps + 1, dtype=np.float64)

    def decode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive MAP ``(mu_y, sigma_y)`` in mmHg, each of shape ``x.shape[:-1]``."""
        out = self.decoder(x)
        mu_y = self.y_mean + self.y_std * out[..., 0]
        sigma_y = self.y_std * (F.softplus(out[..., 1]) + SIGMA_FLOOR)
        return mu_y, sigma_y

    @staticmethod
    def sample_latent(
        mu_x: torch.Tensor, std_x: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Reparameterised draw ``mu + std * eps`` (differentiable in ``mu`` and ``std``)."""
        eps = torch.randn(mu_x.shape, generator=generator, dtype=mu_x.dtype, device=mu_x.device)
        return mu_x + std_x * eps

    def rollout(
        self,
        x0: torch.Tensor,
        future_infusion_ml_min: torch.Tensor,
        future_disturbance_ml_min: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode ``y[k+1..k+H]`` from ``x0 = x_k`` under ``u[k..k+H-1]`` (and ``d``); ``(mu, sigma)`` ``[B, H]``.

        ``sigma`` is the decoder's aleatoric std only; ``process_var_mmhg2`` adds the process noise.
        """
        means, sigmas = [], []
        x = x0
        for j in range(future_infusion_ml_min.shape[-1]):
            d = None if future_disturbance_ml_min is None else future_disturbance_ml_min[..., j]
            x = self.transition(x, future_infusion_ml_min[..., j], d)
            mu_y, sigma_y = self.decode(x)
            means.append(mu_y)
            sigmas.append(sigma_y)
        return torch.stack(means, dim=-1), torch.stack(sigmas, dim=-1)

    # --- convenience for reports and callers without torch code -----------------------------------
    @torch.no_grad()
    def predict(
        self,
        map_window: np.ndarray,
        infusion_window: np.ndarray,
        future_infusion_ml_min: np.ndarray,
        *,
        n_samples: int = 50,
        seed: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Monte Carlo predictive mean and std (mmHg) of ``y[k+1..k+H]`` for one or many windows.

        Each of the ``n_samples`` draws samples the encoder posterior, rolls it through the transition
        and adds the decoder's aleatoric variance; the result combines both (law of total variance).
        Shapes: windows ``[N]`` or ``[B, N]``, future infusion ``[H]`` or ``[B, H]``; output ``[B, H]``.
        """
        map_b = as_batch(map_window, self.window, "map_window")
        inf_b = as_batch(infusion_window, self.window, "infusion_window")
        fut = torch.as_tensor(np.asarray(future_infusion_ml_min, dtype=np.float32))
        if fut.dim() == 1:
            fut = fut.unsqueeze(0).expand(map_b.shape[0], -1)
        generator = torch.Generator().manual_seed(seed)
        mu_x, std_x = self.encode(map_b, inf_b)
        batch = map_b.shape[0]
        x0 = self.sample_latent(
            mu_x.unsqueeze(0).expand(n_samples, -1, -1),
            std_x.unsqueeze(0).expand(n_samples, -1, -1),
            generator,
        ).reshape(n_samples * batch, -1)
        mu, sigma = self.rollout(x0, fut.repeat(n_samples, 1))
        mu = mu.reshape(n_samples, batch, -1)
        sigma = sigma.reshape(n_samples, batch, -1)
        mean = mu.mean(0)
        var = (sigma**2).mean(0) + mu.var(0, unbiased=False)
        return mean.double().numpy(), torch.sqrt(var).double().numpy()
