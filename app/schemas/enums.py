"""One type per concept that the wire, the services and the runtime share, each declared here once.

Literal types: on the wire (and in the OpenAPI document) each is a JSON Schema ``enum`` of strings; the
science's own enum (``models.safety.Mode``) is built from the same values where the runtime needs it.
"""

from __future__ import annotations

from typing import Literal, get_args

Mode = Literal["advisory", "closed_loop"]
ControllerKind = Literal["srbf", "sq", "q", "pi"]  # "pi": PI titration, the bedside reference
CostMode = Literal["tracking", "paper"]
FallbackPolicy = Literal["hold_last", "safe_rate"]
ClockSource = Literal["server", "readings"]
SessionStatus = Literal["open", "closed"]
Role = Literal["admin", "clinician", "device"]
JobStatus = Literal["PENDING", "RUNNING", "SUCCEEDED", "FAILED", "CANCELLED"]
JobTrigger = Literal["scheduled", "on_demand"]
ModelSource = Literal["shipped", "fine_tune"]
IngestStatus = Literal["ok", "warming_up"]

ROLES: tuple[Role, ...] = get_args(Role)
TERMINAL_JOB_STATES: tuple[JobStatus, ...] = ("SUCCEEDED", "FAILED", "CANCELLED")
