"""Fuzz the REST API with schemathesis against the service's own OpenAPI document.

Every operation the schema lists is called with schema-conforming (positive)
and schema-violating (negative) requests on a real uvicorn server holding a
trained model (the ``trained`` fixture of ``tests/api``).  Each answer must be
no 5xx and conform to the document: a documented status code, a documented
content type, and a body that matches the response schema.  A second test runs
schemathesis' state machine over the model life cycle (train -> activate /
report / delete the version just trained), with the links added on the test
side because the service's document declares none.

The number of generated cases per operation is printed (``-s`` shows it) and
checked against a floor, so a change that quietly stops generating is caught.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.core.result import Ok
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.api.conftest import trained
from tests.api.servers import ThreadServer

__all__ = ["trained"]  # the module-scoped trained server of tests/api, reused here

#: examples per operation and generation mode; about 35 operations (the default site's and /sites/{site}/...)
#: x 2 modes take one to two minutes on 2 cores
EXAMPLES_PER_MODE = 50
#: the checks every answer must pass: no 5xx, and conformance to the document
CHECKS: list[Callable[..., Any]] = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    response_headers_conformance,
]
FUZZ_SETTINGS = settings(
    max_examples=EXAMPLES_PER_MODE,
    deadline=None,
    database=None,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
)


@pytest.fixture(scope="module")
def openapi_doc(trained: ThreadServer) -> dict[str, Any]:
    """The document the running service serves at ``/openapi.json``."""
    doc: dict[str, Any] = httpx.get(trained.base_url + "/openapi.json", timeout=30).json()
    return doc


@pytest.fixture(scope="module")
def schema(openapi_doc: dict[str, Any]) -> schemathesis.BaseSchema:
    """schemathesis' view of the service's own document."""
    return schemathesis.openapi.from_dict(openapi_doc)


def _fuzz_operation(op: Any, mode: GenerationMode, base_url: str, failures: list[str]) -> int:
    """Run up to :data:`EXAMPLES_PER_MODE` cases of ``op`` in ``mode``; returns how many ran."""
    ran = 0

    @given(case=op.as_strategy(generation_mode=mode))
    @FUZZ_SETTINGS
    def run(case: schemathesis.Case) -> None:
        nonlocal ran
        ran += 1
        try:
            case.call_and_validate(base_url=base_url, checks=CHECKS, timeout=30)
        except BaseException as exc:  # FailureGroup is an exception group: keep the report, go on fuzzing
            failures.append(f"{op.label} [{mode.value}]: {exc}")

    # an operation without parameters or body has no schema to violate: negative mode has nothing to send
    with contextlib.suppress(Unsatisfiable):
        run()
    return ran


@pytest.mark.timeout(600)
def test_every_operation_answers_without_5xx_and_as_documented(
    trained: ThreadServer, schema: schemathesis.BaseSchema, capsys: pytest.CaptureFixture[str]
) -> None:
    counts: dict[str, int] = {}
    failures: list[str] = []
    for result in schema.get_all_operations():
        assert isinstance(result, Ok), f"the service's own document has an invalid operation: {result}"
        op = result.ok()
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            counts[f"{op.label} [{mode.value}]"] = _fuzz_operation(op, mode, trained.base_url, failures)
    total = sum(counts.values())
    with capsys.disabled():
        print(f"\nschemathesis: {total} cases over {len(counts) // 2} operations")
        for name, n in counts.items():
            print(f"  {n:4d}  {name}")
    assert not failures, "\n\n".join(failures[:5])
    operations = {name.rsplit(" [", 1)[0] for name in counts}
    assert {"POST /localize", "POST /observations", "POST /models/train", "DELETE /models/{version}"} <= operations
    # body-taking routes really were fuzzed in both modes (not short-circuited to a handful of cases)
    for name in ("POST /localize", "POST /observations", "POST /distance"):
        for label in ("positive", "negative"):
            assert counts[f"{name} [{label}]"] >= EXAMPLES_PER_MODE // 2, (name, label)


def _with_life_cycle_links(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` plus OpenAPI links from ``POST /models/train``'s version to activate, report and delete."""
    paths = doc["paths"]
    version = {"version": "$response.body#/version"}
    paths["/models/train"]["post"]["responses"]["200"]["links"] = {
        "Activate": {"operationId": paths["/models/{version}/activate"]["post"]["operationId"], "parameters": version},
        "Report": {"operationId": paths["/models/{version}/report"]["get"]["operationId"], "parameters": version},
        "Delete": {"operationId": paths["/models/{version}"]["delete"]["operationId"], "parameters": version},
    }
    return doc


@pytest.fixture
def life_cycle_machine(trained: ThreadServer, openapi_doc: dict[str, Any]) -> Iterator[tuple[type, list[str]]]:
    """A schemathesis state machine over the model routes of the trained server, and the calls it made."""
    # the default site's model routes only: the sequences are about its versions (site documents have rules
    # across fields, rows x cols and unique landmark ids, that a schema cannot state)
    linked = schemathesis.openapi.from_dict(_with_life_cycle_links(dict(openapi_doc))).include(path_regex="^/models")
    calls: list[str] = []
    base = linked.as_state_machine()

    class LifeCycle(base):  # type: ignore[misc, valid-type]
        def get_call_kwargs(self, case: schemathesis.Case) -> dict[str, Any]:
            return {"base_url": trained.base_url, "timeout": 30}

        def after_call(self, response: Any, case: schemathesis.Case) -> None:
            calls.append(f"{case.method} {case.path} -> {response.status_code}")

    yield LifeCycle, calls


def test_model_life_cycle_sequences_stay_consistent(
    life_cycle_machine: tuple[type, list[str]], trained: ThreadServer, capsys: pytest.CaptureFixture[str]
) -> None:
    machine, calls = life_cycle_machine
    machine.run(  # type: ignore[attr-defined]
        settings=settings(
            max_examples=12,
            stateful_step_count=6,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
    )
    with capsys.disabled():
        print(f"\nschemathesis stateful: {len(calls)} calls in linked sequences")
    assert any(c.startswith("POST /models/train -> 200") for c in calls)
    assert any("/activate -> 200" in c or "/report -> 200" in c for c in calls), "links were never followed"
    # whatever the sequences did, the service still answers and has an active model
    with httpx.Client(base_url=trained.base_url, timeout=30) as c:
        assert c.get("/models").json()["active"] is not None
        assert c.get("/readyz").status_code == 200
