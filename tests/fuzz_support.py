"""A schemathesis run over a live gonio service: every operation of its OpenAPI schema, checked response by response.

:func:`fuzz` loads the schema from the server, draws cases for every
operation with schemathesis's Hypothesis strategies -- data that fits the
schema (positive), data that does not (negative), and for an operation on
an id, data that fits with the ids pinned to 1 (the seeded plan, device and
run, so the operations get past the 404) -- sends them with the
token and checks each answer: no 5xx, a status the operation declares, the
declared content type, headers and body schema, and (negative cases) a
refusal.  Failures are collected, not raised, so one run reports them all::

    report = fuzz("http://127.0.0.1:8000", TOKEN, max_examples=20)
    report["requests"], report["by_status"], report["failures"]

Left out or held back, and why:

- the two endless event streams (``GET /events``,
  ``GET /runs/{id}/events/stream``): a stream never ends, so a request
  would only time out (their 404 and 422 are tested in test_api_contract);
- ``POST /devices`` with a ``simulator`` that fits the schema: each would
  launch a simulator process the service then owns for good (cases with a
  ``url``, and every negative case, are sent);
- ``POST /plans`` with a rate runs the planner (5 s of CPU at 5 %, a
  minute and 800 MB at rate 1): at most ``plan_examples`` of them, and none
  above :data:`MAX_RATE` (in both modes: a negative case may still be a
  valid plan).
"""

from __future__ import annotations

import collections
import time

import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, reject, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

#: Operations never sent (method, path).
EXCLUDED = {("GET", "/events"), ("GET", "/runs/{run_id}/events/stream")}
RESPONSE_CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
                   response_headers_conformance, response_schema_conformance]
MODES = (schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE)
#: Highest rate of a plan the fuzz asks for (rate 1 is ~1 minute of planning; test_planner covers it).
MAX_RATE = 0.05


def _launches_a_simulator(case):
    return (case.method == "POST" and case.path == "/devices" and isinstance(case.body, dict)
            and case.body.get("simulator") is not None)


def _plan_rate(case):
    """The rate of a ``POST /plans`` that would run the planner (None for any other case)."""
    if case.method != "POST" or case.path != "/plans" or not isinstance(case.body, dict):
        return None
    rate = case.body.get("rate")
    return rate if isinstance(rate, (int, float)) else None


def fuzz(base_url, token, *, max_examples=10, plan_examples=3, deadline_s=None, timeout=60.0):
    """Run schemathesis against the service at ``base_url``; a report dict (module docstring)."""
    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json")
    session = requests.Session()
    session.headers["Authorization"] = f"Bearer {token}"
    report = {"requests": 0, "by_status": collections.Counter(), "by_operation": collections.Counter(),
              "skipped_simulators": 0, "failures": [], "seconds": 0.0}
    started = time.monotonic()
    plans = [0]

    def sender(operation, label, mode, path_parameters=None):
        checks = RESPONSE_CHECKS + ([negative_data_rejection] if mode is MODES[1] else [])

        @given(case=operation.as_strategy(generation_mode=mode, path_parameters=path_parameters))
        @settings(max_examples=max_examples, deadline=None, database=None,
                  phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
        def send(case):
            if mode is MODES[0] and _launches_a_simulator(case):
                report["skipped_simulators"] += 1
                reject()
            rate = _plan_rate(case)
            if rate is not None:
                if plans[0] >= plan_examples or rate > MAX_RATE:
                    reject()
                plans[0] += 1
            response = case.call(base_url=base_url, session=session, timeout=timeout)
            report["requests"] += 1
            report["by_status"][response.status_code] += 1
            report["by_operation"][label] += 1
            try:
                case.validate_response(response, checks=checks)
            except (Exception, BaseExceptionGroup) as error:  # a check failed (a FailureGroup): keep it, go on
                report["failures"].append({"operation": label, "mode": mode.value, "status": response.status_code,
                                           "error": str(error).strip().splitlines()[:8],
                                           "curl": case.as_curl_command()})
        return send

    for result in schema.get_all_operations():
        operation = result.ok()
        label = f"{operation.method.upper()} {operation.path}"
        if (operation.method.upper(), operation.path) in EXCLUDED:
            continue
        ids = {p.name: 1 for p in operation.path_parameters}
        passes = [(mode, None) for mode in MODES] + ([(MODES[0], ids)] if ids else [])
        for mode, path_parameters in passes:
            if deadline_s is not None and time.monotonic() - started > deadline_s:
                break
            try:
                sender(operation, label, mode, path_parameters)()
            except Exception as error:  # Hypothesis gave up (every case rejected): nothing more to send
                if type(error).__name__ not in ("Unsatisfiable", "FailedHealthCheck"):
                    raise
    report["seconds"] = round(time.monotonic() - started, 1)
    report["by_status"] = dict(sorted(report["by_status"].items()))
    report["by_operation"] = dict(sorted(report["by_operation"].items()))
    return report


__all__ = ["EXCLUDED", "fuzz"]
