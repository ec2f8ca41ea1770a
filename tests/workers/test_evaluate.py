import numpy as np
import pytest
import torch

from workers import evaluate
from workers.data import EvalData, target_stats
from workers.network import build_model


def _retrieval_case():
    # 3 objects x 3 views; view 0 is the query. Categories: objects 0, 1 -> 0; object 2 -> 1.
    f = {
        (0, 0): [1, 0, 0], (0, 1): [1, 0.3, 0], (0, 2): [0, 0, -1],
        (1, 0): [0, 1, 0], (1, 1): [1, 0.1, 0], (1, 2): [0, 1, 0.05],
        (2, 0): [0, 0, 1], (2, 1): [0, 0.1, 1], (2, 2): [0.2, 0, 1],
    }
    keys = sorted(f)
    feats = np.array([f[k] for k in keys], float)
    objs = np.array([k[0] for k in keys])
    return feats, objs, np.array([0, 0, 1])[objs], np.array([k[1] for k in keys])


def test_recall_on_hand_made_embeddings():
    feats, objs, cats, views = _retrieval_case()
    q = views == 0
    # q0's nearest is object 1's view 1, its own view 1 second; q1 and q2 find their own first.
    inst = evaluate.recall_at_k(feats, objs, q, ks=(1, 2, 5))
    assert inst == pytest.approx({"recall@1": 2 / 3, "recall@2": 1.0, "recall@5": 1.0})
    assert evaluate.recall_at_k(feats, cats, q, ks=(1,)) == {"recall@1": 1.0}
    # cosine: scale of a vector does not matter
    scaled = feats * np.arange(1, 10)[:, None]
    assert evaluate.recall_at_k(scaled, objs, q, ks=(1, 2)) == pytest.approx({"recall@1": 2 / 3, "recall@2": 1.0})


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
    m = build_model(tiny_cfg)
    with torch.no_grad():  # grasp head says "success" for every angle; push/poke heads predict the mean
        fc3 = m.heads["grasp"].fc3
        fc3.weight.zero_()
        fc3.bias.copy_(torch.tensor([0.0, 1.0]).repeat(18))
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


def test_evaluate_model_and_baselines_same_protocol(tiny_cfg):
    from workers import synthetic

    objs = synthetic.make_objects(12, np.random.default_rng(3))
    ev = synthetic.make_eval_data(objs, 3, tiny_cfg["input_size"], seed=2)
    assert isinstance(ev, EvalData) and (ev.views == 0).sum() == 12
    res = evaluate.evaluate_baselines(tiny_cfg, ev)
    for r in res.values():
        assert set(r) == {"instance", "category", "linear_probe_accuracy"}
        assert list(r["instance"]) == ["recall@1", "recall@5", "recall@10", "recall@20"]
        v = list(r["instance"].values())
        assert v == sorted(v) and 0 <= v[0] and v[-1] <= 1
        assert all(r["category"][k] >= r["instance"][k] for k in r["instance"])
