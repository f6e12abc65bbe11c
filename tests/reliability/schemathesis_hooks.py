"""Schemathesis hooks for ``test_schemathesis.py``: the failures no OpenAPI schema can prevent, and why.

The test runs the ``schemathesis`` CLI with ``--checks all`` and ``SCHEMATHESIS_HOOKS`` naming this
module. :data:`EXCLUSIONS` is the whole list of failures it accepts: each names the failure code, the
operation, a predicate on the request and the answer that picks out exactly that case, and the
reason. Any other failure fails the run. The server's rule stays documented in the schema's
descriptions either way; what a schema *can* express (patterns, types, bounds) is never excluded.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from fnmatch import fnmatchcase
from typing import Any

import schemathesis

from registry.schemas import API_PREFIX, MAX_DETAILS_CHARS

#: ST202: positive_data_acceptance, "Schema-valid request rejected".
VALID_REJECTED = "ST202"


@dataclass(frozen=True)
class Exclusion:
    code: str
    operation: str  # "METHOD /path" as schemathesis labels it; fnmatch wildcards allowed
    applies: Callable[[Any, Any], bool]  # (case, response) -> whether this failure is the known one
    why: str


def _error(response: Any) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


def _refused_field(name: str) -> Callable[[Any, Any], bool]:
    def applies(case: Any, response: Any) -> bool:
        return response.status_code == 422 and _error(response).get("field") == name

    return applies


def _number(value: Any) -> float | None:
    # A JSON Schema integer is 7 or 7.0; a boolean is neither (and schema-invalid here anyway).
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _breaks_evaluation_rule(case: Any, response: Any) -> bool:
    body = case.body if isinstance(case.body, dict) else {}
    episodes, successes, rate = _number(body.get("episodes")), _number(body.get("successes")), body.get("success_rate")
    if response.status_code != 422 or episodes is None or successes is None or episodes <= 0:
        return False
    return (
        successes > episodes
        or (rate is not None and not math.isclose(rate, successes / episodes, abs_tol=1e-9))
        or len(json.dumps(body.get("details", {}), default=str)) > MAX_DETAILS_CHARS
    )


def _upload_content_refused(case: Any, response: Any) -> bool:
    # 422 is the answer to well-formed multipart whose file or metadata the registry refuses
    # (registry.errors); a 400 (the multipart itself) or any 5xx is still a failure.
    return response.status_code == 422


EXCLUSIONS: tuple[Exclusion, ...] = (
    Exclusion(
        VALID_REJECTED,
        f"POST {API_PREFIX}/experts",
        _upload_content_refused,
        "A file's bytes: the `file` part must be a coral-expert safetensors file (header, dtypes, A/B pairs, "
        "finite values) whose header agrees with the JSON `metadata` part and names a registered backbone; "
        "a schema can only say `format: binary`.",
    ),
    Exclusion(
        VALID_REJECTED,
        f"POST {API_PREFIX}/experts/{{expert_id}}/evaluations",
        _breaks_evaluation_rule,
        "Cross-field rules (successes <= episodes; success_rate == successes / episodes; the size of `details` "
        "once serialized): JSON Schema compares no field with another. EvaluationCreate's description states them.",
    ),
    Exclusion(
        VALID_REJECTED,
        f"GET {API_PREFIX}/*",
        _refused_field("cursor"),
        "An opaque cursor (every list): valid only as the `next` of an earlier page with the same filters; "
        "no pattern tells a cursor the registry handed out from a made-up one.",
    ),
    Exclusion(
        VALID_REJECTED,
        f"POST {API_PREFIX}/channels/*",
        _refused_field("signature"),
        "A signature: valid only if made with a trusted team key over the canonical payload; "
        "no schema tells a real Ed25519 signature from random bytes of the same shape.",
    ),
)


def excluded(code: str, operation: str, case: Any, response: Any) -> Exclusion | None:
    return next(
        (e for e in EXCLUSIONS if e.code == code and fnmatchcase(operation, e.operation) and e.applies(case, response)),
        None,
    )


#: Where the dropped failures are written, one JSON line each, for the test to report.
LOG_ENV = "CORAL_SCHEMATHESIS_EXCLUDED_LOG"


@schemathesis.hook
def filter_failure(context: Any, failure: Any, case: Any, response: Any) -> bool:
    """Keep every failure but the known ones."""
    exclusion = excluded(failure.code, case.operation.label, case, response)
    if exclusion is not None and (log := os.environ.get(LOG_ENV)):
        with open(log, "a", encoding="utf-8") as fh:
            fh.write(
                json.dumps({"code": exclusion.code, "operation": case.operation.label, "status": response.status_code})
                + "\n"
            )
    return exclusion is None
