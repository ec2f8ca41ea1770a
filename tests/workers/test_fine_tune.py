"""Fine-tuning (a train job's init_from_model): the run starts from the source model's weights."""

from curiosity.workers.runner import fine_tune_start
from curiosity.workers.train import load_model, train, weights_sha256
from tests.workers.conftest import GRASP_HEADS


def test_a_fine_tuning_run_starts_from_the_source_weights(tiny_cfg, tiny_data):
    source = train(tiny_data, tiny_cfg)
    start, info = fine_tune_start(source.checkpoint, tiny_cfg, tiny_data)
    assert info["fresh"] == [] and info["copied"] == len(source.model.state_dict())
    assert info["weights_sha256"] == weights_sha256(source.model)

    # no steps: the weights the first step would start from are the source's, bit for bit
    idle = train(
        tiny_data,
        tiny_cfg.replace(stage1_iters=0, stage2_cycles=0),
        resume=fine_tune_start(
            source.checkpoint, tiny_cfg.replace(stage1_iters=0, stage2_cycles=0), tiny_data
        )[0],
    )
    assert weights_sha256(idle.model) == weights_sha256(source.model)
    assert weights_sha256(idle.model) != weights_sha256(
        train(tiny_data, tiny_cfg.replace(stage1_iters=0, stage2_cycles=0)).model
    )

    # with steps it trains on from there (fresh optimisers), and is not the run from the init
    tuned, scratch = train(tiny_data, tiny_cfg, resume=start), train(tiny_data, tiny_cfg)
    assert [(h["stage"], h["step"]) for h in tuned.history] == [
        (h["stage"], h["step"]) for h in scratch.history
    ]
    assert weights_sha256(tuned.model) not in (
        weights_sha256(source.model),
        weights_sha256(scratch.model),
    )
    model, cfg, _ = load_model(tuned.checkpoint)
    assert cfg.to_dict() == tuned.config.to_dict()


def test_tensors_of_another_shape_stay_at_the_init(tiny_cfg, tiny_data):
    """A bins head (18 outputs) has no tensor a turned head (one) can take: the root is
    copied, the head is not."""
    bins = tiny_cfg.replace(**GRASP_HEADS["bins"], stage1_iters=1, stage2_cycles=0)
    source = train(tiny_data, bins)
    _, info = fine_tune_start(
        source.checkpoint, tiny_cfg.replace(**GRASP_HEADS["turned"]), tiny_data
    )
    assert info["fresh"] and all(name.startswith("heads.grasp") for name in info["fresh"])
    assert info["copied"] == len(source.model.state_dict()) - len(info["fresh"])


def test_a_fine_tuned_head_is_compared_with_its_source_on_the_same_grasps(tiny_cfg, tiny_data):
    """The paired AUC difference a promotion can read: a model against itself is 0, with an
    interval of width 0; against another model, a difference and an interval of it."""
    from curiosity.workers.evaluate import against_source

    source, tuned = train(tiny_data, tiny_cfg), train(tiny_data, tiny_cfg.replace(seed=1))
    same = against_source(source.model, source.model, tiny_data, boot=200)
    assert (same["diff"], same["low"], same["high"], same["verdict"]) == (
        0.0,
        0.0,
        0.0,
        "inside the noise",
    )
    assert same["n"] == len(tiny_data.grasp_success) and same["resampled"] in ("objects", "grasps")
    other = against_source(tuned.model, source.model, tiny_data, boot=200)
    assert (
        -1 <= other["low"] <= other["high"] <= 1 and -1 <= other["diff"] <= 1 and other["diff"] != 0
    )
