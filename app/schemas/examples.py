"""OpenAPI examples, defined once and shared by the schemas (``json_schema_extra``) and the routes.

The values are taken from a real run of the service (a 40 kg patient, the paper's defaults, the shipped
UVAE-SSM) so that ids, units, times and messages look exactly like what a client receives.
tests/test_api_openapi.py validates every example against its schema.
"""

from __future__ import annotations

from typing import Any

MODEL_VERSION = "uvae-ssm-2.0.0+39e3c35205bf"
SESSION_ID = "ses_066280e037d9b6ca958fa0"
FINE_TUNED_VERSION = f"{MODEL_VERSION}/{SESSION_ID}/ft1"
RECOMMENDATION_ID = "rec_066280e041b278ede89c9c"
INFUSION_ID = "inf_066280e0422623252c3bea"
JOB_ID = "job_0662818d7c2e04b1f3a95d"
ALARM_ID = "alm_066280e041b503d5c9eaa0"
ADMIN_TOKEN_ID = "tok_066280e036dec3cbad2862"
DEVICE_TOKEN_ID = "tok_066280e043693fcfdf443f"
SHIPPED_MODEL_VERSION_ID = "mv_066280e036ac66872f042e"
FINE_TUNED_MODEL_VERSION_ID = "mv_0662818e1f04a27c5b0e9d"

# The paper's defaults, as the API serves them (FineTuneSchedule() and SafetySettings()).
FINE_TUNE_DEFAULTS: dict[str, Any] = {
    "enabled": True,
    "start_min": 60.0,
    "every_min": 30.0,
    "stop_min": 150.0,
    "window_min": 30.0,
    "epochs": 12,
    "seed": None,
}
SAFETY_DEFAULTS: dict[str, Any] = {
    "max_rate_ml_min": None,
    "max_step_increase_ml_min": 25.0,
    "volume_cap_ml_kg": 40.0,
    "volume_period_min": 60.0,
    "fallback": "hold_last",
    "safe_rate_ml_min": 0.0,
    "rescue_rate_ml_min": None,
    "escalate_after_min": 2.0,
    "clock": "server",
}

SESSION_CREATE_MINIMAL: dict[str, Any] = {"patient_label": "bed 4", "weight_kg": 40.0}
SESSION_CREATE_FULL: dict[str, Any] = {
    "patient_label": "bed 4",
    "weight_kg": 40.0,
    "controller": "srbf",
    "cost_mode": "tracking",
    "target_map_mmhg": 80.0,
    "floor_map_mmhg": 60.0,
    "confidence": 0.95,
    "u_max_ml_min": 100.0,
    "sample_interval_s": 6.0,
    "mode": "advisory",
    "fine_tune": FINE_TUNE_DEFAULTS,
    "safety": SAFETY_DEFAULTS,
}

SESSION: dict[str, Any] = {
    "id": SESSION_ID,
    "patient_label": "bed 4",
    "weight_kg": 40.0,
    "controller": "srbf",
    "cost_mode": "tracking",
    "target_map_mmhg": 80.0,
    "floor_map_mmhg": 60.0,
    "confidence": 0.95,
    "u_max_ml_min": 100.0,
    "sample_interval_s": 6.0,
    "mode": "advisory",
    "status": "open",
    "fine_tune": FINE_TUNE_DEFAULTS,
    "safety": SAFETY_DEFAULTS,
    "model_version": MODEL_VERSION,
    "last_seq": 19,
    "readings_count": 20,
    "first_reading_time": "2026-12-13T09:00:00Z",
    "created_at": "2026-12-13T09:00:00Z",
    "updated_at": "2026-12-13T09:00:00Z",
    "closed_at": None,
}
SESSION_NEW: dict[str, Any] = {
    **SESSION,
    "last_seq": None,
    "readings_count": 0,
    "first_reading_time": None,
    "updated_at": "2026-12-13T09:00:00Z",
}
SESSION_CLOSED: dict[str, Any] = {
    **SESSION,
    "status": "closed",
    "updated_at": "2026-12-13T12:00:06Z",
    "closed_at": "2026-12-13T12:00:06Z",
}
SESSION_CLOSED_LOOP: dict[str, Any] = {**SESSION, "mode": "closed_loop", "updated_at": "2026-12-13T09:02:00Z"}
SESSION_RETARGETED: dict[str, Any] = {
    **SESSION,
    "target_map_mmhg": 75.0,
    "updated_at": "2026-12-13T09:02:00Z",
}

READING: dict[str, Any] = {
    "seq": 19,
    "time": "2026-12-13T09:01:54Z",
    "map_mmhg": 64.3,
    "delivered_rate_ml_min": 0.0,
    "received_at": "2026-12-13T09:01:54Z",
    "quality_flags": [],
    "used_by_model": True,
}
READING_FLAGGED: dict[str, Any] = {
    **READING,
    "seq": 20,
    "time": "2026-12-13T09:02:00Z",
    "map_mmhg": 212.0,
    "delivered_rate_ml_min": 25.0,
    "received_at": "2026-12-13T09:02:00Z",
    "quality_flags": ["implausible_high", "flush_artefact"],
    "used_by_model": False,
}

RECOMMENDATION: dict[str, Any] = {
    "id": RECOMMENDATION_ID,
    "session_id": SESSION_ID,
    "after_seq": 19,
    "rate_ml_min": 25.0,
    "controller_rate_ml_min": 100.0,
    "controller": "sRBF-MPC",
    "mode": "advisory",
    "model_version": MODEL_VERSION,
    "created_at": "2026-12-13T09:01:54Z",
    "reading_time": "2026-12-13T09:01:54Z",
    "valid_until": "2026-12-13T09:02:06Z",
    "stale": False,
    "fallback": False,
    "fallback_reason": None,
    "min_margin_mmhg": -2.57,
    "constraint_enforced": True,
    "constraint_satisfied": False,
    "solver": {
        "status": "constraint_unmet",
        "message": "Optimization terminated successfully; the 95% floor cannot be met (min margin -2.57 mmHg)",
        "iterations": 8,
        "solve_ms": 12.4,
    },
    "horizon": [
        {
            "step": 1,
            "time_offset_min": 0.1,
            "planned_rate_ml_min": 100.0,
            "predicted_map_mean_mmhg": 63.09,
            "predicted_map_sigma_mmhg": 3.45,
            "lower_bound_mmhg": 57.43,
            "margin_mmhg": -2.57,
        },
        {
            "step": 2,
            "time_offset_min": 0.2,
            "planned_rate_ml_min": 80.6,
            "predicted_map_mean_mmhg": 63.58,
            "predicted_map_sigma_mmhg": 3.42,
            "lower_bound_mmhg": 57.95,
            "margin_mmhg": -2.05,
        },
    ],
    "reasons": [
        {"code": "u_max", "level": "info", "message": "controller first move bound by u_max"},
        {
            "code": "chance_constraint",
            "level": "info",
            "message": "controller first move bound by chance_constraint",
        },
        {
            "code": "predicted_floor_breach",
            "level": "urgent",
            "message": "predicted lower bound 57.4 mmHg below the 60 mmHg floor even at the maximum "
            "allowed rate 100.0 ml/min",
        },
        {
            "code": "cap_step_change",
            "level": "info",
            "message": "increase limited to +25.0 ml/min per step over the enacted 0.0 ml/min",
        },
    ],
    "caps_bound": [
        {
            "code": "cap_step_change",
            "limit_ml_min": 25.0,
            "before_ml_min": 100.0,
            "after_ml_min": 25.0,
            "message": "increase limited to +25.0 ml/min per step over the enacted 0.0 ml/min",
        }
    ],
    "quality_flags": [],
}

READING_BATCH_ONE: dict[str, Any] = {
    "readings": [{"seq": 0, "time": "2026-12-13T09:00:00Z", "map_mmhg": 72.4, "delivered_rate_ml_min": 0.0}]
}
READING_BATCH_BACKFILL: dict[str, Any] = {
    "readings": [
        {"seq": 17, "time": "2026-12-13T09:01:42Z", "map_mmhg": 65.2, "delivered_rate_ml_min": 0.0},
        {"seq": 18, "time": "2026-12-13T09:01:48Z", "map_mmhg": 64.8, "delivered_rate_ml_min": 0.0},
        {"seq": 19, "time": "2026-12-13T09:01:54Z", "map_mmhg": 64.3, "delivered_rate_ml_min": None},
    ]
}
INGEST_WARMING_UP: dict[str, Any] = {
    "accepted": 1,
    "duplicates": 0,
    "last_seq": 0,
    "status": "warming_up",
    "readings_needed": 19,
    "readings": [{"seq": 0, "duplicate": False, "quality_flags": []}],
    "recommendation": None,
}
INGEST_OK: dict[str, Any] = {
    "accepted": 3,
    "duplicates": 0,
    "last_seq": 19,
    "status": "ok",
    "readings_needed": 0,
    "readings": [
        {"seq": 17, "duplicate": False, "quality_flags": []},
        {"seq": 18, "duplicate": False, "quality_flags": []},
        {"seq": 19, "duplicate": False, "quality_flags": []},
    ],
    "recommendation": RECOMMENDATION,
}

INFUSION_IN: dict[str, Any] = {
    "rate_ml_min": 25.0,
    "started_at": "2026-12-13T09:01:58Z",
    "by": "nurse b",
    "recommendation_id": RECOMMENDATION_ID,
}
INFUSION: dict[str, Any] = {
    "id": INFUSION_ID,
    "session_id": SESSION_ID,
    "rate_ml_min": 25.0,
    "started_at": "2026-12-13T09:01:58Z",
    "by": "nurse b",
    "recommendation_id": RECOMMENDATION_ID,
    "token_id": ADMIN_TOKEN_ID,
    "created_at": "2026-12-13T09:01:58Z",
}

FINE_TUNE_RESULT: dict[str, Any] = {
    "accepted": True,
    "rmse_before_mmhg": 1.98,
    "rmse_after_mmhg": 1.87,
    "n_windows": 280,
    "epochs_run": 12,
    "reason": "accepted: held-back RMSE 1.980 -> 1.870 mmHg",
    "n_readings": 299,
}
JOB_PENDING: dict[str, Any] = {
    "id": JOB_ID,
    "session_id": SESSION_ID,
    "kind": "fine_tune",
    "trigger": "on_demand",
    "slot_min": None,
    "status": "PENDING",
    "created_at": "2026-12-13T10:00:00Z",
    "started_at": None,
    "finished_at": None,
    "params": {"epochs": 12, "window_min": 30.0, "trigger_seq": 600, "seed": 600},
    "model_version_before": MODEL_VERSION,
    "model_version_after": None,
    "result": None,
    "error": None,
}
JOB_SUCCEEDED: dict[str, Any] = {
    **JOB_PENDING,
    "trigger": "scheduled",
    "slot_min": 60.0,
    "status": "SUCCEEDED",
    "started_at": "2026-12-13T10:00:00Z",
    "finished_at": "2026-12-13T10:00:09Z",
    "model_version_after": FINE_TUNED_VERSION,
    "result": FINE_TUNE_RESULT,
}
JOB_CANCELLED: dict[str, Any] = {**JOB_PENDING, "status": "CANCELLED", "finished_at": "2026-12-13T10:00:02Z"}

MODEL_VERSION_SHIPPED: dict[str, Any] = {
    "id": SHIPPED_MODEL_VERSION_ID,
    "version": MODEL_VERSION,
    "parent_id": None,
    "source": "shipped",
    "job_id": None,
    "created_at": "2026-12-13T09:00:00Z",
    "sha256": "10b9da2d26c94fcd6312f012534eb9bbbd0f8d76865e9a4e561b1805b8011fd1",
    "metrics": {},
}
MODEL_VERSION_FINE_TUNED: dict[str, Any] = {
    "id": FINE_TUNED_MODEL_VERSION_ID,
    "version": FINE_TUNED_VERSION,
    "parent_id": SHIPPED_MODEL_VERSION_ID,
    "source": "fine_tune",
    "job_id": JOB_ID,
    "created_at": "2026-12-13T10:00:09Z",
    "sha256": "5d1c0e8a9b7f4e2d3c6a1b0f9e8d7c6b5a4f3e2d1c0b9a8f7e6d5c4b3a2f1e0d",
    "metrics": FINE_TUNE_RESULT,
}

ALARM: dict[str, Any] = {
    "id": ALARM_ID,
    "session_id": SESSION_ID,
    "type": "predicted_floor_breach",
    "level": "urgent",
    "message": "predicted lower bound 57.4 mmHg below the 60 mmHg floor even at the maximum allowed rate "
    "100.0 ml/min",
    "after_seq": 19,
    "created_at": "2026-12-13T09:01:54Z",
    "acknowledged_by": None,
    "acknowledged_at": None,
    "silenced_until": None,
    "active": True,
}
ALARM_ACKNOWLEDGED: dict[str, Any] = {
    **ALARM,
    "acknowledged_by": "dr. a",
    "acknowledged_at": "2026-12-13T09:02:10Z",
    "silenced_until": "2026-12-13T09:07:10Z",
    "active": False,
}

AUDIT_ENTRY: dict[str, Any] = {
    "id": 4,
    "at": "2026-12-13T09:01:58Z",
    "actor": f"token:{ADMIN_TOKEN_ID} (admin, bootstrap admin)",
    "action": "infusion.create",
    "session_id": SESSION_ID,
    "model_version": MODEL_VERSION,
    "details": {
        "infusion_id": INFUSION_ID,
        "rate_ml_min": 25.0,
        "by": "nurse b",
        "recommendation_id": RECOMMENDATION_ID,
        "mode": "advisory",
    },
}

TOKEN_CREATE_DEVICE: dict[str, Any] = {"role": "device", "label": "pump 2", "session_id": SESSION_ID}
TOKEN_DEVICE: dict[str, Any] = {
    "id": DEVICE_TOKEN_ID,
    "role": "device",
    "label": "pump 2",
    "session_id": SESSION_ID,
    "created_at": "2026-12-13T09:01:54Z",
    "revoked_at": None,
    "expires_at": None,
}
TOKEN_ADMIN: dict[str, Any] = {
    "id": ADMIN_TOKEN_ID,
    "role": "admin",
    "label": "bootstrap admin",
    "session_id": None,
    "created_at": "2026-12-13T09:00:00Z",
    "revoked_at": None,
    "expires_at": None,
}
TOKEN_CREATED: dict[str, Any] = {**TOKEN_DEVICE, "token": "6HwnZ67v5-6mvUaw4CU3ro-nFE4jjXRzE2Jjbo6CopM"}

HISTORY: dict[str, Any] = {
    "session": SESSION,
    "readings": [READING],
    "recommendations": [RECOMMENDATION],
    "infusions": [INFUSION],
    "jobs": [JOB_SUCCEEDED],
    "model_versions": [MODEL_VERSION_SHIPPED, MODEL_VERSION_FINE_TUNED],
    "alarms": [ALARM],
}
