import numpy as np
import pytest
import torch

from curiosity.workers import evaluate
from curiosity.workers.data.arrays import EvalData, target_stats
from curiosity.workers.network import build_model


def _retrieval_case():
    # 3 objects x 3 views; view 0 is the query. Categories: objects 0, 1 -> 0; object 2 -> 1.
    f = {
        (0, 0): [1, 0, 0],
        (0, 1): [1, 0.3, 0],
        (0, 2): [0, 0, -1],
        (1, 0): [0, 1, 0],
        (1, 1): [1, 0.1, 0],
        (1, 2): [0, 1, 0.05],
        (2, 0): [0, 0, 1],
        (2, 1): [0, 0.1, 1],
        (2, 2): [0.2, 0, 1],
    }
    keys = sorted(f)
    feats = np.array([f[k] for k in keys], float)
    objs = np.array([k[0] for k in keys])
    return feats, objs, np.array([0, 0, 1])[objs], np.array([k[1] for k in keys])


def test_every_image_is_a_query_against_all_the_others():
    feats, objs, cats, _ = _retrieval_case()
    s = evaluate.query_scores(feats, objs, cats, ks=(1, 2))
    inst = s["instance"]
    # (0, 0) and (0, 1) both find (1, 1) first; (1, 1) finds object 0's views first
    assert inst["recall@1"].tolist() == [0, 0, 1, 1, 0, 1, 1, 1, 1]
    assert inst["recall@2"][:2].tolist() == [1, 1]
    # AP of (0, 0): ranking (1, 1), (0, 1), (2, 2), then (0, 2) first of the ties
    # at 0: (1/2 + 2/4) / 2
    assert inst["mAP"][0] == pytest.approx((1 / 2 + 2 / 4) / 2)
    # category level leaves the query's own object out: (2, *) is the only object of its category
    cat = s["category"]
    assert (
        np.isnan(cat["mAP"][6:]).all() and cat["recall@1"][3] == 1
    )  # (1, 0)'s nearest other is (0, 0)
    # cosine: the scale of a vector does not matter
    noisy = feats + np.random.default_rng(0).normal(0, 0.01, feats.shape)  # no ties
    np.testing.assert_allclose(
        evaluate.query_scores(noisy * np.arange(1, 10)[:, None], objs, cats)["instance"]["mAP"],
        evaluate.query_scores(noisy, objs, cats)["instance"]["mAP"],
    )


def test_intervals_resample_objects_and_paired_differences_decide():
    rng = np.random.default_rng(0)
    good = rng.uniform(0.6, 0.9, 200)
    mean, lo, hi = evaluate.bootstrap_mean(good)
    assert lo < mean < hi and hi - lo < 0.05 and mean == pytest.approx(good.mean())
    assert (
        evaluate.bootstrap_mean(np.array([np.nan, 1.0, 1.0]))[0] == 1.0
    )  # objects without a score drop out

    def method(per_obj):
        return {"per_object": {level: {"mAP": per_obj} for level in evaluate.LEVELS}}

    better, noisy = good + 0.05, good + rng.normal(0, 0.3, 200)
    assert evaluate.compare(method(better), method(good))["instance"]["mAP"]["verdict"] == "beats"
    assert evaluate.compare(method(good), method(better))["instance"]["mAP"]["verdict"] == "loses"
    c = evaluate.compare(method(noisy), method(good))["instance"]["mAP"]
    assert c["verdict"] == "inside the noise" and c["low"] < 0 < c["high"]


def test_linear_probe_separable_vs_noise():
    rng = np.random.default_rng(0)
    cats = np.repeat([0, 1, 2], 12)
    objs = np.repeat(np.arange(9), 4)  # 3 objects per category, 4 views each
    feats = np.eye(3)[cats] + rng.normal(0, 0.05, (36, 3))
    assert evaluate.linear_probe(feats, cats, objs) == 1.0
    noise = rng.normal(size=(36, 3))
    assert evaluate.linear_probe(noise, cats, objs) < 0.7
    with pytest.raises(ValueError, match="2 objects per category"):
        evaluate.linear_probe(feats, cats, np.arange(36) // 12)


def test_colour_histogram():
    imgs = np.zeros((3, 4, 4, 3), np.uint8)
    imgs[0, ..., 0] = 255  # red
    imgs[1, ..., 2] = 255  # blue
    imgs[2, :2, :, 0] = 255  # half red, half black
    h = evaluate.colour_histogram(imgs, bins=8)
    assert h.shape == (3, 512)
    assert h[0, 7 * 64] == 1.0 and h[1, 7] == 1.0
    assert h[2, 7 * 64] == pytest.approx(np.sqrt(0.5)) and h[2, 0] == pytest.approx(np.sqrt(0.5))
    np.testing.assert_allclose(np.linalg.norm(h, axis=1), 1.0)


def test_head_metrics_known_answers(tiny_cfg, tiny_data):
    m = build_model(tiny_cfg.replace(poke_target="line"))  # the paper's poke line, two outputs
    with (
        torch.no_grad()
    ):  # grasp head says "success" for every angle; push/poke heads predict the mean
        fc3 = m.heads["grasp"].fc3
        fc3.weight.zero_()
        fc3.bias.copy_(torch.tensor([0.0, 1.0]).repeat(m.heads["grasp"].angles))
        for h in ("push", "poke"):
            m.heads[h].fc2.weight.zero_()
            m.heads[h].fc2.bias.zero_()
    stats = target_stats(tiny_data)
    out = evaluate.head_metrics(m, tiny_data, stats)
    y = tiny_data.grasp_success.astype(bool)
    assert out["grasp_accuracy"] == pytest.approx(y.mean())
    assert out["grasp_majority_baseline"] == pytest.approx(max(y.mean(), 1 - y.mean()))
    assert out["push_mse_std"] == pytest.approx(1.0) and out["poke_mse_std"] == pytest.approx(1.0)
    np.testing.assert_allclose(out["poke_rmse"], tiny_data.poke_targets.std(0), rtol=1e-5)


def test_a_log_slope_poke_head_is_scored_on_the_log_of_the_slope(tiny_cfg, tiny_data):
    cfg = tiny_cfg.replace(poke_target="log_slope")
    m = build_model(cfg)
    assert m.heads["poke"].fc2.out_features == 1
    with torch.no_grad():  # predicts the mean log slope
        m.heads["poke"].fc2.weight.zero_()
        m.heads["poke"].fc2.bias.zero_()
    stats = target_stats(tiny_data, "log_slope")
    log_slope = np.log(tiny_data.poke_targets[:, 0])
    assert stats["poke_mean"] == pytest.approx([log_slope.mean()]) and stats[
        "poke_std"
    ] == pytest.approx([log_slope.std()])
    out = evaluate.head_metrics(m, tiny_data, stats)
    assert out["poke_mse_std"] == pytest.approx(1.0)
    assert (
        out["poke_log_slope_rmse"] == pytest.approx(log_slope.std(), rel=1e-5)
        and "poke_rmse" not in out
    )


def test_grasp_metrics_balanced_accuracy_and_auc():
    y = np.array([1, 1, 0, 0, 0, 0, 0, 0])
    p = np.array([0.9, 0.4, 0.6, 0.1, 0.2, 0.3, 0.1, 0.2])
    m = evaluate.grasp_metrics(p, y)
    assert m["grasp_accuracy"] == 0.75 and m["grasp_majority_baseline"] == 0.75
    assert m["grasp_balanced_accuracy"] == pytest.approx((1 / 2 + 5 / 6) / 2)
    assert m["grasp_auc"] == pytest.approx(
        11 / 12
    )  # one of 12 (positive, negative) pairs is out of order
    assert evaluate.grasp_metrics(p, np.ones(8))["grasp_auc"] is None  # one class: no AUC


def test_balanced_accuracy_calls_success_above_the_training_success_rate(tiny_data):
    y = np.array([1, 1, 0, 0, 0, 0, 0, 0])
    p = np.array([0.9, 0.4, 0.6, 0.1, 0.2, 0.3, 0.1, 0.2])
    m = evaluate.grasp_metrics(p, y, prior=0.25)  # 0.4 is a success now, and so are 0.6 and 0.3
    assert m["grasp_balanced_accuracy"] == pytest.approx((2 / 2 + 4 / 6) / 2)
    assert m["grasp_accuracy"] == 0.75  # plain accuracy keeps 0.5, what maximises it
    assert target_stats(tiny_data)["grasp_success_rate"] == pytest.approx(
        tiny_data.grasp_success.mean()
    )


def test_thumbnail_ignores_brightness_offsets():
    img = np.random.default_rng(0).integers(0, 200, (1, 16, 16, 3)).astype(np.uint8)
    t = evaluate.thumbnail(np.concatenate([img, img + 40]))
    assert t.shape == (2, 192)
    np.testing.assert_allclose(t[0], t[1], atol=1.0)


def test_evaluate_model_and_baselines_same_protocol(tiny_cfg):
    from curiosity.workers.data import synthetic

    objs = synthetic.make_objects(12, np.random.default_rng(3))
    ev = synthetic.make_eval_data(objs, 3, tiny_cfg.input_size, seed=2)
    assert isinstance(ev, EvalData) and len(ev.images) == 36
    res = evaluate.evaluate_baselines(tiny_cfg, ev)
    assert set(res) == {"random_init", "colour_histogram", "thumbnail"}
    assert res["random_init"]["n_runs"] == len(evaluate.RANDOM_SEEDS)
    for r in res.values():
        assert r["n_objects"] == 12 and r["n_queries"] == 36
        for level in evaluate.LEVELS:
            assert list(r[level]) == ["recall@1", "recall@5", "recall@10", "recall@20", "mAP"]
            v = [r[level][f"recall@{k}"] for k in evaluate.KS]
            assert v == sorted(v) and 0 <= v[0] and v[-1] <= 1
            lo, hi = r["intervals"][level]["recall@1"]
            assert lo <= r[level]["recall@1"] <= hi
            assert len(r["per_object"][level]["mAP"]) == 12
    ours = evaluate.evaluate_features(evaluate.embed(build_model(tiny_cfg), ev.images), ev)
    c = evaluate.comparisons({"ours": ours, **res})
    assert set(c) == set(res) and c["random_init"]["instance"]["mAP"]["verdict"] in (
        "beats",
        "loses",
        "inside the noise",
    )
    assert evaluate.headline(c["random_init"], "random init").startswith(
        "against random init: instance recall@1 "
    )


def test_validation_figures_are_per_object_and_their_means(tiny_cfg, tiny_data):
    """What recipes are paired by (bench/representation.py --validation-against): one value an
    object for each figure, as the views are and colour-shifted; what a job stores is their mean."""
    model = build_model(tiny_cfg)
    per_object = evaluate.validation_per_object(model, tiny_data)
    objects = len(np.unique(tiny_data.identity_groups))
    assert set(per_object) == {
        "instance_recall@1",
        "instance_mAP",
        "instance_recall@1_colour_shift",
        "instance_mAP_colour_shift",
    }
    assert all(v.shape == (objects,) and ((0 <= v) & (v <= 1)).all() for v in per_object.values())
    means = evaluate.validation_retrieval(model, tiny_data)
    assert means == pytest.approx({k: v.mean() for k, v in per_object.items()})
