"""Schemathesis against a real ``mltfarm api`` (uvicorn on loopback, a private redis-server),
driven by the API's own OpenAPI document: no request may get a 5xx, and every response
must be one the document declares (status, content type, body schema).

The default suite runs a bounded pass (``FUZZ_EXAMPLES`` per operation); ``-m fuzz`` (make
test-fuzz) runs the long one. A case it finds goes into the bad-input catalogue
(test_api.py), so it stays fixed without the fuzzer. Besides generated ids, every GET about
a job is also sent for jobs that exist (one pt and one pssmlt job, rendered to the end).
"""

from __future__ import annotations

import os
from collections import Counter

import pytest

try:
    import schemathesis
except ImportError:  # a dev dependency: CI must run this, a bare checkout may skip it
    WHY = "schemathesis is not installed (pip install -e '.[dev]')"
    if os.environ.get("CI"):
        pytest.fail(WHY)
    pytest.skip(WHY, allow_module_level=True)
from hypothesis import HealthCheck, Phase, settings  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from .conftest import FAKE, RedisServer  # noqa: E402
from .farmproc import TOKEN, Farm  # noqa: E402

FUZZ_EXAMPLES = int(os.environ.get("MLTFARM_FUZZ_EXAMPLES", "12"))
LONG_EXAMPLES = int(os.environ.get("MLTFARM_FUZZ_LONG_EXAMPLES", "300"))
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]  # fmt: skip
RUN: Counter[str] = Counter()  # cases run per operation (printed at the end of the module)


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    """A whole farm (fake kernel): the fuzzer also reaches jobs that exist, rendered or not."""
    tmp = tmp_path_factory.mktemp("fuzz")
    redis = RedisServer(tmp / "redis").start()
    f = Farm(tmp / "farm", redis.url, FAKE)
    try:
        f.up(workers=1)
        c = f.client()
        done = [c.submit("tiny", {"integrator": "pt", "spp": 8, "seed": 1})["id"],
                c.submit("tiny", {"integrator": "pssmlt", "mpp": 8, "seed": 2})["id"]]  # fmt: skip
        for jid in done:
            f.wait_for(lambda j=jid: c.job(j)["state"] == "done", 120, f"job {jid}")
        f.jobs = done  # type: ignore[attr-defined]
        yield f
    finally:
        f.down()
        logs = f.logs("api")
        redis.stop()
        print(f"\nfuzz: {sum(RUN.values())} cases over {len(RUN)} operations")
        if "Traceback" in logs:  # a 5xx fails its check; the server's side of it is here
            print(logs[-4000:])


@pytest.fixture(scope="module")
def api_url(farm):
    return farm.api


def _document() -> dict:
    """The API's OpenAPI document, as the server builds it (the same app factory; the live
    server's copy is compared with it below). Loaded at collection, because schemathesis's
    lazy fixture loader does not run under pytest 9."""
    import tempfile

    from mltfarm.api.main import create_app
    from mltfarm.services.queue.memory import MemoryBackend
    from mltfarm.services.settings import FarmSettings

    with tempfile.TemporaryDirectory() as d:
        fs = FarmSettings(api_token=TOKEN, storage_dir=d, kernel_module=FAKE)
        return create_app(fs, backend=MemoryBackend()).openapi()


DOC = _document()
schema = schemathesis.openapi.from_dict(DOC)
# valid requests and invalid ones alike: a bad input must be a 4xx, never a 5xx
schema.config.generation.update(modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# no shrinking: a failure is reported as found, and the run stays within its bound
PHASES = [Phase.explicit, Phase.generate]
HEALTH = list(HealthCheck)


def _check(case, farm) -> None:
    RUN[case.operation.label] += 1
    case.call_and_validate(base_url=farm.api, headers=AUTH, checks=CHECKS, timeout=30)
    if case.method.upper() == "GET" and "job_id" in (case.path_parameters or {}):
        # the same request about a job that exists (a generated id is nearly always unknown)
        n = RUN[case.operation.label]
        case.path_parameters = {**case.path_parameters, "job_id": farm.jobs[n % len(farm.jobs)]}
        RUN[case.operation.label] += 1
        case.call_and_validate(base_url=farm.api, headers=AUTH, checks=CHECKS, timeout=30)


def test_the_server_serves_the_document_that_is_fuzzed(api_url):
    import httpx

    assert httpx.get(api_url + "/openapi.json", timeout=30).json() == DOC


@schema.parametrize()
@settings(max_examples=FUZZ_EXAMPLES, deadline=None, phases=PHASES, suppress_health_check=HEALTH,
          database=None, derandomize=True)  # fmt: skip
def test_the_api_answers_every_generated_request_as_documented(case, farm):
    _check(case, farm)


@pytest.mark.fuzz
@schema.parametrize()
@settings(max_examples=LONG_EXAMPLES, deadline=None, suppress_health_check=HEALTH, database=None)
def test_the_api_under_a_long_fuzz(case, farm):
    _check(case, farm)


@pytest.mark.parametrize(
    "status,body,why",
    [(500, b'{"detail": "boom"}', "Server error"), (200, b'{"jobs": 7}', "violates schema")],
)
def test_the_checks_fail_on_a_5xx_and_on_an_undocumented_body(status, body, why):
    """The check set above is not vacuous: a server that answers 500, or 200 with a body
    outside the schema, fails it."""
    import http.server
    import threading

    class Bad(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (http.server's name)
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Bad)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        case = schema["/v1/jobs"]["GET"].Case(query={})
        with pytest.raises(BaseExceptionGroup) as failed:  # schemathesis's FailureGroup
            case.call_and_validate(base_url=f"http://127.0.0.1:{srv.server_port}",
                                   headers=AUTH, checks=CHECKS, timeout=10)  # fmt: skip
        assert any(why in str(e) for e in failed.value.exceptions), failed.value.exceptions
    finally:
        srv.shutdown()
