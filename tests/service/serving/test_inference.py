"""Serving the promoted model: /embed, /retrieve, /graspmap over REST and gRPC, promotion while
requests are in flight, batching, the gallery, bad input, and no torch in the API process."""

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import grpc
import numpy as np
import onnx
import pytest

from curiosity.v1 import inference_pb2 as pb
from curiosity.v1 import inference_pb2_grpc as pbg
from curiosity.workers.data import synthetic
from tests.service.jobs.test_jobs import FAST_LEASE, TINY
from tests.support import ADMIN_KEY, Server, png, record, rest_post, wait_job

AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}
TRAIN = TINY | {"evaluate": False}  # models to serve: their figures are not what is tried here


def view_png(obj, seed: int, size: int = 160) -> bytes:
    rng = np.random.default_rng(seed)
    img = synthetic.render(
        obj,
        size,
        (size / 2 + rng.uniform(-8, 8), size / 2 + rng.uniform(-8, 8)),
        float(rng.uniform(0, 180)),
        size / 4,
        rng,
    )
    return cv2.imencode(".png", img)[1].tobytes()


def images(*datas):
    return [("image", (f"{i}.png", d, "image/png")) for i, d in enumerate(datas)]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    srv = Server(
        tmp_path_factory.mktemp("infer"), FAST_LEASE | {"CURIOSITY_MODEL_REFRESH_S": "0.5"}
    ).start()
    objects = synthetic.make_objects(6, np.random.default_rng(0))
    with srv.client() as c:
        for k in range(12):
            rec, imgs = record(["grasp", "push", "poke"][k % 3], seed=k)
            assert rest_post(c, rec, imgs).status_code == 201
        for n, obj in enumerate(objects):  # four views of each object
            rec, _ = record("views", seed=100 + n)
            rec["object_id"] = f"shape-{n}"
            rec["meta"] |= {
                "category": "odd" if n % 2 else "even",
                **({"split": "eval"} if n >= 4 else {}),
            }
            assert (
                rest_post(
                    c, rec, [("view", view_png(obj, 10 * n + v)) for v in range(4)]
                ).status_code
                == 201
            )
        assert (
            c.post("/embed", files=images(png()), headers=AUTH).status_code == 503
        )  # nothing promoted yet
        assert "no model is promoted" in c.get("/readyz").json()["checks"]["model"]
        assert inference_health(srv) == "NOT_SERVING"  # as /readyz says
        model_ids = []
        for seed in (0, 1):
            job = wait_job(
                c, c.post("/jobs/train", json=TRAIN | {"seed": seed}, headers=AUTH).json()["job_id"]
            )
            assert job["status"] == "succeeded", job["error"]
            model_ids.append(job["model_id"])
        promote(c, model_ids[0])
        yield srv, c, model_ids, objects
    srv.stop()


def inference_health(srv) -> str:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(srv.grpc_target) as channel:
        answer = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service="curiosity.v1.InferenceService"), timeout=10
        )
    return health_pb2.HealthCheckResponse.ServingStatus.Name(answer.status)


def promote(c, model_id):
    r = c.post(f"/models/{model_id}/promote", headers=AUTH)
    assert r.status_code == 200
    if r.json()["index_job_id"]:
        assert wait_job(c, r.json()["index_job_id"])["status"] == "succeeded"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        r = c.post("/retrieve", files=images(png()), headers=AUTH)
        if r.status_code == 200 and r.json()["model_id"] == model_id:
            return
        time.sleep(0.2)
    raise TimeoutError(r.text)


def test_registry_lists_models_with_their_verification(served):
    srv, c, (a, b), _ = served
    listing = c.get("/models", headers=AUTH).json()
    assert listing["promoted"] == a and {m["id"] for m in listing["items"]} == {a, b}
    model = c.get(f"/models/{a}", headers=AUTH).json()
    v = model["verification"]
    assert (
        v["embed_ort_vs_torch"] <= 1e-4
        and v["grasp_ort_vs_torch"] <= 1e-4
        and v["grasp_dense_vs_patches"] <= 1e-4
    )
    assert set(model["artifacts"]) == {"embed.onnx", "grasp.onnx"}
    onnx_bytes = c.get(f"/models/{a}/artifacts/embed.onnx", headers=AUTH).content
    import onnx

    meta = {p.key: p.value for p in onnx.load_from_string(onnx_bytes).metadata_props}
    assert meta["model_id"] == a and meta["preset"] == "tiny" and "normalisation" in meta
    assert c.get(f"/models/{a}/artifacts/nope", headers=AUTH).status_code == 404


def test_embed_batches_and_returns_each_caller_its_own_vectors(served):
    srv, c, _, objects = served
    datas = [view_png(objects[i % 6], 1000 + i) for i in range(12)]
    alone = [
        np.array(c.post("/embed", files=images(d), headers=AUTH).json()["embeddings"][0])
        for d in datas
    ]

    def call(d):
        with srv.client() as client:
            return np.array(
                client.post("/embed", files=images(d), headers=AUTH).json()["embeddings"][0]
            )

    with ThreadPoolExecutor(12) as pool:
        together = list(pool.map(call, datas))
    for x, y in zip(alone, together):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    out = c.post("/embed?normalize=true", files=images(*datas[:3]), headers=AUTH).json()
    assert len(out["embeddings"]) == 3 and len(out["embeddings"][0]) == out["dim"]
    np.testing.assert_allclose(np.linalg.norm(out["embeddings"], axis=1), 1.0, rtol=1e-5)


def test_retrieval_finds_the_other_views_of_the_object(served):
    srv, c, _, objects = served
    hits = 0
    for n, obj in enumerate(objects):
        neighbors = c.post(
            "/retrieve?k=4", files=images(view_png(obj, 5000 + n)), headers=AUTH
        ).json()["neighbors"]
        assert len(neighbors) == 4 and neighbors[0]["score"] >= neighbors[-1]["score"]
        hits += sum(nb["object_id"] == f"shape-{n}" for nb in neighbors)
    assert hits >= 0.6 * 4 * len(objects)  # most of each object's four stored views come back


def test_gallery_keeps_up_with_new_records(served):
    srv, c, _, objects = served
    fresh = png(90, 90, seed=424242)
    rec, _ = record("grasp", seed=424242)
    assert rest_post(c, rec, [("image", fresh)]).status_code == 201
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        top = c.post("/retrieve?k=1", files=images(fresh), headers=AUTH).json()["neighbors"][0]
        if top["interaction_id"] == rec["id"]:
            assert top["score"] == pytest.approx(1.0, abs=1e-4)
            return
        time.sleep(0.3)
    raise AssertionError("a new record never reached the gallery")


def test_graspmap_json_and_overlay(served):
    srv, c, _, objects = served
    scene = view_png(objects[3], 77, size=240)
    out = c.post("/graspmap", files=images(scene), headers=AUTH).json()
    assert out["shape"][0] == 18 and out["angles_deg"] == [10.0 * a for a in range(18)]
    # the cpu recipe's turned head (the tiny preset's too) is served as its distilled 18-bin
    # student: one pass a map
    grasp_onnx = c.get(f"/models/{out['model_id']}/artifacts/grasp.onnx", headers=AUTH).content
    meta = {p.key: p.value for p in onnx.load_from_string(grasp_onnx).metadata_props}
    assert (
        meta["grasp_angles"] == "bins"
        and json.loads(meta["grasp_distilled"])["teacher"]["grasp_angles"] == "turned"
    )
    probs = np.array(out["probabilities"]).reshape(
        out["shape"]
    )  # flat, row-major over shape (as on gRPC)
    assert probs.size == np.prod(out["shape"]) and ((0 <= probs) & (probs <= 1)).all()
    assert out["best"]["p"] == pytest.approx(probs.max(), abs=1e-4)
    # the answer's probabilities are rounded to 5 decimals: the best grasp is one of the cells
    # that round to the max
    best = {
        (out["angles_deg"][a], out["offset"] + out["stride"] * j, out["offset"] + out["stride"] * i)
        for a, i, j in zip(*np.nonzero(probs == probs.max()))
    }
    assert (out["best"]["theta_deg"], out["best"]["u"], out["best"]["v"]) in best

    r = c.post("/graspmap?format=png", files=images(scene), headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    overlay = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    # drawn at twice its size (the short side at least overlay.MIN_SIDE), its colour bar beside it
    assert overlay.shape[0] == 480 and overlay.shape[1] > 480 and overlay.shape[2] == 3
    aligned = c.post("/graspmap?format=heatmap", files=images(scene), headers=AUTH)
    assert aligned.status_code == 200 and aligned.headers["content-type"] == "image/png"
    assert cv2.imdecode(np.frombuffer(aligned.content, np.uint8), cv2.IMREAD_UNCHANGED).shape == (
        240,
        240,
        4,
    )


@pytest.mark.parametrize(
    "call,word",
    [
        (
            lambda c: c.post("/embed", files=images(b"not an image at all"), headers=AUTH),
            "PNG or JPEG",
        ),
        (
            lambda c: c.post("/graspmap", files=images(png(64, 48)), headers=AUTH),
            "smaller than one grasp patch",
        ),
        (lambda c: c.post("/retrieve?k=0", files=images(png()), headers=AUTH), "k"),
        (lambda c: c.post("/retrieve?k=5000", files=images(png()), headers=AUTH), "k"),
        (lambda c: c.post("/retrieve", json={"embedding": [0.5] * 7}, headers=AUTH), "embedding"),
        (lambda c: c.post("/retrieve", json={"embedding": "x"}, headers=AUTH), "embedding"),
        (lambda c: c.post("/graspmap?format=gif", files=images(png()), headers=AUTH), "format"),
        (
            lambda c: c.post(
                "/embed", files=[("picture", ("a.png", png(), "image/png"))], headers=AUTH
            ),
            "picture",
        ),
    ],
)
def test_bad_input_is_a_named_4xx(served, call, word):
    r = call(served[1])
    assert 400 <= r.status_code < 500 and r.headers["content-type"] == "application/problem+json"
    assert word in r.json()["detail"], r.text


def test_retrieve_by_embedding_matches_retrieve_by_image(served):
    srv, c, _, objects = served
    data = view_png(objects[0], 9000)
    vector = c.post("/embed", files=images(data), headers=AUTH).json()["embeddings"][0]
    by_image = c.post("/retrieve?k=5", files=images(data), headers=AUTH).json()["neighbors"]
    by_vector = c.post("/retrieve", json={"embedding": vector, "k": 5}, headers=AUTH).json()[
        "neighbors"
    ]
    assert [n["sha256"] for n in by_image] == [n["sha256"] for n in by_vector]


def test_rest_and_grpc_give_the_same_answers(served):
    srv, c, (a, _), objects = served
    data = view_png(objects[1], 31337, size=200)
    with grpc.insecure_channel(srv.grpc_target) as channel:
        stub = pbg.InferenceServiceStub(channel)
        md = [("authorization", f"Bearer {ADMIN_KEY}")]
        g_embed = stub.Embed(pb.EmbedRequest(images=[data]), metadata=md, timeout=30)
        g_near = stub.Retrieve(pb.RetrieveRequest(image=data, k=5), metadata=md, timeout=30)
        g_map = stub.GraspMap(pb.GraspMapRequest(image=data), metadata=md, timeout=30)
        with pytest.raises(grpc.RpcError) as e:
            stub.Retrieve(
                pb.RetrieveRequest(embedding=pb.Embedding(values=[1.0, 2.0])),
                metadata=md,
                timeout=30,
            )
        assert (
            e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "embedding" in e.value.details()
        )
        with pytest.raises(grpc.RpcError) as e:
            stub.Embed(pb.EmbedRequest(images=[data]), timeout=30)
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    r_embed = c.post("/embed", files=images(data), headers=AUTH).json()
    r_near = c.post("/retrieve?k=5", files=images(data), headers=AUTH).json()
    r_map = c.post("/graspmap", files=images(data), headers=AUTH).json()
    assert g_embed.model_id == r_embed["model_id"] == a and g_embed.dim == r_embed["dim"]
    np.testing.assert_allclose(
        g_embed.embeddings[0].values, r_embed["embeddings"][0], rtol=1e-5, atol=1e-6
    )
    assert [n.sha256 for n in g_near.neighbors] == [n["sha256"] for n in r_near["neighbors"]]
    assert list(g_map.shape) == r_map["shape"]
    assert list(g_map.shape) == r_map["shape"] and len(g_map.probabilities) == len(
        r_map["probabilities"]
    )
    np.testing.assert_allclose(
        np.array(g_map.probabilities), np.array(r_map["probabilities"]), atol=1e-4
    )
    best = r_map["best"]
    # the wire's pixel coordinates are 32-bit floats, REST's JSON numbers 64-bit
    assert (g_map.best.u, g_map.best.v, g_map.best.theta_deg) == pytest.approx(
        (best["u"], best["v"], best["theta_deg"]), rel=1e-6
    )


def test_promote_while_requests_are_in_flight(served):
    srv, c, (a, b), _ = served
    stop, results = threading.Event(), []

    def hammer():
        with srv.client() as client:
            while not stop.is_set():
                r = client.post("/embed", files=images(png(seed=7)), headers=AUTH)
                results.append((r.status_code, r.json().get("model_id")))

    threads = [threading.Thread(target=hammer) for _ in range(4)]
    for t in threads:
        t.start()
    try:
        while len(results) < 8:
            time.sleep(0.05)
        promote(c, b)
        time.sleep(1.0)
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert results and all(code == 200 for code, _ in results), {code for code, _ in results}
    served_models = [m for _, m in results]
    assert served_models[0] == a and served_models[-1] == b
    assert c.get("/readyz").json()["checks"]["model"] == f"serving model {b}"
    promote(c, a)


def test_the_api_process_never_loads_torch(served):
    srv = served[0]
    maps = open(f"/proc/{srv.proc.pid}/maps").read()
    assert "onnxruntime" in maps  # it did serve
    assert "libtorch" not in maps and "torch/lib" not in maps


def test_keys_need_the_infer_scope(served):
    c = served[1]
    assert c.post("/embed", files=images(png())).status_code == 401


def test_grpc_health_serves_inference_once_a_model_is_promoted(served):
    srv, *_ = served
    deadline = time.monotonic() + 10
    while inference_health(srv) != "SERVING":
        assert time.monotonic() < deadline, "InferenceService never became SERVING"
        time.sleep(0.2)


def test_retrieval_options_exclude_self_filters_and_a_threshold(served):
    srv, c, _, objects = served
    stored = c.get("/interactions", params={"object_id": "shape-2"}, headers=AUTH).json()["items"][
        0
    ]
    own = stored["images"][0]["sha256"]
    image = c.get(f"/blobs/{own}", headers=AUTH).content
    retrieve = lambda **params: c.post(
        "/retrieve",
        params={"k": 8, **params},
        files=images(image),  # noqa: E731
        headers=AUTH,
    ).json()["neighbors"]
    assert retrieve()[0]["sha256"] == own and retrieve()[0]["interaction_id"] == stored["id"]
    others = retrieve(exclude_self="true")
    assert others and all(n["interaction_id"] != stored["id"] for n in others)

    assert {n["object_id"] for n in retrieve(object_id="shape-3")} == {"shape-3"}
    assert {n["kind"] for n in retrieve(kind="views")} == {"views"}
    assert {n["category"] for n in retrieve(category="odd")} == {"odd"}
    evals = retrieve(split="eval", k=20)
    assert len(evals) == 8 and {n["object_id"] for n in evals} == {
        "shape-4",
        "shape-5",
    }  # 2 objects x 4 views
    assert retrieve(robot_id="nobody") == []
    scores = [n["score"] for n in retrieve(k=20)]
    cut = sorted(scores)[len(scores) // 2]
    assert [n["score"] for n in retrieve(k=20, min_score=cut)] == [s for s in scores if s >= cut]

    vector = c.post("/embed", files=images(image), headers=AUTH).json()["embeddings"][0]
    by_vector = c.post(
        "/retrieve",
        json={"embedding": vector, "k": 5, "exclude_interaction_id": stored["id"], "kind": "views"},
        headers=AUTH,
    ).json()["neighbors"]
    assert by_vector and all(
        n["interaction_id"] != stored["id"] and n["kind"] == "views" for n in by_vector
    )
    bad = c.post("/retrieve", json={"embedding": vector, "colour": "red"}, headers=AUTH)
    assert bad.status_code == 422 and "colour" in bad.json()["detail"]

    with grpc.insecure_channel(srv.grpc_target) as channel:
        stub = pbg.InferenceServiceStub(channel)
        md = [("authorization", f"Bearer {ADMIN_KEY}")]
        g = stub.Retrieve(
            pb.RetrieveRequest(
                image=image, k=8, exclude_self=True, filter=pb.RetrieveFilter(category="even")
            ),
            metadata=md,
            timeout=30,
        )
    rest = retrieve(exclude_self="true", category="even")
    assert [n.sha256 for n in g.neighbors] == [n["sha256"] for n in rest] and rest
    assert {n.category for n in g.neighbors} == {"even"} and {n.kind for n in g.neighbors} == {
        "views"
    }


def test_metrics_after_jobs_and_requests(served):
    srv, c, _, objects = served
    served_id = c.get("/models", headers=AUTH).json()["promoted"]
    assert (
        c.post(
            "/embed", files=images(view_png(objects[0], 99), view_png(objects[1], 98)), headers=AUTH
        ).status_code
        == 200
    )
    with grpc.insecure_channel(srv.grpc_target) as channel:
        pbg.InferenceServiceStub(channel).Embed(
            pb.EmbedRequest(images=[view_png(objects[0], 97)]),
            metadata=[("authorization", f"Bearer {ADMIN_KEY}")],
            timeout=30,
        )
    assert (
        c.post(
            "/graspmap", files=images(view_png(objects[3], 5, size=240)), headers=AUTH
        ).status_code
        == 200
    )
    text = c.get("/metrics").text

    def value(line_start: str) -> float:
        lines = [line for line in text.splitlines() if line.startswith(line_start)]
        assert lines, f"no {line_start} in /metrics"
        return float(lines[0].rsplit(" ", 1)[1])

    assert value('curiosity_jobs{kind="train",status="succeeded"}') == 2
    assert value('curiosity_job_duration_seconds_count{kind="train",status="succeeded"}') == 2
    bound = 'curiosity_job_duration_seconds_bucket{kind="train",le="+Inf",status="succeeded"}'
    assert value(bound) == 2
    assert value('curiosity_job_duration_seconds_sum{kind="train",status="succeeded"}') > 0
    assert value('curiosity_jobs{kind="index",status="succeeded"}') >= 1
    assert (
        value('curiosity_inference_seconds_count{endpoint="embed",outcome="ok"}') >= 2
    )  # REST and gRPC
    assert value('curiosity_inference_seconds_count{endpoint="retrieve",outcome="ok"}') >= 1
    assert (
        value("curiosity_embed_batch_images_count") >= 1
        and value("curiosity_embed_batch_images_sum") >= 3
    )
    assert (
        value("curiosity_gallery_images") > 0
        and value("curiosity_gallery_search_seconds_count") >= 1
    )
    assert value(f'curiosity_served_model_info{{model_id="{served_id}"}}') == 1
    # a grasp map's latency by image size: 240x240 is within 320x240's pixels
    assert value('curiosity_graspmap_seconds_count{size="320x240"}') >= 1
    assert (
        value(
            'curiosity_grpc_requests_total{code="OK",method="/curiosity.v1.InferenceService/Embed"}'
        )
        >= 1
    )
    assert (
        "curiosity_training_steps_per_second" in text
        and "curiosity_store_process_restarts_total" in text
    )


def test_deleted_and_quarantined_records_are_never_retrieved(served):
    """Records quarantined or deleted after their images went into the gallery (the index built at
    promotion, or the images this process added since) are never answered again, by image, by
    vector, with a filter, over REST and gRPC, and the index is not rebuilt for it."""
    srv, c, _, objects = served
    built = c.get("/interactions", params={"kind": "grasp", "limit": 2}, headers=AUTH).json()[
        "items"
    ]  # the first
    added = []
    for n in range(2):
        rec, _ = record("grasp", seed=515_000 + n)
        assert rest_post(c, rec, [("image", png(90, 90, seed=515_000 + n))]).status_code == 201
        added.append(rec["id"])
    records = [r["id"] for r in built] + added
    image_of = {}
    for rid in records:
        sha = c.get(f"/interactions/{rid}", headers=AUTH).json()["images"][0]["sha256"]
        image_of[rid] = c.get(f"/blobs/{sha}", headers=AUTH).content
    deadline = time.monotonic() + 30
    # every one of them is answered first for its own image (the two new ones once added)
    while True:
        tops = {
            rid: c.post("/retrieve?k=1", files=images(image_of[rid]), headers=AUTH).json()[
                "neighbors"
            ][0]
            for rid in records
        }
        if all(tops[rid]["interaction_id"] == rid for rid in records):
            break
        assert time.monotonic() < deadline, tops
        time.sleep(0.3)
    index_jobs = c.get("/jobs", params={"limit": 500}, headers=AUTH).json()["items"]
    quarantined, deleted = {records[0], records[2]}, {records[1], records[3]}
    for rid in quarantined:
        assert (
            c.post(
                f"/interactions/{rid}/quarantine", json={"reason": "test"}, headers=AUTH
            ).status_code
            == 200
        )
    for rid in deleted:
        assert c.delete(f"/interactions/{rid}", headers=AUTH).status_code == 200
    md = [("authorization", f"Bearer {ADMIN_KEY}")]
    with grpc.insecure_channel(srv.grpc_target) as channel:
        stub = pbg.InferenceServiceStub(channel)
        for rid in records:
            data = image_of[rid]
            by_image = c.post("/retrieve?k=10", files=images(data), headers=AUTH).json()[
                "neighbors"
            ]
            by_kind = c.post("/retrieve?k=10&kind=grasp", files=images(data), headers=AUTH).json()[
                "neighbors"
            ]
            vector = c.post("/embed", files=images(data), headers=AUTH).json()["embeddings"][0]
            by_vector = c.post(
                "/retrieve", json={"embedding": vector, "k": 10}, headers=AUTH
            ).json()["neighbors"]
            g = stub.Retrieve(
                pb.RetrieveRequest(image=data, k=10), metadata=md, timeout=30
            ).neighbors
            g_kind = stub.Retrieve(
                pb.RetrieveRequest(image=data, k=10, filter=pb.RetrieveFilter(kind="grasp")),
                metadata=md,
                timeout=30,
            ).neighbors
            gone = set(records)
            for answer in (by_image, by_vector, g):
                ids = [
                    n["interaction_id"] if isinstance(n, dict) else n.interaction_id for n in answer
                ]
                assert len(ids) == 10 and not set(ids) & gone, (rid, ids)
            for answer in (by_kind, g_kind):
                ids = [
                    n["interaction_id"] if isinstance(n, dict) else n.interaction_id for n in answer
                ]
                kinds = {n["kind"] if isinstance(n, dict) else n.kind for n in answer}
                assert ids and kinds == {"grasp"} and not set(ids) & gone, (rid, ids)
            assert all(
                set(n)
                <= {
                    "interaction_id",
                    "object_id",
                    "sha256",
                    "score",
                    "kind",
                    "robot_id",
                    "split",
                    "category",
                }
                for n in by_image
            )  # nothing internal answered
            assert [n["sha256"] for n in by_image] == [n.sha256 for n in g]
    assert (
        c.get("/jobs", params={"limit": 500}, headers=AUTH).json()["items"] == index_jobs
    )  # no job rebuilt it


def test_sweep_keeps_the_models_retrieval_index(served):
    """The gallery's index and row table are blobs a model refers to: never orphans."""
    from curiosity.service.config import Settings
    from curiosity.service.storage.blobs import make_blob_store
    from curiosity.service.storage.db import Database
    from curiosity.service.storage.sweep import sweep_orphans

    srv, c, _, _ = served
    promoted = c.get("/models", headers=AUTH).json()["promoted"]
    gallery = c.get(f"/models/{promoted}", headers=AUTH).json()["gallery"]
    settings = Settings(data_dir=srv.data_dir, auto_migrate=False)
    db = Database(settings)
    try:
        with db.session() as session:
            would = sweep_orphans(session, make_blob_store(settings), grace_s=0, dry_run=True)
    finally:
        db.dispose()
    assert gallery["index"] not in would and gallery["rows"] not in would
    assert c.post("/retrieve?k=1", files=images(png()), headers=AUTH).status_code == 200
