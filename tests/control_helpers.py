"""Models and windows for the controller tests (not collected: no ``test_`` prefix).

``monotone_model`` hand-sets a real ``UVAESSM`` so that its behaviour is known without training:
latent ``x_0`` tracks the normalised MAP, infusion raises it, it relaxes slowly towards a resting MAP
of ~50 mmHg, and the decoder's sigma grows as MAP falls.  Random weights on the other units keep every
code path (all latent dimensions, all hidden units) exercised.
"""

from __future__ import annotations

import numpy as np
import torch

from models.ssm.uvae_ssm import UVAESSM

WINDOW = 20


def random_model(seed: int = 0, hidden: int = 16) -> UVAESSM:
    """A randomly initialised UVAESSM (tiny, for the property tests)."""
    torch.manual_seed(seed)
    model = UVAESSM(hidden=hidden)
    with torch.no_grad():
        model.transition_net.layers[-1].weight.mul_(5.0)  # make the dynamics non-trivial
    return model.eval()


def monotone_model(hidden: int = 16, seed: int = 0, noise: float = 0.02) -> UVAESSM:
    """A UVAESSM whose MAP rises with infusion and falls back towards ~50 mmHg without it."""
    torch.manual_seed(seed)
    model = UVAESSM(hidden=hidden)
    y_mean, y_std = float(model.y_mean), float(model.y_std)
    with torch.no_grad():
        for mlp in (model.encoder, model.transition_net, model.decoder):
            for layer in mlp.layers:
                layer.weight.mul_(noise)
                layer.bias.mul_(noise)
        a = 0.3  # tanh(a v) ~ a v on the useful range: a near-linear path through each network
        # encoder: mu_x[0] = normalised newest MAP; log std -1.5 -> std 0.22 (about 3.3 mmHg)
        enc = model.encoder.layers
        enc[0].weight[0, WINDOW - 1] = a
        enc[1].weight[0, 0] = 1.0
        enc[2].weight[0, 0] = 1.0 / (a * 0.93)
        enc[2].bias[model.latent_dim :] = -1.5
        # transition: dx0 = 0.05 * (u / U_SCALE) - 0.01 * (x0 - x_rest)
        x_rest = (50.0 - y_mean) / y_std
        tr = model.transition_net.layers
        tr[0].weight[0, 0] = a
        tr[0].bias[0] = -a * x_rest
        tr[0].weight[1, model.latent_dim] = a
        tr[1].weight[0, 0] = 1.0
        tr[1].weight[1, 1] = 1.0
        tr[2].weight[0, 0] = -0.01 / (a * 0.93)
        tr[2].weight[0, 1] = 0.05 / (a * 0.93)
        tr[2].bias[0] = 0.0
        # decoder: mu_y = y_mean + y_std * x0; softplus(o1) shrinks as MAP rises (sigma 6 -> 2 mmHg)
        dec = model.decoder.layers
        dec[0].weight[0, 0] = a
        dec[1].weight[0, 0] = 1.0
        dec[2].weight[0, 0] = 1.0 / (a * 0.93)
        dec[2].weight[1, 0] = -0.6 / (a * 0.93)
        dec[2].bias[1] = -1.2
        model.log_process_var.fill_(-40.0)  # no process noise: the sigma is the encoder's and decoder's
    return model.eval()


def window(
    map_level_mmhg: float, rate_ml_min: float, rng: np.random.Generator, noise_mmhg: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """A 20-sample MAP window around a level, and a constant infusion window."""
    trend = rng.uniform(-2.0, 2.0) * np.linspace(-1.0, 0.0, WINDOW)
    y = map_level_mmhg + trend + noise_mmhg * rng.standard_normal(WINDOW)
    return y, np.full(WINDOW, rate_ml_min)
