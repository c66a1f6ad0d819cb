"""BNSSM: deterministic autoencoder + Bayes-by-backprop transition, and the virtual patient generator.

Structure (docs/CONTRACTS.md): encoder ``MLP(2N -> L)`` on the same input as the UVAE-SSM, decoder
``MLP(L -> 1)`` with ``y = y_mean + y_std * o0``, transition
``x + BayesianMLP(concat(x, u / U_SCALE, h / U_SCALE))`` with ``h`` the hemorrhage rate in ml/min, a
known input of the simulator (PHYSIOLOGY.md, "Hemorrhage in the training data"), whose weights are
mean-field Gaussians ``N(mu, softplus(rho)^2)`` (Blundell et al. 2015). The likelihood is Gaussian with
a learned observation std (``log_obs_std``), so that the KL term is weighed as in the dataset's ELBO.

A virtual patient is one weight draw held for a whole trajectory (paper Fig. 1b). Patients step in
numpy so that an 1800-step closed-loop run costs milliseconds, and expose their latent state so that
the closed-loop engine can inject hemorrhage as a latent perturbation.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from models.ssm.nets import MLP, export_layers, mlp_forward_numpy
from models.ssm.uvae_ssm import DT_MIN, U_SCALE, LatentMAPModel, encoder_input, transition_input

BNSSM_FORMAT = "bnssm-2"
RHO_INIT = -5.0  # softplus(-5) ~ 6.7e-3: start close to a deterministic network

# One sampled weight set: per layer (W [T, out, in], b [T, out]).
SampledWeights = list[tuple[torch.Tensor, torch.Tensor]]


class BayesianLinear(nn.Module):
    """Linear layer with a factorised Gaussian posterior over weights and biases."""

    def __init__(self, n_in: int, n_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)
        self.weight_mu = nn.Parameter(torch.empty(n_out, n_in).uniform_(-bound, bound))
        self.weight_rho = nn.Parameter(torch.full((n_out, n_in), RHO_INIT))
        self.bias_mu = nn.Parameter(torch.empty(n_out).uniform_(-bound, bound))
        self.bias_rho = nn.Parameter(torch.full((n_out,), RHO_INIT))

    def sigmas(self) -> tuple[torch.Tensor, torch.Tensor]:
        return F.softplus(self.weight_rho), F.softplus(self.bias_rho)

    def sample(self, n: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` reparameterised draws ``mu + sigma * eps`` (differentiable in mu and rho)."""
        w_sigma, b_sigma = self.sigmas()
        eps_w = torch.randn((n, *self.weight_mu.shape), generator=generator)
        eps_b = torch.randn((n, *self.bias_mu.shape), generator=generator)
        return self.weight_mu + w_sigma * eps_w, self.bias_mu + b_sigma * eps_b

    def kl_to_prior(self, prior_sigma: float) -> torch.Tensor:
        """Closed-form ``KL(q || N(0, prior_sigma^2))`` summed over this layer's parameters."""
        total = torch.zeros(())
        for mu, sigma in ((self.weight_mu, self.sigmas()[0]), (self.bias_mu, self.sigmas()[1])):
            total = (
                total
                + (torch.log(prior_sigma / sigma) + (sigma**2 + mu**2) / (2 * prior_sigma**2) - 0.5).sum()
            )
        return total


class BayesianMLP(nn.Module):
    """``BayesianLinear -> tanh -> ... -> BayesianLinear`` (same shape convention as ``models.ssm.nets.MLP``)."""

    def __init__(self, n_in: int, n_hidden: int, n_out: int, n_hidden_layers: int = 2) -> None:
        super().__init__()
        sizes = [n_in] + [n_hidden] * n_hidden_layers + [n_out]
        self.layers = nn.ModuleList(BayesianLinear(a, b) for a, b in itertools.pairwise(sizes))

    def sample_weights(self, n: int, generator: torch.Generator | None = None) -> SampledWeights:
        return [layer.sample(n, generator) for layer in self.layers]

    def mean_weights(self) -> SampledWeights:
        return [(layer.weight_mu.unsqueeze(0), layer.bias_mu.unsqueeze(0)) for layer in self.layers]

    def forward(self, h: torch.Tensor, weights: SampledWeights | None = None) -> torch.Tensor:
        """``h`` of shape ``[T, B, in]`` with ``T`` weight draws (``weights=None``: posterior means, T=1)."""
        weights = self.mean_weights() if weights is None else weights
        for i, (w, b) in enumerate(weights):
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
            if i < len(weights) - 1:
                h = torch.tanh(h)
        return h

    def kl_to_prior(self, prior_sigma: float) -> torch.Tensor:
        return sum((layer.kl_to_prior(prior_sigma) for layer in self.layers), torch.zeros(()))


class BNSSM(LatentMAPModel):
    """Deterministic AE (encoder, decoder) + Bayesian residual transition ``x + f_beta(x, u)``."""

    def __init__(
        self,
        *,
        window: int = 20,
        latent_dim: int = 6,
        hidden: int = 48,
        n_hidden_layers: int = 2,
        prior_sigma: float = 0.1,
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
        self.prior_sigma = prior_sigma
        self.encoder = MLP(2 * window, hidden, latent_dim, n_hidden_layers)
        self.decoder = MLP(latent_dim, hidden, 1, n_hidden_layers)
        self.transition_net = BayesianMLP(latent_dim + 2, hidden, latent_dim, n_hidden_layers)
        self.log_obs_std = nn.Parameter(torch.tensor(-2.5))  # likelihood std in y_std units (learned)
        with torch.no_grad():
            self.transition_net.layers[-1].weight_mu.mul_(0.1)
            self.transition_net.layers[-1].bias_mu.zero_()

    @property
    def config(self) -> dict[str, Any]:
        return {
            "format": BNSSM_FORMAT,
            **self.sizes(),
            "prior_sigma": self.prior_sigma,
            "u_scale": U_SCALE,
            "dt_min": DT_MIN,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> BNSSM:
        return cls(**cls.sizes_of(config), prior_sigma=float(config["prior_sigma"]))

    def encode(self, map_window: torch.Tensor, infusion_window: torch.Tensor) -> torch.Tensor:
        """Deterministic latent state ``[B, L]`` at the newest reading of the window."""
        return self.encoder(encoder_input(map_window, infusion_window, self.y_mean, self.y_std))

    def transition(
        self,
        x: torch.Tensor,
        u_ml_min: torch.Tensor,
        weights: SampledWeights | None = None,
        h_ml_min: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One step for ``T`` weight draws: ``x`` ``[T, B, L]`` (or ``[B, L]`` with posterior means).

        ``h_ml_min`` is the hemorrhage rate over the interval (None: no bleeding).
        """
        squeeze = x.dim() == 2
        x3 = x.unsqueeze(0) if squeeze else x
        h = None if h_ml_min is None else h_ml_min.expand(x3.shape[:-1])
        x_next = x3 + self.transition_net(transition_input(x3, u_ml_min.expand(x3.shape[:-1]), h), weights)
        return x_next.squeeze(0) if squeeze else x_next

    def decode(self, x: torch.Tensor) -> torch.Tensor:
        """MAP in mmHg, shape ``x.shape[:-1]``."""
        return self.y_mean + self.y_std * self.decoder(x)[..., 0]

    def kl(self) -> torch.Tensor:
        return self.transition_net.kl_to_prior(self.prior_sigma)

    def rollout(
        self,
        x0: torch.Tensor,
        future_infusion_ml_min: torch.Tensor,
        weights: SampledWeights | None = None,
        future_hemorrhage_ml_min: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``y[k+1..k+H]`` ``[T, B, H]`` from ``x0`` ``[T, B, L]`` (or ``[B, H]`` from ``[B, L]``)."""
        x = x0
        ys = []
        for j in range(future_infusion_ml_min.shape[-1]):
            u = future_infusion_ml_min[..., j].expand(x.shape[:-1])
            h = (
                None
                if future_hemorrhage_ml_min is None
                else future_hemorrhage_ml_min[..., j].expand(x.shape[:-1])
            )
            x = self.transition(x, u, weights, h)
            ys.append(self.decode(x))
        return torch.stack(ys, dim=-1)


class VirtualPatient:
    """One BNSSM weight draw held for a whole trajectory, stepped in numpy."""

    def __init__(
        self,
        encoder: list[tuple[np.ndarray, np.ndarray]],
        transition: list[tuple[np.ndarray, np.ndarray]],
        decoder: list[tuple[np.ndarray, np.ndarray]],
        y_mean: float,
        y_std: float,
        window: int,
        draw_index: int,
    ) -> None:
        self._encoder = encoder
        self._transition = transition
        self._decoder = decoder
        self._y_mean = y_mean
        self._y_std = y_std
        self.window = window
        self.draw_index = draw_index
        self.latent_dim = decoder[0][0].shape[1]
        self._state = np.zeros(self.latent_dim)
        self.obs_std_mmhg = 0.0  # the BNSSM's learned likelihood std (set by the generator)

    @property
    def state(self) -> np.ndarray:
        """The latent state (a copy); assign to perturb it, e.g. to inject hemorrhage."""
        return self._state.copy()

    @state.setter
    def state(self, value: np.ndarray) -> None:
        value = np.asarray(value, dtype=np.float64).reshape(-1)
        if value.shape != (self.latent_dim,) or not np.all(np.isfinite(value)):
            raise ValueError(f"state must be {self.latent_dim} finite values, got {value!r}")
        self._state = value.copy()

    def reset(self, map_window: np.ndarray, infusion_window: np.ndarray) -> float:
        """Encode the start state from a measured window (``y[k-N+1..k]``, ``u[k-N..k-1]``); returns its MAP."""
        map_window = np.asarray(map_window, dtype=np.float64)
        infusion_window = np.asarray(infusion_window, dtype=np.float64)
        if map_window.shape != (self.window,) or infusion_window.shape != (self.window,):
            raise ValueError(f"windows must hold {self.window} values each")
        h = np.concatenate(((map_window - self._y_mean) / self._y_std, infusion_window / U_SCALE))
        self._state = mlp_forward_numpy(self._encoder, h)
        return self.map_of(self._state)

    def step(self, infusion_ml_min: float, hemorrhage_ml_min: float = 0.0) -> float:
        """Advance one 0.1-min interval under the two rates; returns the (noiseless) MAP at its end."""
        u = float(infusion_ml_min)
        bleed = float(hemorrhage_ml_min)
        if not (math.isfinite(u) and math.isfinite(bleed)):
            raise ValueError(
                f"rates must be finite, got infusion {infusion_ml_min}, hemorrhage {hemorrhage_ml_min}"
            )
        h = np.concatenate((self._state, (u / U_SCALE, bleed / U_SCALE)))
        self._state = self._state + mlp_forward_numpy(self._transition, h)
        return self.map_of(self._state)

    def map_of(self, state: np.ndarray) -> float:
        return float(self._y_mean + self._y_std * mlp_forward_numpy(self._decoder, np.asarray(state))[0])

    def map_gradient(self, state: np.ndarray) -> np.ndarray:
        """``d MAP / d state`` (mmHg per latent unit) by the chain rule through the tanh decoder."""
        h = np.asarray(state, dtype=np.float64)
        jac = np.eye(h.shape[0])
        for i, (w, b) in enumerate(self._decoder):
            h = w @ h + b
            jac = w @ jac
            if i < len(self._decoder) - 1:
                h = np.tanh(h)
                jac = (1.0 - h**2)[:, None] * jac
        return self._y_std * jac[0]


class VirtualPatientGenerator:
    """Draws virtual patients (independent transition-weight samples) from a trained BNSSM."""

    def __init__(self, bnssm: BNSSM) -> None:
        self.window = bnssm.window
        self._encoder = export_layers(bnssm.encoder)
        self._decoder = export_layers(bnssm.decoder)
        self._y_mean = float(bnssm.y_mean)
        self._y_std = float(bnssm.y_std)
        self.obs_std_mmhg = float(torch.exp(bnssm.log_obs_std.detach())) * self._y_std
        self._posterior = [
            (
                layer.weight_mu.detach().double().numpy().copy(),
                layer.sigmas()[0].detach().double().numpy().copy(),
                layer.bias_mu.detach().double().numpy().copy(),
                layer.sigmas()[1].detach().double().numpy().copy(),
            )
            for layer in bnssm.transition_net.layers
        ]

    def draw(self, n: int, seed: int) -> list[VirtualPatient]:
        """``n`` patients; the same ``seed`` gives the same patients, patient i from its own draw."""
        if n < 1:
            raise ValueError(f"n must be positive, got {n}")
        if seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        rng = np.random.default_rng(seed)
        patients = []
        for i in range(n):
            transition = [
                (
                    w_mu + w_sigma * rng.standard_normal(w_mu.shape),
                    b_mu + b_sigma * rng.standard_normal(b_mu.shape),
                )
                for w_mu, w_sigma, b_mu, b_sigma in self._posterior
            ]
            patient = VirtualPatient(
                self._encoder, transition, self._decoder, self._y_mean, self._y_std, self.window, i
            )
            patient.obs_std_mmhg = self.obs_std_mmhg
            patients.append(patient)
        return patients

    def nominal(self) -> VirtualPatient:
        """The posterior-mean patient (no weight noise), useful as a reference trajectory."""
        transition = [(w_mu.copy(), b_mu.copy()) for w_mu, _, b_mu, _ in self._posterior]
        patient = VirtualPatient(
            self._encoder, transition, self._decoder, self._y_mean, self._y_std, self.window, -1
        )
        patient.obs_std_mmhg = self.obs_std_mmhg
        return patient

    def posterior_sigmas(self) -> np.ndarray:
        """Every transition weight's and bias's posterior std, flattened (the model card's summary)."""
        return np.concatenate([np.concatenate((ws.ravel(), bs.ravel())) for _, ws, _, bs in self._posterior])


def posterior_summary(model: BNSSM) -> dict[str, Any]:
    """The transition posterior in numbers for the model card: std percentiles, a log10 histogram and
    the signal-to-noise ratio |mu| / sigma (weights the data pin down have a high SNR)."""
    sigmas = VirtualPatientGenerator(model).posterior_sigmas()
    means = np.concatenate(
        [
            np.concatenate(
                (
                    layer.weight_mu.detach().double().numpy().ravel(),
                    layer.bias_mu.detach().double().numpy().ravel(),
                )
            )
            for layer in model.transition_net.layers
        ]
    )
    edges = np.linspace(-4.0, 0.5, 10)
    counts, _ = np.histogram(np.log10(sigmas), bins=edges)
    snr = np.abs(means) / sigmas
    return {
        "n_parameters": int(sigmas.size),
        "sigma_percentiles": {
            f"p{q}": round(float(np.percentile(sigmas, q)), 5) for q in (1, 5, 25, 50, 75, 95, 99)
        },
        "sigma_initial": round(float(F.softplus(torch.tensor(RHO_INIT))), 5),
        "log10_sigma_histogram": {
            "edges": [round(float(e), 2) for e in edges],
            "counts": [int(c) for c in counts],
        },
        "snr_percentiles": {f"p{q}": round(float(np.percentile(snr, q)), 3) for q in (5, 50, 95)},
        "observation_std_mmhg": round(float(torch.exp(model.log_obs_std.detach())) * float(model.y_std), 4),
    }
