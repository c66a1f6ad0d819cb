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

# Hypothesis' float strategy already favours NaN, infinities, signed zeros and extremes; the sampled
# values hit the cap boundaries often. Few draws per example keep 10,000 examples quick.
any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 1e308, -1e308, 5e-324, 60.0, 100.0, 100.0000001]),
)


def _configs() -> list[SafetyConfig]:
    """Configs spanning tiny to huge limits (drawn by index: one draw instead of ten)."""
    rng = np.random.default_rng(6)
    out = [
        SafetyConfig.for_session(weight_kg=40.0),
        SafetyConfig.for_session(weight_kg=70.0, u_max_ml_min=250.0),
    ]
    for _ in range(62):
        big = lambda: float(10.0 ** rng.uniform(-3, 6))  # noqa: E731
        out.append(
            SafetyConfig.for_session(
                weight_kg=big(),
                u_max_ml_min=big(),
                absolute_u_max_ml_min=big(),
                sample_interval_s=float(rng.choice([0.5, 6.0, 60.0])),
                floor_mmhg=float(rng.uniform(-1e3, 1e3)),
                max_step_increase_ml_min=big(),
                volume_cap_ml_per_kg=big(),
                volume_period_min=big(),
                policy=list(FallbackPolicy)[int(rng.integers(2))],
                safe_rate_ml_min=big(),
            )
        )
    return out


CONFIGS = _configs()
_PREDICTIONS = [
    None,
    np.full(20, 70.0),
    np.full(20, 50.0),
    np.array([]),
    np.array([70.0] * 19 + [math.nan]),
    np.array([math.inf] * 20),
    np.array([-math.inf, 80.0]),
    np.full(20, 1e308),
    np.full(20, -1e308),
]
_STATUSES = ["optimal", "iteration_limit", "constraint_unmet", "failed", ""]
_RESULT_SHAPES = [
    (lower, mean, status)
    for i, lower in enumerate(_PREDICTIONS)
    for mean in _PREDICTIONS[i % 3 :: 3]
    for status in _STATUSES
]
results = st.builds(
    lambda rate, shape: FakeControlResult(rate, shape[0], shape[1], shape[2]),
    any_float,
    st.sampled_from(_RESULT_SHAPES),
)
outcomes = st.one_of(
    results,
    st.sampled_from(
        [None, SolverTimeout("t"), TimeoutError(), RuntimeError("boom"), ValueError(), MemoryError()]
    ),
)
_REASONS = [Reason(code, Level.WARNING, code.value) for code in ReasonCode]
_FLAG_SETS = [(), *((r,) for r in _REASONS), tuple(_REASONS[:4]), tuple(_REASONS[-3:])]
_VERDICT_SHAPES = [
    (seq, usable, flags, run)
    for seq in (0, 2**63)
    for usable in (True, False)
    for run in (True, False)
    for flags in _FLAG_SETS
]
verdicts = st.builds(
    lambda shape, anchor, until, value: QualityVerdict(
        shape[0], shape[1], shape[2], shape[3], anchor, until, value
    ),
    st.sampled_from(_VERDICT_SHAPES),
    st.floats(),
    st.floats(),
    st.floats(),
)


def _state(
    mode_and_ledger: tuple[Mode, tuple[float, float, float] | None], last: float
) -> SessionSafetyState:
    mode, interval = mode_and_ledger
    state = SessionSafetyState(mode=mode, last_enacted_rate_ml_min=None if math.isnan(last) else last)
    if interval is not None:
        state.ledger.add(*interval)
    return state


_LEDGERS = [None, (0.0, 3600.0, 100.0), (-math.inf, math.inf, 1e308), (1e9, 1e9 + 60.0, math.nan)]
states = st.builds(_state, st.sampled_from([(m, ledger) for m in Mode for ledger in _LEDGERS]), st.floats())
configs = st.sampled_from(CONFIGS)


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
@given(outcome=outcomes, verdict=verdicts, cfg=configs, state=states, now_s=st.floats())
def test_supervisor_output_is_finite_and_within_u_max(outcome, verdict, cfg, state, now_s) -> None:
    assert_bounded(supervise(outcome, verdict, cfg, state, now_s=now_s), cfg)


readings = st.lists(
    st.tuples(any_float, any_float, any_float, outcomes),  # time step, MAP, delivered rate, outcome
    min_size=1,
    max_size=25,
)


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(cfg=configs, sequence=readings, mode=st.sampled_from(list(Mode)))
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
