"""Schemathesis against the OpenAPI document of a running ``coral serve``: no 5xx, responses match the schema.

Every operation of ``/openapi.json`` is driven with generated requests (a
bounded, derandomized number per operation so the run is repeatable and takes
about a minute), once without a token and once with a write token, so the
write endpoints (backbones, uploads, evaluations) get past authentication.
Checks: no 5xx, the status code is one the schema documents, the content type
and the body match the documented response.
"""

from __future__ import annotations

import traceback
from pathlib import Path
from typing import Any

import hypothesis
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import CheckFunction, not_a_server_error
from schemathesis.core.failures import FailureGroup
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.reliability.conftest import register_backbone
from tests.support.server import LiveRegistry

EXAMPLES = 12
CHECKS: list[CheckFunction] = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


CALLS = [0]


def _explain(exc: BaseException) -> str:
    """Schemathesis raises exception groups; their members carry the explanation."""
    return "".join(traceback.format_exception(exc))


def _drive(operation: Any, base_url: str, session: requests.Session, headers: dict[str, str]) -> None:
    @given(case=operation.as_strategy())
    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck), phases=[hypothesis.Phase.explicit, hypothesis.Phase.generate])
    def run(case: Any) -> None:
        CALLS[0] += 1
        case.call_and_validate(base_url=base_url, session=session, headers=headers, checks=CHECKS, timeout=30)

    run()


@pytest.mark.slow
def test_openapi_conformance(tmp_path: Path) -> None:
    live = LiveRegistry(tmp_path / "data")
    live.start()
    try:
        admin = live.headers(live.token("admin", name="admin"))
        writer = live.headers(live.token("write", name="writer"))
        register_backbone(live, admin)
        schema = schemathesis.openapi.from_url(f"{live.url}/openapi.json")
        failures: list[str] = []
        session = requests.Session()
        for result in schema.get_all_operations():
            operation = result.ok()
            for label, headers in (("anonymous", {}), ("write token", writer)):
                try:
                    _drive(operation, live.url, session, headers)
                except (Exception, FailureGroup) as exc:  # collected, reported together below
                    failures.append(f"{operation.method.upper()} {operation.path} ({label}): {_explain(exc)[-3000:]}")
        # The checks bite: the same server against a copy of its schema that promises a field it never sends.
        spec = requests.get(f"{live.url}/openapi.json", timeout=30).json()
        health = spec["paths"]["/healthz"]["get"]["responses"]["200"]["content"]["application/json"]
        health["schema"] = {"type": "object", "required": ["never_sent"], "properties": {"never_sent": {"type": "integer"}}}
        tampered = schemathesis.openapi.from_dict(spec)
        op = next(r.ok() for r in tampered.get_all_operations() if r.ok().path == "/healthz")
        try:
            _drive(op, live.url, session, {})
        except FailureGroup as exc:
            assert "never_sent" in _explain(exc)
        else:
            pytest.fail("schemathesis accepted a response that lacks a required field")
        print(f"schemathesis: {CALLS[0]} requests, {len(failures)} failing operation(s)")
        assert CALLS[0] > 100
        assert not failures, "\n\n".join(failures)
    finally:
        live.stop()
