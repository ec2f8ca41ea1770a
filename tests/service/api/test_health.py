"""Liveness and readiness as a load balancer and a start-up script read them: /healthz says which
process answers; /readyz is ready for ingest without a model, and says (and, when asked, answers
503) whether inference and retrieval are ready too."""

import time

import pytest

from curiosity.service.version import __version__
from tests.support import AUTH, NO_WORKER, Server, settings_of, store_tiny_model


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(
        tmp_path_factory.mktemp("health"), NO_WORKER | {"CURIOSITY_MODEL_REFRESH_S": "0.5"}
    ).start()
    yield srv
    srv.stop()


def test_healthz_names_the_service_and_the_process(server):
    with server.client() as c:
        assert c.get("/healthz").json() == {
            "status": "ok",
            "service": "curiosity",
            "version": __version__,
            "pid": server.proc.pid,
        }


def readyz(c, need: str | None = None):
    return c.get("/readyz", params={"for": need} if need else {})


def test_ready_for_ingest_without_a_model_and_says_what_is_not_served(server):
    with server.client() as c:
        r = readyz(c)
        assert r.status_code == 200 and r.json()["ready"] is True
        assert r.json()["ready_for"] == {"ingest": True, "inference": False, "retrieval": False}
        assert "no model is promoted" in r.json()["checks"]["model"]
        for need in ("inference", "retrieval"):
            r = readyz(c, need)
            assert r.status_code == 503 and r.json()["ready"] is False
            assert r.json()["ready_for"]["ingest"] is True
        assert readyz(c, "ingest").status_code == 200
        assert readyz(c, "everything").status_code == 422

        # promoted: inference is ready once this process has loaded it; retrieval waits for its
        # index, which no worker builds here
        model_id = store_tiny_model(settings_of(server.data_dir, server.env))
        assert c.post(f"/models/{model_id}/promote", headers=AUTH).json()["index_job_id"]
        deadline = time.monotonic() + 30
        while readyz(c, "inference").status_code != 200:
            assert time.monotonic() < deadline, readyz(c).json()
            time.sleep(0.2)
        body = readyz(c, "inference").json()
        assert body["ready_for"] == {"ingest": True, "inference": True, "retrieval": False}
        assert body["checks"]["model"] == f"serving model {model_id}"
        assert readyz(c, "retrieval").status_code == 503
        assert "being built" in readyz(c, "retrieval").json()["checks"]["retrieval"]


def test_a_service_started_on_a_port_another_server_holds_is_not_taken_for_it(tmp_path):
    """Another server answers 200 on the port: starting ours fails (the port is in use) instead of
    returning as if that server were ours."""
    import http.server
    import threading

    class Any200(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.end_headers()
            self.wfile.write(b'{"status": "ok", "ready": true}')

        def log_message(self, *args):
            pass

    other = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Any200)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    try:
        for ready in ("/healthz", "/readyz"):
            srv = Server(tmp_path / ready.strip("/"), NO_WORKER, port=other.server_address[1])
            with pytest.raises(RuntimeError, match="is in use"):
                srv.start(timeout=60, ready=ready)
    finally:
        other.shutdown()
