"""The models page says, for the served model, what /readyz says of retrieval: ready, or how its
index job failed and which model's index answers meanwhile (in red). Two tiny models on a server
without a worker; their index jobs run in this process
(tests/service/serving/test_unreadable_images.py)."""

from curiosity.service.config import Settings
from tests.service.dashboard.conftest import shot, sign_in
from tests.service.serving.test_unreadable_images import (  # noqa: F401 (run_here: a fixture)
    FAST,
    promote_and_index,
    retrieval_says,
    run_here,
)
from tests.support import Server, record, rest_post, store_tiny_model


def test_the_models_page_says_how_the_served_models_index_job_failed(
    browser,
    tmp_path,
    run_here,  # noqa: F811
    monkeypatch,
):
    from curiosity.service.serving import gallery

    srv = Server(tmp_path, FAST).start()
    context = browser.new_context(viewport={"width": 1360, "height": 900})
    try:
        with srv.client() as c:
            for k in range(4):
                assert (
                    rest_post(c, *record(["grasp", "views", "push", "poke"][k], seed=k)).status_code
                    == 201
                )
            a, b = (
                store_tiny_model(Settings(data_dir=tmp_path), 1),
                store_tiny_model(Settings(data_dir=tmp_path), 2),
            )
            promote_and_index(c, run_here, a)
            ready = retrieval_says(c, lambda t: t.startswith("ready"))
            page = context.new_page()
            page.set_default_timeout(20_000)
            sign_in(page, srv, hash_=f"#models/{a}")
            page.wait_for_selector("#model-retrieval:not([hidden])")
            assert page.inner_text("#model-retrieval") == f"Retrieval: {ready}"

            with monkeypatch.context() as m:
                m.setattr(
                    gallery,
                    "build_index",
                    lambda *a, **k: (_ for _ in ()).throw(RuntimeError("disk full")),
                )
                promote_and_index(c, run_here, b)
            said = retrieval_says(c, lambda t: "failed" in t)
        page.goto(f"{srv.url}/#models/{b}")
        page.reload()
        page.wait_for_selector("#model-retrieval.error-text")
        assert page.inner_text("#model-retrieval") == f"Retrieval: {said}" and f"model {a}" in said
        shot(page, "models-index-job-failed")
        page.goto(f"{srv.url}/#models/{a}")  # a model not served says nothing of retrieval
        page.wait_for_selector(f"#model-detail[data-model-id='{a}']")
        assert page.is_hidden("#model-retrieval")
    finally:
        context.close()
        srv.stop()
