"""BNSSM networks, the Bayes-by-backprop KL and the virtual patient generator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.ssm.bnssm import BNSSM, BayesianLinear, VirtualPatientGenerator

torch.set_num_threads(1)  # tiny networks: threads only add contention on the shared 2-core machine


@pytest.fixture
def model() -> BNSSM:
    torch.manual_seed(0)
    m = BNSSM(window=5, latent_dim=3, hidden=8, prior_sigma=0.1)
    m.set_normalisation(75.0, 12.0)
    with torch.no_grad():  # a visible posterior spread so that patients differ measurably
        for layer in m.transition_net.layers:
            layer.weight_rho.fill_(-3.0)
            layer.bias_rho.fill_(-3.0)
    return m


def test_shapes_and_gradients_of_every_network(model: BNSSM) -> None:
    map_w, inf_w = torch.randn(4, 5) * 10 + 70, torch.rand(4, 5) * 100
    x = model.encode(map_w, inf_w)
    assert x.shape == (4, 3)
    weights = model.transition_net.sample_weights(6, torch.Generator().manual_seed(0))
    x6 = model.transition(x.expand(6, -1, -1), torch.full((6, 4), 30.0), weights)
    assert x6.shape == (6, 4, 3)
    y = model.decode(x6)
    assert y.shape == (6, 4)
    assert model.transition(x, torch.full((4,), 30.0)).shape == (4, 3)
    ((y - 70.0) ** 2).mean().add(1e-3 * model.kl()).backward()
    for name, p in model.named_parameters():
        if name == "log_obs_std":  # the likelihood's std: reached through the rollout loss (test_training)
            continue
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"


def test_closed_form_kl_matches_a_monte_carlo_estimate() -> None:
    torch.manual_seed(1)
    layer = BayesianLinear(3, 2)
    with torch.no_grad():
        layer.weight_rho.fill_(-2.0)
        layer.bias_rho.fill_(-2.0)
    prior = 0.3
    w, b = layer.sample(20000, torch.Generator().manual_seed(2))
    ws, bs = layer.sigmas()

    def log_normal(x: torch.Tensor, mu: torch.Tensor | float, s: torch.Tensor | float) -> torch.Tensor:
        s = torch.as_tensor(s)
        return -0.5 * ((x - mu) / s) ** 2 - torch.log(s) - 0.5 * np.log(2 * np.pi)

    mc = (log_normal(w, layer.weight_mu, ws) - log_normal(w, 0.0, prior)).sum((1, 2)).mean()
    mc = mc + (log_normal(b, layer.bias_mu, bs) - log_normal(b, 0.0, prior)).sum(1).mean()
    assert float(layer.kl_to_prior(prior)) == pytest.approx(float(mc), rel=0.05)


def test_kl_is_zero_when_the_posterior_is_the_prior() -> None:
    layer = BayesianLinear(2, 2)
    prior = float(torch.nn.functional.softplus(torch.tensor(-1.0)))
    with torch.no_grad():
        for p in (layer.weight_mu, layer.bias_mu):
            p.zero_()
        for p in (layer.weight_rho, layer.bias_rho):
            p.fill_(-1.0)
    assert float(layer.kl_to_prior(prior)) == pytest.approx(0.0, abs=1e-5)


def _run(patient, window_map, window_inf, rates):
    patient.reset(window_map, window_inf)
    return np.array([patient.step(r) for r in rates])


def test_patients_from_different_draws_differ_and_a_seed_reproduces_them(model: BNSSM) -> None:
    vpg = VirtualPatientGenerator(model)
    window_map, window_inf, rates = np.full(5, 60.0), np.zeros(5), np.full(100, 50.0)
    a, b = vpg.draw(2, seed=7)
    again = vpg.draw(2, seed=7)
    ya, yb = _run(a, window_map, window_inf, rates), _run(b, window_map, window_inf, rates)
    assert np.max(np.abs(ya - yb)) > 1e-3
    np.testing.assert_array_equal(ya, _run(again[0], window_map, window_inf, rates))
    np.testing.assert_array_equal(yb, _run(again[1], window_map, window_inf, rates))
    assert not np.array_equal(ya, _run(vpg.draw(1, seed=8)[0], window_map, window_inf, rates))


def test_nominal_patient_matches_the_torch_model_with_posterior_means(model: BNSSM) -> None:
    patient = VirtualPatientGenerator(model).nominal()
    window_map, window_inf = np.linspace(60, 70, 5), np.full(5, 20.0)
    y0 = patient.reset(window_map, window_inf)
    with torch.no_grad():
        x = model.encode(torch.tensor(window_map[None]).float(), torch.tensor(window_inf[None]).float())
        assert y0 == pytest.approx(float(model.decode(x)[0]), abs=1e-3)
        ys = model.rollout(x, torch.full((1, 10), 35.0))[0].numpy()
    np.testing.assert_allclose([patient.step(35.0) for _ in range(10)], ys, atol=1e-3)


def test_state_is_settable_and_map_gradient_matches_finite_differences(model: BNSSM) -> None:
    patient = VirtualPatientGenerator(model).draw(1, seed=0)[0]
    patient.reset(np.full(5, 65.0), np.zeros(5))
    state = patient.state
    grad = patient.map_gradient(state)
    eps = 1e-6
    numeric = [
        (patient.map_of(state + eps * e) - patient.map_of(state - eps * e)) / (2 * eps)
        for e in np.eye(state.size)
    ]
    np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-8)
    shifted = state - 0.5 * grad / np.dot(grad, grad)  # first-order: lowers MAP by ~0.5 mmHg
    patient.state = shifted
    assert patient.map_of(patient.state) < patient.map_of(state)
    with pytest.raises(ValueError):
        patient.state = np.full(state.size, np.nan)
    with pytest.raises(ValueError):
        patient.step(float("inf"))


@pytest.mark.xfail(
    strict=True,
    reason=(
        "known defect of bnssm-2.0.0 (issue 10 closing note, docs/models.md 'Why the misses'): the ELBO "
        "posterior is trained on 5-min rollouts and some single weight draws are unstable over 150 min "
        "(draw 1 falls to 13.6 mmHg with no fluid); remove this marker when the posterior is stable. "
        "Closed-loop reports draw from the screened population instead (tests/test_virtual_population.py)"
    ),
)
def test_shipped_vpg_stays_physiological_for_rates_from_0_to_100() -> None:
    from models.physiology.cohort import make_sheep_cohort
    from models.ssm.checkpoints import load_bnssm

    bnssm, _ = load_bnssm()
    cohort = make_sheep_cohort()
    record = cohort.subject(cohort.split["held_out"][0])
    k = 300  # 30 min: after the first bleed, before resuscitation
    window_map = record.map_mmhg[k - bnssm.window + 1 : k + 1]
    window_inf = record.infusion_ml_min[k - bnssm.window : k]
    for patient in VirtualPatientGenerator(bnssm).draw(5, seed=3):
        for rate in (0.0, 25.0, 50.0, 100.0):
            ys = _run(patient, window_map, window_inf, np.full(1500, rate))
            assert np.all((ys >= 20.0) & (ys <= 200.0)), (patient.draw_index, rate, ys.min(), ys.max())
