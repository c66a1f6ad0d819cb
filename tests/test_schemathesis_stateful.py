"""schemathesis over the whole OpenAPI, every check, all phases (examples, coverage, fuzzing, stateful with
the links it infers), against the real server (uvicorn in a thread) on a bounded time budget.

Required: no failure at all except schema-valid requests refused by a cross-field rule the schema cannot
express (docs/API.md, "Cross-field rules"): 0 server errors (ST101), 0 response-schema failures (ST108),
0 Allow failures (ST205), 0 undocumented status codes, content types, auth or negative-data failures.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn

from app.main import create_app
from app.settings import Settings
from tests.conftest import wait_until
from tests.test_durability import free_port

BUDGET_S = int(os.environ.get("RDSS_SCHEMATHESIS_BUDGET_S", "45"))
# The cross-field rules of docs/API.md: (field, detail pattern) of a 422 a schema-valid body may get.
CROSS_FIELD_RULES = [
    ("rate_ml_min", r"rate_ml_min is above the session's u_max_ml_min"),
    ("floor_map_mmhg", r"floor_map_mmhg must be below target_map_mmhg"),
    ("u_max_ml_min", r"u_max_ml_min exceeds (the system cap )?RDSS_ABSOLUTE_MAX_RATE_ML_MIN"),
    ("session_id", r"a device token needs the session it is bound to"),
    ("session_id", r"admin tokens are not bound to a session"),
    ("expires_at", r"expires_at must be in the future"),
    ("token_id", r"only clinician tokens are granted sessions"),
    (r"readings\.\d+\.time", r"time is earlier than the previous reading"),
    (r"readings\.\d+\.seq", r"jumps \d+ past the previous seq|the first seq of a session may be at most"),
    (r"readings\.\d+\.time", r"before the server clock|past the previous reading"),
    (r"safety\.clock", r"set when the session is created and cannot change"),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str, Path]]:
    tmp = tmp_path_factory.mktemp("schemathesis")
    settings = Settings(
        data_dir=tmp / "var",
        compute_workers=1,
        fine_tune_epochs_cap=1,
        solve_timeout_s=60,
        failed_auth_per_min=1e6,  # the auth checks send many requests without a valid token
    )
    app = create_app(settings)
    port = free_port()
    uv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error"))
    thread = threading.Thread(target=uv.run, daemon=True)
    thread.start()
    assert wait_until(lambda: uv.started, timeout_s=60)
    try:
        yield f"http://127.0.0.1:{port}", settings.admin_token_file.read_text().strip(), tmp
    finally:
        uv.should_exit = True
        thread.join(timeout=30)


def failures(junit: Path) -> list[tuple[str, str, str]]:
    """(operation, failure code, message) of every failure in the JUnit report."""
    found = []
    for case in ET.parse(junit).getroot().iter("testcase"):
        for failure in [*case.iter("failure"), *case.iter("error")]:
            text = failure.text or ""
            codes = re.findall(r"- (ST\d{3}) ", text) or [failure.get("message") or "error"]
            found.extend((case.get("name", "?"), code, text) for code in codes)
    return found


def is_documented(code: str, text: str) -> bool:
    """The failures docs/API.md explains: a cross-field rule, or no recommendation before the first one."""
    if code == "ST202":
        return is_cross_field_rule(text)
    if code == "ST302":
        # A new session has no latest recommendation until its window is full; and a 404 about another
        # object named in the body (a link that fed the session id into token_id) is the right answer.
        bodies = [json.loads(b) for b in re.findall(r"\[404\] Not Found:\s+`(\{.*?\})`", text, flags=re.S)]
        return bool(bodies) and all(
            "no recommendation yet (warming up)" in b["detail"] or b.get("field") not in (None, "session_id")
            for b in bodies
        )
    return False


def is_cross_field_rule(text: str) -> bool:
    bodies = re.findall(r"\[422\] Unprocessable Content:\s+`(\{.*?\})`", text, flags=re.S)
    if not bodies:
        return False
    for raw in bodies:
        body: dict[str, Any] = json.loads(raw)
        if not any(
            re.fullmatch(field, str(body.get("field"))) and re.search(detail, body.get("detail", ""))
            for field, detail in CROSS_FIELD_RULES
        ):
            return False
    return True


def test_schemathesis_all_checks_all_phases(server: tuple[str, str, Path]) -> None:
    url, token, tmp = server
    junit = tmp / "junit.xml"
    command = [
        str(Path(sys.executable).with_name("schemathesis")),
        "run",
        f"{url}/openapi.json",
        "--checks",
        "all",
        "--max-time",
        str(BUDGET_S),
        "--max-examples",
        "10",
        "--seed",
        "20261217",
        "--workers",
        "1",
        "--header",
        f"Authorization: Bearer {token}",
        "--report",
        "junit",
        "--report-junit-path",
        str(junit),
        "--no-color",
        "--generation-database",
        "none",  # no crash cache in the work tree; the seed makes a run reproducible
        # Revoking a token is tested in tests/test_api_admin.py; here it would revoke the run's own token
        # (the stateful phase follows GET /v1/tokens -> DELETE /v1/tokens/{id}) and blind the rest.
        "--exclude-operation-id",
        "revoke_token_v1_tokens__token_id__delete",
        # FHIR R4 is the observations endpoint's schema (fhir.resources), which OpenAPI cannot express:
        # schemathesis cannot generate valid FHIR, so tests/test_fhir.py covers that endpoint
        "--exclude-operation-id",
        "post_observations_v1_sessions__session_id__observations_post",
    ]
    run = subprocess.run(command, capture_output=True, text=True, timeout=BUDGET_S + 240)
    summary = run.stdout[-4000:]
    print(summary)
    assert junit.exists(), run.stdout[-3000:] + run.stderr[-3000:]
    found = failures(junit)
    unexpected = [(op, code, text) for op, code, text in found if not is_documented(code, text)]
    # Each unexpected failure with its own text (the run's tail alone may show only documented ones).
    shown = "\n".join(f"--- {op} {code}\n{text[:2500]}" for op, code, text in unexpected)
    assert not unexpected, f"{[(op, code) for op, code, _ in unexpected]}\n{shown}\n{summary}"
    links = re.search(r"API Links:\s+(\d+) covered", run.stdout)
    assert links is not None and int(links.group(1)) > 0, summary  # the stateful phase followed links
    # The run used its admin token to the end (a stateful DELETE /v1/tokens/{id} could revoke it).
    assert httpx.get(f"{url}/v1/sessions", headers={"Authorization": f"Bearer {token}"}).status_code == 200
