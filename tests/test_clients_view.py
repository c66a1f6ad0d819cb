"""What the bedside program shows for a recommendation (plain line and live table)."""

from __future__ import annotations

from typing import Any

from rich.console import Console

from clients.bedside.types import IngestResult, Recommendation, Session
from clients.bedside.view import LiveView, Row, band_text, plain_line, reasons_text


def _rec(**overrides: Any) -> Recommendation:
    data: dict[str, Any] = {
        "id": "rec_1", "session_id": "ses_1", "after_seq": 41, "rate_ml_min": 35.2, "controller_rate_ml_min": 47.0,
        "controller": "sRBF-MPC", "mode": "advisory", "model_version": "uvae-ssm-1.0.0+abc",
        "created_at": "2026-12-13T09:00:00Z", "reading_time": "2026-12-13T09:00:00Z",
        "valid_until": "2026-12-13T09:00:12Z", "stale": False, "fallback": False, "fallback_reason": None,
        "min_margin_mmhg": 3.1, "constraint_enforced": True, "constraint_satisfied": True,
        "solver": {"status": "optimal", "message": "", "iterations": 14, "solve_ms": 12.5},
        "horizon": [
            {"step": 1, "time_offset_min": 0.1, "planned_rate_ml_min": 35.2, "predicted_map_mean_mmhg": 70.0,
             "predicted_map_sigma_mmhg": 2.0, "lower_bound_mmhg": 66.7, "margin_mmhg": 6.7},
            {"step": 2, "time_offset_min": 0.2, "planned_rate_ml_min": 35.2, "predicted_map_mean_mmhg": 69.0,
             "predicted_map_sigma_mmhg": 3.0, "lower_bound_mmhg": 64.1, "margin_mmhg": 4.1},
        ],
        "reasons": [{"code": "chance_constraint", "level": "info", "message": "the floor bound"}],
        "caps_bound": [{"code": "max_rate_change", "limit_ml_min": 25.0, "before_ml_min": 47.0,
                        "after_ml_min": 35.2, "message": "step limit"}],
        "quality_flags": [],
    }  # fmt: skip
    data.update(overrides)
    return Recommendation.from_json(data)


def _result(last_seq: int, status: str, needed: int, rec: Recommendation | None) -> IngestResult:
    return IngestResult(
        accepted=1, duplicates=0, last_seq=last_seq, status=status, readings_needed=needed, readings=[],
        recommendation=rec,
    )  # fmt: skip


def _session() -> Session:
    return Session.from_json({
        "id": "ses_1", "patient_label": "bed 4", "weight_kg": 40.0, "controller": "srbf", "target_map_mmhg": 80.0,
        "floor_map_mmhg": 60.0, "confidence": 0.95, "u_max_ml_min": 100.0, "sample_interval_s": 6.0,
        "mode": "advisory", "status": "open", "model_version": "uvae-ssm-1.0.0+abc", "last_seq": 41,
        "readings_count": 42, "created_at": "2026-12-13T08:00:00Z", "updated_at": None, "closed_at": None,
    })  # fmt: skip


def test_band_is_the_first_step_two_sigma_and_the_lowest_bound() -> None:
    assert band_text(_rec()) == "66.0-74.0 (low 64.1)"
    assert band_text(_rec(horizon=[])) == "-"


def test_reasons_list_controller_bounds_caps_and_fallback() -> None:
    assert reasons_text(_rec()) == "chance_constraint, max_rate_change"
    fallback = _rec(fallback=True, fallback_reason="solver_timeout", reasons=[], caps_bound=[])
    assert reasons_text(fallback) == "FALLBACK:solver_timeout"


def test_plain_line_shows_rate_margin_band_model_and_alarms() -> None:
    result = _result(41, "ok", 0, _rec())
    line = plain_line(Row(41, 4.1, 68.2, 30.0, result, 35.2), [])
    for expected in ("seq    41", "MAP   68.2", "rate   35.2 ml/min", "controller 47.0", "min margin 3.1",
                     "band 66.0-74.0", "uvae-ssm-1.0.0+abc", "enacted 35.2", "alarms: none"):  # fmt: skip
        assert expected in line, (expected, line)
    warming = plain_line(Row(3, 0.3, 90.0, 0.0, _result(3, "warming_up", 17, None), None), [])
    assert "warming up: 17 more readings needed" in warming


def test_live_view_renders_rows_and_alarms() -> None:
    from clients.bedside.types import Alarm

    alarm = Alarm.from_json({
        "id": "alm_1", "session_id": "ses_1", "type": "map_below_floor", "level": "urgent",
        "message": "MAP 55 below 60", "after_seq": 41, "created_at": "2026-12-13T09:00:00Z",
        "acknowledged_by": None, "acknowledged_at": None, "silenced_until": None, "active": True,
    })  # fmt: skip
    view = LiveView(_session())
    view.add(Row(41, 4.1, 55.0, 30.0, _result(41, "ok", 0, _rec()), None), [alarm])
    console = Console(width=200, record=True)
    console.print(view.render())
    text = console.export_text()
    assert "bed 4" in text and "35.2" in text and "map_below_floor [urgent]" in text and "alm_1" in text


def test_alarm_summary_groups_repeats_and_puts_urgent_first() -> None:
    from clients.bedside.types import Alarm
    from clients.bedside.view import alarms_text

    def alarm(i: int, kind: str, level: str) -> Alarm:
        return Alarm.from_json({
            "id": f"alm_{i}", "session_id": "ses_1", "type": kind, "level": level, "message": "m",
            "after_seq": i, "created_at": "2026-12-13T09:00:00Z", "acknowledged_by": None,
            "acknowledged_at": None, "silenced_until": None, "active": True,
        })  # fmt: skip

    alarms = [alarm(1, "artefact", "warning"), alarm(2, "predicted_floor_breach", "urgent"),
              alarm(3, "artefact", "warning"), alarm(4, "measured_below_floor", "urgent")]  # fmt: skip
    assert alarms_text(alarms) == (
        "measured_below_floor(urgent), predicted_floor_breach(urgent), artefact(warning) x2"
    )
    assert alarms_text([]) == "none"
