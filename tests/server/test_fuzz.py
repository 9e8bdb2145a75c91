"""Property-based fuzzing of the app's own OpenAPI document (schemathesis, on the ASGI app).

Every operation gets generated requests, schema-valid and not, without a token and (admin
routes) with the right one; a 5xx, a status the document does not list, or a body or
content type that breaks the document's response schema fails the test. Bounded: a few
dozen examples per operation keep it in CI time. For a larger run:
`FUZZ_EXAMPLES=2000 .venv/bin/python -m pytest tests/server/test_fuzz.py`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from mapdream.model.mapdream_model import build_model
from mapdream_server.http_app import create_app
from mapdream_server.registry import ModelRegistry
from mapdream_server.service import StepService
from tests.server.conftest import TOKEN, decisive, fuzz_settings, make_settings
from tests.tiny_models import tiny_config

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "25"))  # per operation and mode
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]


@pytest.fixture(scope="module")
def app(tmp_path_factory, tokenizer) -> Iterator[object]:
    """The app over a tiny checkpoint (admin on), its lifespan running."""
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    path = decisive(model).save(tmp_path_factory.mktemp("fuzz") / "v1", "v1", "fuzz")
    settings = make_settings(path, max_body_bytes=256 * 1024)
    registry = ModelRegistry()
    registry.load(path)
    with TestClient(create_app(service=StepService(settings, registry))) as client:
        yield client.app


@pytest.fixture(scope="module")
def api(app):
    """The app's OpenAPI document, as schemathesis reads it."""
    config = schemathesis.Config()
    config.projects.default.generation.update(modes=list(GenerationMode))
    return schemathesis.openapi.from_asgi("/openapi.json", app, config=config)


def _fuzz(api, admin_token: str = "") -> int:
    """Every operation (or with a token: every admin operation), each generation mode.

    Returns the number of cases sent. Schemathesis' own pytest plugin does not run under
    pytest 9 yet, so the operations are driven through their hypothesis strategies.
    """
    sent = 0
    for result in api.get_all_operations():
        operation = result.ok()
        if admin_token and not operation.path.startswith("/v1/admin/"):
            continue
        for mode in GenerationMode:

            @fuzz_settings(EXAMPLES)
            @given(case=operation.as_strategy(generation_mode=mode))
            def run(case) -> None:
                nonlocal sent
                if admin_token:
                    case.headers = {
                        **(case.headers or {}),
                        "authorization": f"Bearer {admin_token}",
                    }
                case.call_and_validate(checks=CHECKS)
                sent += 1

            try:
                run()
            except Unsatisfiable:  # nothing to negate: an operation without inputs
                assert mode is GenerationMode.NEGATIVE, operation.label
    return sent


def test_no_operation_answers_5xx_or_breaks_its_schema(api):
    sent = _fuzz(api)
    print(f"fuzz: {sent} cases")
    assert sent >= EXAMPLES * 2  # every operation ran (some modes have few cases)


def test_admin_operations_with_the_token(api):
    sent = _fuzz(api, TOKEN)
    print(f"fuzz with the admin token: {sent} cases")
    assert sent >= EXAMPLES
