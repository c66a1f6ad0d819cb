"""Exact derivatives of the controller's numpy model and problem against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from models.control.config import ControllerConfig
from models.control.network import NumpyUVAESSM, _expm1_nonpositive, _gemv_rows
from models.control.problem import (
    CostTerms,
    Linearisation,
    evaluate,
    gauss_newton_scaling,
    rbf_basis,
    tracking_cost,
)
from models.control.uncertainty import unscented_moments
from models.ssm.uvae_ssm import UVAESSM
from tests.control_helpers import monotone_model, random_model

HORIZON = 20
FD_STEP = 1e-5  # ml/min; central differences, truncation error ~ step^2


# the tracking mode's weights, with a steady-state rate and a terminal term (both exercise the gradients)
TERMS = CostTerms(r=0.02, u_ref_ml_min=35.0, s=0.02, q_terminal=30.0)

def _model(seed: int, hidden: int, layers: int) -> NumpyUVAESSM:
    torch.manual_seed(seed)
    model = UVAESSM(hidden=hidden, n_hidden_layers=layers)
    with torch.no_grad():
        model.transition_net.layers[-1].weight.mul_(8.0)  # strong, clearly nonlinear dynamics
    return NumpyUVAESSM(model.eval())


def _central_difference(f, u: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """d f(u) / d u by central differences, columns = u's entries."""
    cols = []
    for j in range(u.shape[0]):
        up, um = u.copy(), u.copy()
        up[j] += FD_STEP
        um[j] -= FD_STEP
        cols.append((f(up) - f(um)) / (2.0 * FD_STEP))
    return np.stack(cols, axis=-1)


def _assert_close(exact: np.ndarray, approx: np.ndarray) -> None:
    scale = max(float(np.max(np.abs(approx))), 1e-6)
    assert float(np.max(np.abs(exact - approx))) <= 1e-5 * scale + 1e-9


windows = st.tuples(
    st.integers(0, 10_000),  # data seed
    st.floats(35.0, 110.0),  # MAP level
    st.floats(0.0, 100.0),  # infusion level
)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(windows, st.sampled_from([(4, 1), (8, 2), (12, 3)]), st.integers(0, 3))
def test_rollout_jacobians_match_finite_differences(data, shape, model_seed) -> None:  # type: ignore[no-untyped-def]
    seed, level, rate = data
    hidden, layers = shape
    model = _model(model_seed, hidden, layers)
    rng = np.random.default_rng(seed)
    mu_x, std_x = model.encode(level + rng.normal(0, 3, 20), np.full(20, rate))
    x0 = mu_x[None, :] + std_x[None, :] * rng.standard_normal((3, mu_x.shape[0]))
    u = rng.uniform(0.0, 100.0, HORIZON)
    roll = model.rollout(x0, u, with_jacobian=True)
    assert roll.dmu_du is not None and roll.dsigma_du is not None
    _assert_close(
        roll.dmu_du, _central_difference(lambda v: model.rollout(x0, v, with_jacobian=False).mu_mmhg, u)
    )
    _assert_close(
        roll.dsigma_du, _central_difference(lambda v: model.rollout(x0, v, with_jacobian=False).sigma_mmhg, u)
    )
    # causality: a rate cannot move earlier predictions
    assert np.all(np.triu(roll.dmu_du[0], k=1) == 0.0)


def test_kernel_expm1_matches_libm() -> None:
    """The kernel's vectorisable expm1 reproduces libm's (bit for bit with glibc's FMA build, which the
    solver's unchanged results rest on; within an ulp on any libm)."""
    rng = np.random.default_rng(3)
    x = -np.concatenate(
        (
            rng.exponential(1.0, 20_000),
            rng.uniform(0.0, 45.0, 20_000),
            rng.exponential(1e-3, 2_000),
            [0.0, 1e-300, 1e-17, 0.3465735912322998, 1.0397205352783203, 38.81622314453125, 39.0, 1e3],
        )
    )
    ours = np.array([_expm1_nonpositive(v) for v in x])
    ulp = np.spacing(np.abs(np.expm1(x)))
    assert np.all(np.abs(ours - np.expm1(x)) <= ulp)


@pytest.mark.parametrize("shape", [(8, 48), (48, 48), (48, 6), (6, 48), (48, 2), (10, 5)])
def test_single_row_products_match_blas(shape: tuple[int, int]) -> None:
    """The kernel's single-row layer product (BLAS's summation order, without the call) is ``h @ w``."""
    n_in, n_out = shape
    rng = np.random.default_rng(n_in * 100 + n_out)
    h, w = rng.standard_normal((1, n_in)), rng.standard_normal((n_in, n_out))
    out = np.empty((1, n_out))
    _gemv_rows(h, w, out)
    np.testing.assert_allclose(out, h @ w, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("shape", [(4, 1), (8, 2), (12, 3)])
def test_batched_rollout_rows_match_single_point_rollouts(shape: tuple[int, int]) -> None:
    """The kernel advances all start states together (sigma points, the estimate's fits): each row must be
    the roll-out of its own start state, values and Jacobians, whatever the batch around it."""
    hidden, layers = shape
    model = _model(1, hidden, layers)
    rng = np.random.default_rng(7)
    mu_x, std_x = model.encode(70.0 + rng.normal(0, 3, 20), np.full(20, 30.0))
    x0 = mu_x[None, :] + std_x[None, :] * rng.standard_normal((13, mu_x.shape[0]))
    u = rng.uniform(0.0, 100.0, HORIZON)
    d = rng.uniform(-20.0, 80.0, HORIZON)
    for with_jacobian in (False, True):
        batch = model.rollout(x0, u, with_jacobian=with_jacobian, disturbance_ml_min=d)
        for p in range(x0.shape[0]):
            one = model.rollout(x0[p], u, with_jacobian=with_jacobian, disturbance_ml_min=d)
            np.testing.assert_allclose(batch.mu_mmhg[p], one.mu_mmhg[0], rtol=0.0, atol=1e-9)
            np.testing.assert_allclose(batch.sigma_mmhg[p], one.sigma_mmhg[0], rtol=0.0, atol=1e-9)
            if with_jacobian:
                assert batch.dmu_du is not None and one.dmu_du is not None
                assert batch.dsigma_du is not None and one.dsigma_du is not None
                np.testing.assert_allclose(batch.dmu_du[p], one.dmu_du[0], rtol=0.0, atol=1e-9)
                np.testing.assert_allclose(batch.dsigma_du[p], one.dsigma_du[0], rtol=0.0, atol=1e-9)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(windows, st.integers(0, 3))
def test_unscented_moment_jacobians_match_finite_differences(data, model_seed) -> None:  # type: ignore[no-untyped-def]
    seed, level, rate = data
    model = _model(model_seed, 8, 2)
    rng = np.random.default_rng(seed)
    mu_x, std_x = model.encode(level + rng.normal(0, 3, 20), np.full(20, rate))
    u = rng.uniform(0.0, 100.0, HORIZON)
    m = unscented_moments(model, mu_x, std_x, u, with_jacobian=True)
    assert m.dmean_du is not None and m.dsigma_du is not None

    def moments(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = unscented_moments(model, mu_x, std_x, v, with_jacobian=False)
        return out.mean_mmhg, out.sigma_mmhg

    _assert_close(m.dmean_du, _central_difference(lambda v: moments(v)[0], u))
    _assert_close(m.dsigma_du, _central_difference(lambda v: moments(v)[1], u))


@pytest.mark.parametrize("kind", ["srbf", "sq"])
def test_problem_cost_and_margin_gradients_match_finite_differences(kind: str) -> None:
    cfg = ControllerConfig()
    model = NumpyUVAESSM(monotone_model())
    rng = np.random.default_rng(3)
    mu_x, std_x = model.encode(55.0 + rng.normal(0, 2, 20), np.full(20, 30.0))
    basis = rbf_basis(HORIZON, cfg.n_basis, cfg.epsilon) if kind == "srbf" else np.eye(HORIZON)
    w_ref = np.linalg.pinv(basis) @ np.full(HORIZON, 40.0)
    ref = unscented_moments(model, mu_x, std_x, basis @ w_ref, with_jacobian=True)
    assert ref.dmean_du is not None and ref.dsigma_du is not None and ref.dcentre_du is not None
    lin = Linearisation(
        basis @ w_ref,
        ref.mean_mmhg - ref.centre_mmhg,
        ref.dmean_du - ref.dcentre_du,
        ref.sigma_mmhg,
        ref.dsigma_du,
    )

    def at(w: np.ndarray):  # type: ignore[no-untyped-def]
        roll = model.rollout(mu_x, basis @ w, with_jacobian=True)
        assert roll.dmu_du is not None
        return evaluate(cfg, basis, w, 25.0, roll.mu_mmhg[0], roll.dmu_du[0], lin, TERMS)

    w = w_ref + rng.normal(0.0, 5.0, w_ref.shape)
    ev = at(w)
    assert ev.dmargin_dw is not None
    _assert_close(ev.grad_w, _central_difference(lambda v: np.array(at(v).cost), w))
    _assert_close(ev.dmargin_dw, _central_difference(lambda v: at(v).margin, w))
    # at the reference the linearised margin equals the full propagation's, value and slope
    ev_ref = at(w_ref)
    assert ev_ref.margin is not None and ev_ref.dmargin_dw is not None
    np.testing.assert_allclose(
        ev_ref.margin, ref.mean_mmhg - cfg.z * ref.sigma_mmhg - cfg.floor_mmhg, atol=1e-9
    )
    np.testing.assert_allclose(ev_ref.dmargin_dw, (ref.dmean_du - cfg.z * ref.dsigma_du) @ basis, atol=1e-9)


def test_gauss_newton_scaling_whitens_the_cost_hessian() -> None:
    cfg = ControllerConfig()
    model = NumpyUVAESSM(random_model(seed=2))
    mu_x, std_x = model.encode(np.full(20, 70.0), np.full(20, 10.0))
    basis = rbf_basis(HORIZON, cfg.n_basis, cfg.epsilon)
    m = unscented_moments(model, mu_x, std_x, np.full(HORIZON, 30.0), with_jacobian=True)
    assert m.dmean_du is not None
    scaling = gauss_newton_scaling(cfg, basis, m.dmean_du, TERMS)
    g = m.dmean_du @ basis
    dm = (np.eye(HORIZON) - np.eye(HORIZON, k=-1)) @ basis
    g_end = g[-1:]
    hessian = (
        2.0
        / (cfg.q * HORIZON)
        * (cfg.q * g.T @ g + TERMS.q_terminal * g_end.T @ g_end + TERMS.r * basis.T @ basis + TERMS.s * dm.T @ dm)
    )
    np.testing.assert_allclose(scaling.T @ hessian @ scaling, np.eye(cfg.n_basis), atol=1e-6)


def test_asymmetric_cost_gradient_matches_finite_differences() -> None:
    """MAP above target weighs ``above`` x: the cost and its gradient stay exact on both sides."""
    cfg = ControllerConfig()
    model = NumpyUVAESSM(monotone_model())
    rng = np.random.default_rng(5)
    mu_x, _ = model.encode(55.0 + rng.normal(0, 2, 20), np.full(20, 30.0))
    basis = rbf_basis(HORIZON, cfg.n_basis, cfg.epsilon)
    w = np.linalg.pinv(basis) @ np.full(HORIZON, 40.0)
    centre = model.rollout(mu_x, basis @ w, with_jacobian=False).mu_mmhg[0]
    # a path the prediction crosses at every step: errors of both signs, none near 0
    path = centre + np.where(np.arange(HORIZON) % 2 == 0, 1.5, -1.5)
    symmetric = CostTerms(r=0.02, u_ref_ml_min=35.0, s=0.02, q_terminal=30.0, target_path=path)
    asymmetric = CostTerms(r=0.02, u_ref_ml_min=35.0, s=0.02, q_terminal=30.0, target_path=path, above=3.0)

    def at(v: np.ndarray, terms: CostTerms):  # type: ignore[no-untyped-def]
        roll = model.rollout(mu_x, basis @ v, with_jacobian=True)
        assert roll.dmu_du is not None
        return evaluate(cfg, basis, v, 25.0, roll.mu_mmhg[0], roll.dmu_du[0], None, terms)

    ev = at(w, asymmetric)
    _assert_close(ev.grad_w, _central_difference(lambda v: np.array(at(v, asymmetric).cost), w))
    assert ev.cost == pytest.approx(tracking_cost(cfg, basis @ w, centre, 25.0, asymmetric), rel=1e-12)
    # the steps above the path (odd steps: error +1.5) cost 3 x, the others as before
    error = centre - path
    above = error > 0.0
    extra = 2.0 * cfg.q * np.sum(error[above] ** 2) + 2.0 * 30.0 * error[-1] ** 2 * above[-1]
    assert ev.cost - at(w, symmetric).cost == pytest.approx(extra / (cfg.q * HORIZON), rel=1e-9)
