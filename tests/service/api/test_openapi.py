"""The OpenAPI document is the contract: a bearer scheme, bodies Swagger can send (files too),
response models, problem+json errors with the statuses each route answers, human summaries; and
/docs and /redoc work with no network beyond the service. Keys are made over REST by an admin."""

import pytest

from tests.support import ADMIN_KEY, NO_WORKER, Server

AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}
PROBLEM = "application/problem+json"
OPEN = {"/healthz", "/readyz", "/metrics", "/problems", "/problems/{slug}"}


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("openapi"), NO_WORKER).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def spec(live):
    with live.client() as c:
        return c.get("/openapi.json").json()


def operations(spec):
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            yield path, method, op


def ref_name(schema: dict) -> str:
    return schema.get("$ref", "").rsplit("/", 1)[-1]


def test_every_route_behind_a_key_uses_the_bearer_scheme(spec):
    ((name, scheme),) = spec["components"]["securitySchemes"].items()
    assert name == "bearer" and scheme["type"] == "http" and scheme["scheme"] == "bearer"
    for path, method, op in operations(spec):
        headers = [p["name"].lower() for p in op.get("parameters", []) if p["in"] == "header"]
        assert "authorization" not in headers, (method, path)
        assert (op.get("security") == [{"bearer": []}]) == (path not in OPEN), (method, path)


def test_every_route_has_a_summary_and_a_response_model(spec):
    for path, method, op in operations(spec):
        summary = op.get("summary", "")
        assert summary and not summary.startswith(("Get ", "Post ", "Delete ")), (
            method,
            path,
            summary,
        )
        ok = [op["responses"][s] for s in op["responses"] if s.startswith("2")]
        assert ok, (method, path)
        content = ok[0].get("content", {})
        assert content, (method, path)
        for media, body in content.items():
            schema = body.get("schema", {})
            if media == "application/json":  # a named model, not a free object
                assert ref_name(schema), (method, path, schema)
            else:
                assert schema.get("type") == "string", (method, path, media)


def test_errors_are_documented_as_problems(spec):
    assert set(spec["components"]["schemas"]["Problem"]["required"]) >= {
        "type",
        "title",
        "status",
        "detail",
    }
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    for path, method, op in operations(spec):
        for status, answer in op["responses"].items():
            if status.startswith("4"):
                assert list(answer["content"]) == [PROBLEM], (method, path, status)
                assert ref_name(answer["content"][PROBLEM]["schema"]) == "Problem"
        if path not in OPEN:
            assert {"401", "403"} <= set(op["responses"]), (method, path)
    answers = lambda method, path: set(spec["paths"][path][method]["responses"])  # noqa: E731
    assert {"409", "413", "415", "422", "503"} <= answers("post", "/interactions")
    assert {"404"} <= answers("get", "/jobs/{job_id}") and {"404", "409"} <= answers(
        "post", "/jobs/{job_id}/cancel"
    )
    for path in ("/embed", "/retrieve", "/graspmap"):
        assert {"413", "415", "422", "503"} <= answers("post", path)


@pytest.mark.parametrize(
    "path, parts",
    [
        ("/interactions", {"record", "image", "image_before", "image_after", "view"}),
        ("/embed", {"image"}),
        ("/retrieve", {"image"}),
        ("/graspmap", {"image"}),
    ],
)
def test_multipart_bodies_name_their_file_parts(spec, path, parts):
    body = spec["paths"][path]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert set(body["properties"]) == parts
    for name, part in body["properties"].items():
        one = part.get("items", part)
        assert one["type"] == "string" and (name == "record" or one["format"] == "binary"), (
            path,
            name,
        )


def test_json_bodies_are_the_real_models(spec):
    body = lambda path: spec["paths"][path]["post"]["requestBody"]["content"]["application/json"][
        "schema"
    ]  # noqa: E731
    assert ref_name(body("/jobs/train")) == "TrainJobIn"
    train = spec["components"]["schemas"]["TrainJobIn"]
    assert {"preset", "tasks", "stage1_iters", "stage2_cycles", "batch_size", "seed"} <= set(
        train["properties"]
    )
    assert (
        ref_name(body("/jobs/study")) == "StudyJobIn"
        and ref_name(body("/retrieve")) == "RetrieveQuery"
    )
    assert ref_name(body("/keys")) == "KeyIn"


def test_study_table_is_markdown_or_csv(spec):
    content = spec["paths"]["/studies/{study_id}/table"]["get"]["responses"]["200"]["content"]
    assert set(content) == {"text/markdown", "text/csv"}


def test_docs_and_redoc_assets_are_served_here(live):
    with live.client() as c:
        for page, assets in (
            ("/docs", ["swagger-ui-bundle.js", "swagger-ui.css"]),
            ("/redoc", ["redoc.standalone.js"]),
        ):
            html = c.get(page).text
            assert "cdn" not in html.lower() and "fonts.googleapis" not in html
            assert c.head(page).status_code == 200
            for name in assets:
                assert f"/docs/assets/{name}" in html
                r = c.get(f"/docs/assets/{name}")
                assert r.status_code == 200 and len(r.content) > 10_000
                assert (
                    "cdn.redoc.ly" not in r.text
                )  # ReDoc's footer logo, served from its CDN, is left out
        assert c.get("/docs/assets/../../etc/passwd").status_code == 404


def test_swagger_ui_renders_offline_with_an_authorize_button(live, browser):
    page = browser.new_page()
    elsewhere = []

    def only_the_service(route):  # everything not from the service fails, as it would offline
        if route.request.url.startswith(live.url):
            return route.continue_()
        elsewhere.append(route.request.url)
        return route.abort()

    try:
        page.route("**/*", only_the_service)
        page.goto(live.url + "/docs")
        page.locator(".opblock").first.wait_for(timeout=30_000)
        assert page.locator("button.authorize").count() == 1
        assert page.locator(".opblock").count() >= 25
    finally:
        page.close()
    assert elsewhere == []


def test_admins_make_list_and_revoke_keys_over_rest(live):
    with live.client() as c:
        made = c.post("/keys", json={"scopes": ["ingest"], "name": "robot 9"}, headers=AUTH)
        assert made.status_code == 201 and made.json()["secret"].startswith("cur_")
        secret, key_id = made.json()["secret"], made.json()["id"]
        robot = {"Authorization": f"Bearer {secret}"}
        assert c.get("/stats", headers=robot).status_code == 200
        assert c.get("/keys", headers=robot).status_code == 403  # not an admin
        listed = [k for k in c.get("/keys", headers=AUTH).json()["items"] if k["id"] == key_id]
        assert listed and listed[0]["scopes"] == ["ingest"] and "secret" not in listed[0]
        assert c.delete(f"/keys/{key_id}", headers=AUTH).json()["revoked_at"]
        assert c.get("/stats", headers=robot).status_code == 401
        bad = c.post("/keys", json={"scopes": ["root"]}, headers=AUTH)
        assert (
            bad.status_code == 422
            and bad.headers["content-type"] == PROBLEM
            and "scopes" in bad.json()["detail"]
        )
        assert c.delete("/keys/99999", headers=AUTH).status_code == 404


def test_requests_carry_an_id(live):
    with live.client() as c:
        assert (
            c.get("/healthz", headers={"X-Request-ID": "abc-123"}).headers["x-request-id"]
            == "abc-123"
        )
        assert len(c.get("/healthz").headers["x-request-id"]) == 32


def test_operations_have_readable_ids_and_tags_that_say_their_area(spec):
    ids = [op["operationId"] for _, _, op in operations(spec)]
    assert len(ids) == len(set(ids)) and all(
        i.isidentifier() and not i.endswith(("_get", "_post")) for i in ids
    ), ids
    assert spec["paths"]["/interactions"]["post"]["operationId"] == "post_interaction"
    described = {t["name"] for t in spec["tags"] if t.get("description")}
    assert {tag for _, _, op in operations(spec) for tag in op["tags"]} <= described


def test_what_any_route_can_answer_is_documented(spec):
    """500 everywhere; the body's bounds (408, 413) where there is a body; 507 where it writes;
    429 where a job starts; /metrics in Prometheus' text format."""
    for path, method, op in operations(spec):
        answers = set(op["responses"])
        assert "500" in answers, (method, path)
        if "requestBody" in op:
            assert {"408", "413"} <= answers, (method, path)
        if method in ("post", "delete"):
            assert "507" in answers, (method, path)
    assert "429" in spec["paths"]["/jobs/train"]["post"]["responses"]
    assert list(spec["paths"]["/metrics"]["get"]["responses"]["200"]["content"])[0].startswith(
        "text/plain"
    )


def test_a_problems_type_is_a_path_here_that_says_what_it_means(live):
    with live.client() as c:
        answer = c.post(
            "/interactions", content=b"{}", headers={**AUTH, "Content-Type": "application/json"}
        )
        assert answer.status_code == 415
        body = answer.json()
        assert body["type"] == "/problems/unsupported-media-type"
        assert body["detail"].count("multipart/form-data") == 1 and "docs/" not in body["detail"], (
            body["detail"]
        )
        meaning = c.get(body["type"]).json()
        assert (meaning["title"], meaning["status"]) == (body["title"], 415) and meaning["meaning"]
        listed = {p["type"] for p in c.get("/problems").json()["problems"]}
        assert {
            "/problems/invalid-input",
            "/problems/not-found",
            "/problems/insufficient-storage",
        } <= listed
        missing = c.get("/problems/no-such-thing")
        assert missing.status_code == 404 and missing.json()["type"] == "/problems/not-found"
