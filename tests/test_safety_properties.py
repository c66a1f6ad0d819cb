"""Property: whatever goes in (NaN, inf, extremes, exceptions), the decision is finite and in [0, u_max]."""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from models.safety import (
    FallbackPolicy,
    Level,
    Mode,
    QualityVerdict,
    Reading,
    Reason,
    ReasonCode,
    SafetyConfig,
    SessionSafety,
    SessionSafetyState,
    SolverTimeout,
    supervise,
)
from tests.safety_helpers import FakeControlResult

# Hypothesis' own float strategy already favours NaN, infinities, signed zeros and extremes; the
# sampled values make sure the boundaries of the caps are hit often.
any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 1e308, -1e308, 5e-324, 60.0, 100.0, 100.0000001]),
)
positive = st.floats(1e-3, 1e6)


@st.composite
def configs(draw) -> SafetyConfig:
    return SafetyConfig.for_session(
        weight_kg=draw(positive),
        u_max_ml_min=draw(positive),
        absolute_u_max_ml_min=draw(positive),
        sample_interval_s=draw(st.sampled_from([0.5, 6.0, 60.0])),
        floor_mmhg=draw(st.floats(-1e4, 1e4)),
        max_step_increase_ml_min=draw(positive),
        volume_cap_ml_per_kg=draw(positive),
        volume_period_min=draw(st.sampled_from([0.1, 60.0, 240.0])),
        policy=draw(st.sampled_from(list(FallbackPolicy))),
        safe_rate_ml_min=draw(st.floats(0.0, 1e6)),
    )


def _prediction(args: tuple[float, int, float]) -> np.ndarray:
    base, where, odd = args
    values = np.full(20, base)
    values[where % 20] = odd
    return values


arrays = st.one_of(st.none(), st.tuples(any_float, st.integers(0, 19), any_float).map(_prediction))
results = st.builds(
    FakeControlResult,
    rate_ml_min=any_float,
    lower_mmhg=arrays,
    mean_mmhg=arrays,
    solver_status=st.sampled_from(["optimal", "iteration_limit", "constraint_unmet", "failed", ""]),
)
outcomes = st.one_of(
    results,
    st.none(),
    st.sampled_from([SolverTimeout("t"), TimeoutError(), RuntimeError("boom"), ValueError(), MemoryError()]),
)
_REASONS = [Reason(code, Level.WARNING, code.value) for code in ReasonCode]
flags = st.lists(st.sampled_from(_REASONS), max_size=3).map(tuple)
verdicts = st.builds(
    QualityVerdict,
    seq=st.integers(-(2**63), 2**63),
    usable=st.booleans(),
    flags=flags,
    run_controller=st.booleans(),
    anchor_s=any_float,
    valid_until_s=any_float,
    map_mmhg=any_float,
)


@st.composite
def states(draw) -> SessionSafetyState:
    state = SessionSafetyState(mode=draw(st.sampled_from(list(Mode))))
    state.last_enacted_rate_ml_min = draw(st.one_of(st.none(), any_float))
    if draw(st.booleans()):
        state.ledger.add(draw(any_float), draw(any_float), draw(any_float))
    return state


def assert_bounded(decision, cfg: SafetyConfig) -> None:
    rate = decision.rate_ml_min
    assert isinstance(rate, float) and math.isfinite(rate)
    assert 0.0 <= rate <= cfg.caps.u_max_ml_min
    assert rate <= cfg.caps.session_max_ml_min
    assert math.isfinite(decision.valid_until_s) and math.isfinite(decision.issued_s)
    suggested = decision.suggested_rate_ml_min
    assert suggested is None or math.isfinite(suggested)
    if not decision.fallback:
        assert suggested is not None and rate <= max(suggested, 0.0)  # caps never raise a rate
    json.dumps(decision.to_dict(), allow_nan=False)


@settings(max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))
@given(outcome=outcomes, verdict=verdicts, cfg=configs(), state=states(), now_s=any_float)
def test_supervisor_output_is_finite_and_within_u_max(outcome, verdict, cfg, state, now_s) -> None:
    assert_bounded(supervise(outcome, verdict, cfg, state, now_s=now_s), cfg)


readings = st.lists(
    st.tuples(any_float, any_float, any_float, outcomes),  # time step, MAP, delivered rate, outcome
    min_size=1,
    max_size=25,
)


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(cfg=configs(), sequence=readings, mode=st.sampled_from(list(Mode)))
def test_session_path_stays_bounded_over_random_streams(cfg, sequence, mode) -> None:
    safety = SessionSafety(cfg, mode=mode)
    t = 1.0e9
    for seq, (step, value, rate, outcome) in enumerate(sequence):
        t = t + step if math.isfinite(step) else t
        verdict = safety.observe(Reading(seq, t, value, rate), now_s=t)
        assert_bounded(safety.decide(outcome, verdict, now_s=t), cfg)
        window = safety.encoder_window()
        assert np.all(np.isfinite(window.map_window)) and np.all(np.isfinite(window.infusion_window))
        stale = safety.check_stale(t + 3 * cfg.quality.sample_interval_s)
        if stale is not None:
            assert_bounded(stale, cfg)
            assert not stale.fresh
