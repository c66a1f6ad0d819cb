"""Behaviour of sRBF-MPC, sQ-MPC and Q-MPC: bounds, the chance constraint, fallbacks, warm start."""

from __future__ import annotations

import itertools
import json
import threading
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from models.control import ControllerConfig, ControlResult, make_controller
from models.control import mpc as mpc_module
from models.control.baseline import FiniteDifferenceSRBF
from models.control.network import NumpyUVAESSM
from models.control.problem import rbf_basis
from models.control.uncertainty import monte_carlo_moments, unscented_moments
from tests.control_helpers import monotone_model, random_model, window

KINDS = ["srbf", "sq", "q"]
CFG = ControllerConfig(cost_mode="paper")  # the paper's problem; tracking mode: tests/test_offset_free.py


@pytest.fixture(scope="module")
def plant_model():  # type: ignore[no-untyped-def]
    return monotone_model()


def _check_result(result: ControlResult, cfg: ControllerConfig = CFG) -> None:
    assert np.isfinite(result.rate_ml_min)
    assert 0.0 <= result.rate_ml_min <= cfg.u_max_ml_min
    assert result.planned_ml_min.shape == (cfg.horizon,)
    assert np.all(np.isfinite(result.planned_ml_min))
    assert np.all((result.planned_ml_min >= 0.0) & (result.planned_ml_min <= cfg.u_max_ml_min))
    assert result.rate_ml_min == result.planned_ml_min[0]
    for arr in (result.mean_mmhg, result.sigma_mmhg, result.lower_mmhg, result.margin_mmhg):
        assert arr.shape == (cfg.horizon,)
    json.dumps(result.to_dict(), allow_nan=False)


# ---- property: always an answer, always finite and inside [0, u_max] --------------------------------
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from(KINDS),
    model_seed=st.integers(0, 3),
    data_seed=st.integers(0, 10_000),
    level=st.floats(10.0, 200.0),
    rate=st.floats(0.0, 100.0),
    previous=st.one_of(st.floats(-50.0, 300.0), st.just(float("nan")), st.just(float("inf"))),
    spike=st.booleans(),
)
def test_rates_are_finite_and_within_bounds_for_random_windows(
    kind: str, model_seed: int, data_seed: int, level: float, rate: float, previous: float, spike: bool
) -> None:
    rng = np.random.default_rng(data_seed)
    y, u = window(level, rate, rng, noise_mmhg=3.0)
    if spike:  # flush artefact: one reading far off
        y[rng.integers(0, 20)] = 300.0
    for model in (random_model(model_seed), monotone_model(seed=model_seed)):
        controller = make_controller(kind, model)
        for _ in range(2):  # cold, then warm
            result = controller.solve(y, u, previous)
            _check_result(result)
            assert result.constraint_enforced is (kind != "q")


@pytest.fixture(scope="module")
def cohort_records():  # type: ignore[no-untyped-def]
    from models.physiology.cohort import make_sheep_cohort

    return make_sheep_cohort().subjects


@pytest.fixture(scope="module")
def shipped_model():  # type: ignore[no-untyped-def]
    from models.ssm.checkpoints import load_uvae_ssm

    return load_uvae_ssm()[0]


@settings(
    max_examples=8,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    kind=st.sampled_from(KINDS),
    subject=st.integers(0, 15),
    step=st.integers(20, 1800),
    steps=st.integers(1, 4),
)
def test_rates_are_finite_and_within_bounds_on_cohort_windows(
    cohort_records, shipped_model, kind: str, subject: int, step: int, steps: int
) -> None:  # type: ignore[no-untyped-def]
    """Realistic windows (hemorrhage, artefacts, clinician infusions) through the shipped checkpoint."""
    record = cohort_records[subject]
    controller = make_controller(kind, shipped_model)
    for k in range(step, min(step + steps, record.map_mmhg.shape[0])):
        y, u = record.map_mmhg[k - 19 : k + 1], record.infusion_ml_min[k - 20 : k]
        result = controller.solve(y, u, float(record.infusion_ml_min[k - 1]))
        _check_result(result)
        assert result.solver_status in ("optimal", "constraint_unmet", "iteration_limit", "solver_error")


def test_the_controllers_infuse_when_map_is_low_and_stop_when_high(plant_model) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    for kind in KINDS:
        low = make_controller(kind, plant_model, CFG).solve(*window(50.0, 20.0, rng), 20.0)
        high = make_controller(kind, plant_model, CFG).solve(*window(100.0, 20.0, rng), 20.0)
        assert low.rate_ml_min > 20.0, kind
        assert high.rate_ml_min < 1.0 and "u_min" in high.bound, kind


def test_map_predicted_above_target_weighs_more_than_below(plant_model) -> None:  # type: ignore[no-untyped-def]
    """Tracking mode: fluid cannot be taken back, so a plan that predicts MAP above the target is cut back
    harder with the asymmetric weight; a plan that stays below the target is left as it was."""
    symmetric = ControllerConfig(above_target_weight=1.0)
    asymmetric = ControllerConfig()  # the default weight, 5
    assert asymmetric.above_target_weight > 1.0
    for level in (81.0, 83.0):  # above the target with fluid running: the prediction overshoots
        sym = make_controller("srbf", plant_model, symmetric).solve(*window(level, 60.0, np.random.default_rng(0)), 60.0)
        asym = make_controller("srbf", plant_model, asymmetric).solve(
            *window(level, 60.0, np.random.default_rng(0)), 60.0
        )
        assert np.max(sym.mean_mmhg) > symmetric.target_mmhg
        assert asym.rate_ml_min < sym.rate_ml_min - 1.0, level
        assert np.sum(asym.planned_ml_min) < np.sum(sym.planned_ml_min), level
        assert np.max(asym.mean_mmhg) < np.max(sym.mean_mmhg), level
    below = [
        make_controller("srbf", plant_model, cfg).solve(*window(76.0, 30.0, np.random.default_rng(0)), 30.0)
        for cfg in (symmetric, asymmetric)
    ]
    assert np.max(below[0].mean_mmhg) < symmetric.target_mmhg
    np.testing.assert_array_equal(below[0].planned_ml_min, below[1].planned_ml_min)


# ---- the chance constraint --------------------------------------------------------------------------
def test_margins_shrink_as_the_required_confidence_rises(plant_model) -> None:  # type: ignore[no-untyped-def]
    y, u = window(72.0, 30.0, np.random.default_rng(5))
    # Q-MPC ignores the constraint, so its plan is the same at every confidence: only z changes
    margins = []
    for confidence in (0.6, 0.8, 0.9, 0.95, 0.99):
        result = make_controller("q", plant_model, replace(CFG, confidence=confidence)).solve(y, u, 30.0)
        margins.append(result.margin_mmhg)
    for looser, stricter in itertools.pairwise(margins):
        assert np.all(stricter < looser)
    # the chance-constrained controllers answer a stricter requirement with more fluid and a margin >= 0
    for kind in ("srbf", "sq"):
        rates = []
        for confidence in (0.8, 0.95, 0.99):
            result = make_controller(kind, plant_model, replace(CFG, confidence=confidence)).solve(y, u, 30.0)
            _check_result(result)
            if result.constraint_satisfied:
                assert result.min_margin_mmhg >= -0.01
            rates.append(result.rate_ml_min)
        assert rates[0] <= rates[1] + 0.5 <= rates[2] + 1.0, (kind, rates)
        assert rates[2] > rates[0] + 1.0, (kind, rates)


def test_the_chance_constraint_holds_where_q_mpc_breaks_it(plant_model) -> None:  # type: ignore[no-untyped-def]
    y, u = window(72.4, 25.0, np.random.default_rng(11))
    q = make_controller("q", plant_model, CFG).solve(y, u, 25.0)
    assert q.min_margin_mmhg < 0.0  # the tracking optimum alone dips below the 95 % floor
    for kind in ("srbf", "sq"):
        result = make_controller(kind, plant_model, CFG).solve(y, u, 25.0)
        assert result.constraint_satisfied and result.solver_status == "optimal", result.solver_message
        assert result.min_margin_mmhg >= -0.01
        assert "chance_constraint" in result.bound
        assert result.rate_ml_min > q.rate_ml_min


def _shortfall(margin: np.ndarray) -> float:
    return float(np.sum(np.maximum(0.0, -margin)))


def test_infeasible_floor_returns_best_effort_rate_with_flag(plant_model) -> None:  # type: ignore[no-untyped-def]
    cfg = replace(CFG, floor_mmhg=140.0)
    y, u = window(55.0, 20.0, np.random.default_rng(2))
    model = NumpyUVAESSM(plant_model)
    mu_x, std_x = model.encode(y, u)
    for kind in ("srbf", "sq"):
        result = make_controller(kind, plant_model, cfg).solve(y, u, 20.0)
        _check_result(result, cfg)
        assert not result.constraint_satisfied
        assert result.solver_status == "constraint_unmet"
        assert "chance_constraint" in result.bound and "u_max" in result.bound
        assert result.rate_ml_min == pytest.approx(cfg.u_max_ml_min)  # fluid raises MAP in this model
        # best effort (shared slack = worst violation first): no constant plan gets closer to the floor
        for level in (0.0, 50.0, 100.0):
            m = unscented_moments(model, mu_x, std_x, np.full(cfg.horizon, level), with_jacobian=False)
            worst = float(np.min(m.mean_mmhg - cfg.z * m.sigma_mmhg - cfg.floor_mmhg))
            assert result.min_margin_mmhg >= worst - 0.05


def _held_out_window(shipped_model, minute: float):  # type: ignore[no-untyped-def]
    """The controller's full history at ``minute`` of a held-out cohort subject (hemorrhage, no fluid yet)."""
    from models.physiology.cohort import make_sheep_cohort

    record = make_sheep_cohort().in_split("held_out")[0]
    k, n = round(minute / 0.1), make_controller("srbf", shipped_model).history_length
    return (
        record.map_mmhg[k - n + 1 : k + 1],
        record.infusion_ml_min[k - n : k],
        float(record.infusion_ml_min[k - 1]),
    )


def test_an_unreachable_floor_is_answered_at_the_kkt_corner_as_the_full_solve_answers(shipped_model) -> None:  # type: ignore[no-untyped-def]
    # MAP ~47 mmHg, the 60 mmHg floor out of reach even at u_max (the sickest patient): the constant
    # u_max plan is checked for optimality (KKT) instead of SLSQP stalling at the degenerate corner,
    # and it must be the plan the full solve ends with.
    y, u, prev = _held_out_window(shipped_model, 30.0)
    for per_step in (False, True):
        cfg = ControllerConfig(per_step_slack=per_step)
        for kind in ("srbf", "sq"):
            corner = make_controller(kind, shipped_model, cfg).solve(y, u, prev)
            _check_result(corner, cfg)
            assert "KKT" in corner.solver_message and corner.iterations == 0
            assert corner.solver_status == "constraint_unmet" and "u_max" in corner.bound
            full = make_controller(kind, shipped_model, cfg)
            full._warm_u = np.full(cfg.horizon, 50.0)  # a warm start: the corner is not tried first
            solved = full.solve(y, u, prev)
            assert "KKT" not in solved.solver_message
            if per_step:
                # SLSQP stops short of the corner here (u0 88 ml/min): the corner is no worse at any step
                assert np.all(corner.margin_mmhg >= solved.margin_mmhg - 1e-6)
            else:
                np.testing.assert_allclose(corner.planned_ml_min, solved.planned_ml_min, atol=1e-3)
                assert corner.min_margin_mmhg == pytest.approx(solved.min_margin_mmhg, abs=1e-3)


def test_a_corner_that_is_not_optimal_is_solved(plant_model) -> None:  # type: ignore[no-untyped-def]
    # MAP just under the floor, paper mode (R u^2 on the rate): less than u_max is cheaper later in the
    # plan, so the u_max corner fails its optimality check and SLSQP solves.
    y, u = window(58.0, 20.0, np.random.default_rng(3))
    result = make_controller("srbf", plant_model, CFG).solve(y, u, 20.0)
    assert "KKT" not in result.solver_message and result.iterations > 0
    assert float(np.min(result.planned_ml_min)) < CFG.u_max_ml_min - 1.0


def test_per_step_slack_does_not_let_one_step_relax_the_others(plant_model) -> None:  # type: ignore[no-untyped-def]
    # early steps cannot be rescued (MAP 66 now, 95 % floor needs ~71): the shared slack relaxes the
    # whole horizon by the first step's shortfall, per-step slacks keep the later steps at the floor
    y, u = window(66.0, 20.0, np.random.default_rng(1))
    for kind in ("srbf", "sq"):
        shared = make_controller(kind, plant_model, CFG).solve(y, u, 20.0)
        per_step = make_controller(kind, plant_model, replace(CFG, per_step_slack=True)).solve(y, u, 20.0)
        _check_result(per_step)
        assert per_step.solver_status == "constraint_unmet" and not per_step.constraint_satisfied
        assert _shortfall(per_step.margin_mmhg) < _shortfall(shared.margin_mmhg) - 1.0
        assert float(np.min(per_step.margin_mmhg[10:])) > float(np.min(shared.margin_mmhg[10:]))


# ---- uncertainty propagation ------------------------------------------------------------------------
def test_sigma_points_agree_with_monte_carlo(plant_model) -> None:  # type: ignore[no-untyped-def]
    model = NumpyUVAESSM(plant_model)
    rng = np.random.default_rng(4)
    worst_ref, worst_t50 = 0.0, 0.0
    for level, rate in ((50.0, 0.0), (65.0, 60.0), (85.0, 100.0)):
        y, u = window(level, rate, rng)
        mu_x, std_x = model.encode(y, u)
        plan = rng.uniform(0.0, 100.0, 20)
        ut = unscented_moments(model, mu_x, std_x, plan, with_jacobian=False)
        ref_mean, ref_sigma = monte_carlo_moments(model, mu_x, std_x, plan, n_draws=4000, seed=1)
        worst_ref = max(worst_ref, float(np.max(np.abs(ut.sigma_mmhg - ref_sigma) / ref_sigma)))
        np.testing.assert_allclose(
            ut.mean_mmhg, ref_mean, atol=4.0 * float(np.max(ref_sigma)) / np.sqrt(4000)
        )
        for seed in range(5):  # the paper's T = 50: agreement within its own sampling error
            mc_mean, mc_sigma = monte_carlo_moments(model, mu_x, std_x, plan, n_draws=50, seed=seed)
            worst_t50 = max(worst_t50, float(np.max(np.abs(ut.sigma_mmhg - mc_sigma) / mc_sigma)))
            assert np.all(np.abs(ut.mean_mmhg - mc_mean) < 4.0 * mc_sigma / np.sqrt(50))
    assert worst_ref < 0.03  # the transform itself: within 3 % of a 4000-draw reference
    assert worst_t50 < 0.3  # T = 50 std estimates scatter ~10 % (1 / sqrt(2 T)) around the truth


def test_numpy_model_matches_the_torch_model() -> None:
    torch_model = random_model(seed=1)
    model = NumpyUVAESSM(torch_model)
    rng = np.random.default_rng(0)
    y, u = window(70.0, 40.0, rng)
    plan = rng.uniform(0.0, 100.0, 20)
    mu_x, std_x = model.encode(y, u)
    with torch.no_grad():
        t_mu, t_std = torch_model.encode(
            torch.tensor(y[None], dtype=torch.float32), torch.tensor(u[None], dtype=torch.float32)
        )
        t_mean, t_sigma = torch_model.double().rollout(torch.tensor(mu_x[None]), torch.tensor(plan[None]))
    np.testing.assert_allclose(mu_x, t_mu.numpy()[0], atol=1e-5)
    np.testing.assert_allclose(std_x, t_std.numpy()[0], rtol=1e-5)
    roll = model.rollout(mu_x, plan, with_jacobian=False)
    np.testing.assert_allclose(roll.mu_mmhg[0], t_mean.numpy()[0], atol=1e-9)
    np.testing.assert_allclose(roll.sigma_mmhg[0], t_sigma.numpy()[0], atol=1e-9)


def test_sigma_is_propagated_not_constant(plant_model) -> None:  # type: ignore[no-untyped-def]
    result = make_controller("srbf", plant_model, CFG).solve(
        *window(60.0, 20.0, np.random.default_rng(0)), 20.0
    )
    assert np.ptp(result.sigma_mmhg) > 0.05
    low = make_controller("srbf", plant_model, CFG).solve(*window(48.0, 20.0, np.random.default_rng(0)), 20.0)
    assert low.sigma_mmhg[0] > result.sigma_mmhg[0]  # this model is less certain at lower MAP


# ---- warm start, solver agreement ------------------------------------------------------------------
def _closed_loop_windows(plant_model, n_steps: int) -> list[tuple[np.ndarray, np.ndarray, float]]:  # type: ignore[no-untyped-def]
    """Consecutive windows of the monotone model driven by a fixed titration (MAP 55 -> ~70)."""
    model = NumpyUVAESSM(plant_model)
    y = list(55.0 + np.random.default_rng(0).normal(0.0, 0.5, 20))
    u = [40.0] * 20
    out = []
    for _ in range(n_steps):
        out.append((np.array(y[-20:]), np.array(u[-20:]), u[-1]))
        mu_x, _ = model.encode(np.array(y[-20:]), np.array(u[-20:]))
        y.append(float(model.rollout(mu_x, np.array([60.0]), with_jacobian=False).mu_mmhg[0, 0]))
        u.append(60.0)
    return out


def test_warm_start_does_not_raise_iterations(plant_model) -> None:  # type: ignore[no-untyped-def]
    steps = _closed_loop_windows(plant_model, 12)
    for kind in KINDS:
        warm = make_controller(kind, plant_model, CFG)
        cold = make_controller(kind, plant_model, CFG)
        warm_iters, cold_iters = [], []
        for y, u, prev in steps:
            warm_iters.append(warm.solve(y, u, prev).iterations)
            cold.reset()
            cold_iters.append(cold.solve(y, u, prev).iterations)
        assert sum(warm_iters[1:]) <= sum(cold_iters[1:]), (kind, warm_iters, cold_iters)


def test_fast_solver_matches_finite_difference_baseline(plant_model) -> None:  # type: ignore[no-untyped-def]
    y, u = window(66.0, 30.0, np.random.default_rng(7))
    fast = make_controller("srbf", plant_model, CFG).solve(y, u, 30.0)
    slow = FiniteDifferenceSRBF(plant_model).solve(y, u, 30.0)
    assert abs(fast.rate_ml_min - slow.rate_ml_min) < 1.0
    np.testing.assert_allclose(fast.planned_ml_min, slow.planned_ml_min, atol=2.0)
    assert fast.iterations < slow.iterations


# ---- failures never mean no answer ------------------------------------------------------------------
def test_non_finite_window_falls_back_to_a_safe_rate(plant_model) -> None:  # type: ignore[no-untyped-def]
    y, u = window(60.0, 20.0, np.random.default_rng(0))
    y[3] = np.nan
    result = make_controller("srbf", plant_model, CFG).solve(y, u, 35.0)
    _check_result(result)
    assert result.solver_status == "fallback" and "non-finite" in result.solver_message
    assert result.rate_ml_min == 35.0  # no prediction possible: hold the running rate


def test_solver_exception_falls_back_to_best_safe_plan(plant_model, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    def broken(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise RuntimeError("simulated SLSQP failure")

    monkeypatch.setattr(mpc_module, "minimize", broken)
    result = make_controller("srbf", plant_model, CFG).solve(
        *window(50.0, 20.0, np.random.default_rng(0)), 20.0
    )
    _check_result(result)
    assert result.solver_status == "fallback" and "simulated SLSQP failure" in result.solver_message
    assert result.rate_ml_min == 100.0  # of hold / stop / u_max, u_max is the best plan at MAP 50


def test_broken_model_still_answers(plant_model) -> None:  # type: ignore[no-untyped-def]
    model = monotone_model()
    with torch.no_grad():
        model.decoder.layers[0].weight[0, 0] = float("nan")
    result = make_controller("sq", model).solve(*window(60.0, 20.0, np.random.default_rng(0)), 42.0)
    _check_result(result)
    assert result.solver_status == "fallback" and result.rate_ml_min == 42.0
    assert not result.constraint_satisfied


def test_bad_arguments_raise_clear_errors(plant_model) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("pid", plant_model, CFG)
    with pytest.raises(ValueError, match="20 values"):
        make_controller("q", plant_model, CFG).solve(np.zeros(5), np.zeros(20), 0.0)
    with pytest.raises(ValueError, match="confidence"):
        ControllerConfig(confidence=1.0)


# ---- API: model swap, reset, threads ----------------------------------------------------------------
def test_update_model_and_reset(plant_model) -> None:  # type: ignore[no-untyped-def]
    y, u = window(62.0, 20.0, np.random.default_rng(0))
    controller = make_controller("srbf", plant_model, CFG)
    first = controller.solve(y, u, 20.0)
    stronger = monotone_model()
    with torch.no_grad():
        stronger.transition_net.layers[-1].weight[0, 1] *= 3.0  # infusion works 3x better
    controller.update_model(stronger)
    after = controller.solve(y, u, 20.0)
    assert not np.allclose(after.mean_mmhg, first.mean_mmhg)
    controller.reset()
    fresh = make_controller("srbf", stronger, CFG).solve(y, u, 20.0)
    again = controller.solve(y, u, 20.0)
    assert again.iterations == fresh.iterations and again.rate_ml_min == pytest.approx(fresh.rate_ml_min)


def test_concurrent_sessions_give_the_same_answers_as_serial(plant_model) -> None:  # type: ignore[no-untyped-def]
    steps = _closed_loop_windows(plant_model, 6)
    reference = make_controller("srbf", plant_model, CFG)
    serial = [reference.solve(*s).rate_ml_min for s in steps]
    results: dict[int, list[float]] = {}

    def run(i: int) -> None:
        c = make_controller("srbf", plant_model, CFG)
        results[i] = [c.solve(*s).rate_ml_min for s in steps]

    threads = [threading.Thread(target=run, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(3):
        assert results[i] == serial


def test_rbf_basis_layout() -> None:
    basis = rbf_basis(20, 10, 0.5)
    assert basis.shape == (20, 10)
    peaks = np.argmax(basis, axis=0)
    assert peaks[0] == 0 and peaks[-1] == 19 and np.all(np.diff(peaks) > 0)
    assert basis[0, 0] == 1.0 and basis[1, 0] == pytest.approx(np.exp(-0.25))
