"""UVAE-SSM network shapes, gradients and the structure the controller's numpy code relies on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.ssm.nets import export_layers, mlp_forward_numpy
from models.ssm.uvae_ssm import SIGMA_FLOOR, U_SCALE, UVAESSM

torch.set_num_threads(1)  # tiny networks: threads only add contention on the shared 2-core machine


@pytest.fixture
def model() -> UVAESSM:
    torch.manual_seed(0)
    m = UVAESSM(window=5, latent_dim=3, hidden=8)
    m.set_normalisation(75.0, 12.0)
    return m


def test_shapes_of_every_network(model: UVAESSM) -> None:
    map_w, inf_w = torch.full((4, 5), 70.0), torch.full((4, 5), 20.0)
    mu_x, std_x = model.encode(map_w, inf_w)
    assert mu_x.shape == std_x.shape == (4, 3)
    assert torch.all(std_x > 0)
    x_next = model.transition(mu_x, torch.full((4,), 50.0))
    assert x_next.shape == (4, 3)
    mu_y, sigma_y = model.decode(x_next)
    assert mu_y.shape == sigma_y.shape == (4,)
    assert torch.all(sigma_y >= SIGMA_FLOOR * 12.0 - 1e-6)
    means, sigmas = model.rollout(mu_x, torch.full((4, 7), 30.0))
    assert means.shape == sigmas.shape == (4, 7)


def test_gradients_reach_every_parameter_through_the_reparameterised_latent(model: UVAESSM) -> None:
    map_w, inf_w = torch.randn(6, 5) * 10 + 70, torch.rand(6, 5) * 100
    mu_x, std_x = model.encode(map_w, inf_w)
    x = model.sample_latent(mu_x, std_x, torch.Generator().manual_seed(1))
    mu_y, sigma_y = model.decode(model.transition(x, torch.full((6,), 40.0)))
    ((mu_y - 70.0) ** 2 / sigma_y**2 + torch.log(sigma_y)).mean().backward()
    for name, p in model.named_parameters():
        if name == "log_process_var":  # enters through the multi-step likelihood only (test_training)
            continue
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"no gradient reaches {name}"


def test_structure_matches_the_contract_used_by_numpy_code(model: UVAESSM) -> None:
    """Encoder input order, residual transition with (u, d)/U_SCALE and the decoder formulas, in numpy."""
    rng = np.random.default_rng(3)
    map_w, inf_w, u, d = 70 + 5 * rng.standard_normal(5), 100 * rng.random(5), 42.0, 17.0
    h = np.concatenate(((map_w - 75.0) / 12.0, inf_w / U_SCALE))
    enc = mlp_forward_numpy(export_layers(model.encoder), h)
    mu_x, std_x = model.encode(
        torch.tensor(map_w[None], dtype=torch.float32), torch.tensor(inf_w[None], dtype=torch.float32)
    )
    np.testing.assert_allclose(enc[:3], mu_x[0].detach().numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.exp(enc[3:]), std_x[0].detach().numpy(), rtol=1e-4)
    x = enc[:3]
    x_next = x + mlp_forward_numpy(export_layers(model.transition_net), np.append(x, (u / U_SCALE, d / U_SCALE)))
    torch_next = model.transition(torch.tensor(x[None], dtype=torch.float32), torch.tensor([u]), torch.tensor([d]))
    np.testing.assert_allclose(x_next, torch_next[0].detach().numpy(), rtol=1e-5, atol=1e-5)
    o = mlp_forward_numpy(export_layers(model.decoder), x_next)
    with torch.no_grad():
        mu_y, sigma_y = model.decode(torch_next)
    assert float(mu_y) == pytest.approx(75.0 + 12.0 * o[0], rel=1e-5)
    assert float(sigma_y) == pytest.approx(12.0 * (np.log1p(np.exp(o[1])) + SIGMA_FLOOR), rel=1e-4)


def test_normalisation_lives_in_the_state_dict_and_rejects_nonsense(model: UVAESSM) -> None:
    state = model.state_dict()
    assert float(state["y_mean"]) == 75.0 and float(state["y_std"]) == 12.0
    with pytest.raises(ValueError):
        model.set_normalisation(80.0, 0.0)


def test_predict_is_seeded_and_combines_both_uncertainties(model: UVAESSM) -> None:
    args = (np.full(5, 70.0), np.full(5, 10.0), np.full(6, 50.0))
    mean1, std1 = model.predict(*args, n_samples=20, seed=4)
    mean2, std2 = model.predict(*args, n_samples=20, seed=4)
    np.testing.assert_array_equal(mean1, mean2)
    np.testing.assert_array_equal(std1, std2)
    assert mean1.shape == std1.shape == (1, 6)
    _, sigma_y = model.rollout(
        model.encode(torch.tensor(args[0][None]).float(), torch.tensor(args[1][None]).float())[0],
        torch.tensor(args[2][None]).float(),
    )
    assert np.all(std1 >= 0.9 * sigma_y.detach().numpy().min())
    with pytest.raises(ValueError, match="map_window"):
        model.predict(np.zeros(4), np.zeros(5), np.zeros(3))
