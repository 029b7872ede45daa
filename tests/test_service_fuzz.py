"""Property-based fuzz of the job service from its own OpenAPI schema (schemathesis v4 CLI against a real
server on 127.0.0.1): no 5xx, every response conforms to the documented schema.

Bounded: coverage phase (deterministic boundary / wrong-type cases, ~620) + the schema example +
fuzzing (10 per operation) + a few stateful scenarios through the POST /jobs links: ~750 cases, ~10-20 s.
"""
from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from service_fixtures import make_server  # noqa: F401  (fixture)

pytestmark = pytest.mark.slow


def _schemathesis() -> list[str]:
    exe = shutil.which("schemathesis")
    if exe:
        return [exe]
    pytest.importorskip("schemathesis")
    return [sys.executable, "-m", "schemathesis.cli"]


def test_openapi_fuzz_no_5xx_no_schema_violations(make_server, tmp_path):
    # small limits so that any valid scene the fuzzer stumbles on runs in well under a second
    s = make_server(max_particles=500, max_steps=2000, max_queued=5, max_body_bytes=64 * 1024)
    assert s.url.startswith("http://127.0.0.1:")
    cmd = [*_schemathesis(), "run", f"{s.url}/openapi.json", "--url", s.url,
           "--checks", "not_a_server_error,response_schema_conformance",
           "--phases", "examples,coverage,fuzzing,stateful", "--max-examples", "10", "--seed", "20261213",
           "--workers", "1", "--request-timeout", "20", "--suppress-health-check", "all",
           "--max-failures", "5", "--report", "junit", "--report-dir", str(tmp_path / "report")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=str(tmp_path))
    out = r.stdout[-8000:] + r.stderr[-2000:]
    assert r.returncode == 0, out
    assert " passed" in out and "generated" in out, out
    # the server is still fine and never logged an unhandled error
    assert s.client.get("/health").status_code == 200
    log = s.log_path.read_text(errors="replace")
    assert "unhandled error" not in log and "Traceback" not in log, log
