"""Schemathesis fuzzing of the participant API from its own OpenAPI document.

Every operation gets schema-conforming and schema-violating requests, with path
parameters drawn from random strings and from real slugs and tokens of participants in
every state. No request may answer 5xx, every reply must match what the document declares
for its status code, and a request answered 4xx must write no row.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.core.result import Ok
from schemathesis.generation.modes import GenerationMode
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from sqlalchemy import create_engine, inspect, text

from analysis.bots import flask_transport, httpx_transport, run

pytestmark = pytest.mark.slow

EXAMPLES = 60
DOCUMENTED = [status_code_conformance, content_type_conformance, response_schema_conformance]


def participants_in_every_state(ops: Any, client: Any, slug: str) -> list[str]:
    """Walk participants to consent, demographics, trials, post and done (analysis.bots)."""
    tokens = []
    for stop in ("joined", "consent", "ready", 1, "done"):
        walker = ops.walker(len(tokens), slug,
                            max_answers=stop if isinstance(stop, int) else None)
        run(walker, flask_transport(client), until=stop if isinstance(stop, str) else "done")
        assert not walker.refusals and walker.token, walker.refusals
        tokens.append(walker.token)
    return tokens


class Counts:
    """Row counts of every table, read through one engine."""

    def __init__(self, url: str) -> None:
        self.engine = create_engine(url)
        with self.engine.connect() as conn:
            self.tables = inspect(conn).get_table_names()

    def __call__(self) -> dict[str, int]:
        with self.engine.connect() as conn:
            return {t: int(conn.execute(text(f'SELECT count(*) FROM "{t}"')).scalar_one())
                    for t in self.tables}


def test_fuzzed_requests_never_fail_the_server_nor_write_when_refused(
        ops: Any, manifest: Any, tmp_path: Path) -> None:
    from study import create_app
    from study.db import dispose_engine, upgrade
    from study.studies import StudySettings, create_study

    url = f"sqlite:///{tmp_path / 'fuzz.db'}"
    upgrade(url)
    app = create_app({"DATABASE_URL": url, "SECRET_KEY": "fuzz", "TESTING": True,
                      "JOIN_RATE_LIMIT": "1000000 per minute"})
    with app.extensions["propcomm.sessions"]() as session, session.begin():
        for kind in ("rating", "recognition"):
            create_study(session, StudySettings(kind=kind, slug=f"fuzz-{kind}", plausible=True,
                                                manifest=str(manifest(tmp_path / kind, kind))))
    client = app.test_client()
    tokens = [t for kind in ("rating", "recognition")
              for t in participants_in_every_state(ops, client, f"fuzz-{kind}")]
    real = {"token": tokens, "slug": ["fuzz-rating", "fuzz-recognition"]}

    schema = schemathesis.openapi.from_wsgi("/api/v1/openapi.json", app)
    counts = Counts(url)
    seen: dict[str, set[int]] = {}
    operations = []
    for result in schema.get_all_operations():
        # An operation Schemathesis cannot read is a broken OpenAPI document: say which.
        assert isinstance(result, Ok), f"the OpenAPI document is unusable: {result}"
        operations.append(result.ok())
    assert len(operations) >= 8, [op.label for op in operations]
    for operation in operations:
        names = {p.name for p in operation.path_parameters}
        strategies = []
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            strategies.append(operation.as_strategy(mode))
            for name in names & set(real):
                strategies += [operation.as_strategy(mode, path_parameters={name: value})
                               for value in real[name]]
            if "index" in names:
                # Real tokens with the indices near where they stand: accepted, replayed
                # and out-of-order answers.
                strategies += [operation.as_strategy(
                    mode, path_parameters={"token": token, "index": str(index)})
                    for token in real["token"] for index in range(3)]

        @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=st.one_of(strategies))
        def fuzz(case: Any) -> None:
            label = case.operation.label
            before = counts()
            response = case.call()
            seen.setdefault(label, set()).add(response.status_code)
            assert response.status_code < 500, (case.as_curl_command(), response.text)
            # The reply must be one the document promises: a listed status code, JSON, and
            # a body matching that status code's schema.
            case.validate_response(response, checks=DOCUMENTED)
            if 400 <= response.status_code < 500:
                assert counts() == before, (case.as_curl_command(), response.status_code)

        fuzz()
    dispose_engine(url)
    # The budget reached both sides of every write operation: accepted and refused.
    for label, codes in seen.items():
        assert any(c >= 400 for c in codes), (label, codes)
    assert any(c < 300 for codes in seen.values() for c in codes), seen
    print({label: sorted(codes) for label, codes in seen.items()})


#: What the CLI run is told beyond the document: one real participant per study, so the
#: operations reach past 404. Nothing else: no route may refuse a schema-valid body
#: with 422 (an answer sent before its clip could have played is a 409 "timing").
SCHEMATHESIS_CONFIG = """
[parameters]
token = "{token}"
"""


@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres",
                                                            marks=pytest.mark.postgres)])
def test_schemathesis_with_every_check_finds_nothing_against_a_live_server(
        ops: Any, manifest: Any, tmp_path: Path, backend: str, request: Any) -> None:
    import shutil
    import subprocess
    import sys
    import threading

    from werkzeug.serving import make_server

    from study import create_app
    from study.db import dispose_engine, upgrade
    from study.studies import StudySettings, create_study

    url = (f"sqlite:///{tmp_path / 'live.db'}" if backend == "sqlite"
           else request.getfixturevalue("pg_database"))
    upgrade(url)
    app = create_app({"DATABASE_URL": url, "SECRET_KEY": "fuzz",
                      "JOIN_RATE_LIMIT": "1000000 per minute"})
    kinds = {"rating": "rating", "recognition": "recognition", "element-recognition": "rating"}
    with app.extensions["propcomm.sessions"]() as session, session.begin():
        for kind, clips in kinds.items():
            create_study(session, StudySettings(
                kind=kind, slug=f"live-{kind}", plausible=kind == "recognition",
                manifest=str(manifest(tmp_path / kind, clips))))
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{server.server_port}"
    st = shutil.which("schemathesis") or str(Path(sys.executable).with_name("schemathesis"))
    failed: list[str] = []
    try:
        documents = ["/api/v1/openapi.json",
                     *(f"/api/v1/studies/live-{kind}/openapi.json" for kind in kinds)]
        for number, document in enumerate(documents):
            slug = document.split("/")[4] if "/studies/" in document else "live-rating"
            walker = ops.walker(number, slug)
            with httpx.Client(base_url=base) as client:
                run(walker, httpx_transport(client), until="consent")
            config = tmp_path / f"schemathesis-{number}.toml"
            config.write_text(SCHEMATHESIS_CONFIG.format(token=walker.token))
            done = subprocess.run(
                [st, "--config-file", str(config), "run", base + document, "--url", base,
                 "--checks", "all", "--max-examples", "25", "--seed", "1",
                 "--no-color"], capture_output=True, text=True, timeout=900, cwd=tmp_path)
            if done.returncode != 0:
                failed.append(f"{document}:\n{done.stdout[-6000:]}")
        # Every document runs, so one report names all that fail.
        assert not failed, "\n\n".join(failed)
    finally:
        server.shutdown()
        thread.join()
        dispose_engine(url)
