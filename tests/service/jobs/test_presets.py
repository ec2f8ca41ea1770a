"""The typed training config: presets, overrides, checks, and the stored form (model rows and
checkpoints hold `to_dict`, which must keep reading back)."""

import dataclasses
import json

import pytest

from curiosity.service.jobs.presets import FIELDS, PRESETS, TrainConfig, make_config

# the stored form's keys, in order: a config stored by any version so far has these (less the
# fields added later, see below)
STORED_KEYS = [
    "input_size",
    "conv1_stride",
    "width",
    "init_std",
    "identity_margin",
    "identity_loss",
    "identity_temperature",
    "augment",
    "grasp_turn_deg",
    "colour_jitter",
    "colour_pairs",
    "grayscale",
    "blur",
    "grasp_angles",
    "grasp_symmetric",
    "grasp_distill_steps",
    "ae_size",
    "poke_target",
    "grasp_patch_px",
    "tasks",
    "head_only",
    "batch_size",
    "stage1_iters",
    "stage2_cycles",
    "lr",
    "rmsprop_alpha",
    "rmsprop_eps",
    "weight_decay",
    "checkpoint_every",
    "seed",
    "threads",
    "workers",
    "preset",
]


def test_make_config_is_the_preset_plus_overrides():
    cfg = make_config("cpu", batch_size=8, seed=None)  # None: the preset's value
    assert isinstance(cfg, TrainConfig) and cfg.preset == "cpu"
    assert cfg == PRESETS["cpu"].replace(batch_size=8) and cfg.seed == PRESETS["cpu"].seed
    assert make_config("paper", tasks=["identity", "grasp"]).tasks == ("identity", "grasp")
    assert make_config("paper") == PRESETS["paper"] == TrainConfig(preset="paper")


def test_bad_values_are_refused_naming_the_field_however_the_config_is_built():
    for build in (
        lambda **kw: make_config("cpu", **kw),
        PRESETS["cpu"].replace,
        lambda **kw: TrainConfig.from_dict({**PRESETS["cpu"].to_dict(), **kw}),
    ):
        for change, field in [
            ({"tasks": ["grasp", "juggle"]}, "tasks"),
            ({"tasks": []}, "tasks"),
            ({"stage1_iters": -1}, "stage1_iters"),
            ({"checkpoint_every": 0}, "checkpoint_every"),
            ({"width": 0}, "width"),
            ({"identity_loss": "l2"}, "identity_loss"),
            ({"identity_temperature": 0}, "identity_temperature"),
            ({"augment": ["push"]}, "augment"),
            ({"workers": 0}, "workers"),
            ({"workers": 9}, "workers"),
            ({"poke_target": "slope"}, "poke_target"),
            ({"head_only": ["identity"]}, "head_only"),
        ]:
            with pytest.raises(ValueError, match=f"^{field}: "):
                build(**change)
    with pytest.raises(ValueError, match="^colour: unknown config field"):
        make_config("cpu", colour=1)
    with pytest.raises(ValueError, match="^colour: unknown config field"):
        TrainConfig.from_dict({**PRESETS["cpu"].to_dict(), "colour": 1})
    with pytest.raises(ValueError, match="^preset: unknown preset 'huge'"):
        make_config("huge")


def test_a_config_never_changes_once_built():
    cfg = make_config("cpu")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 1.0
    assert (
        isinstance(cfg.tasks, tuple)
        and isinstance(cfg.augment, tuple)
        and isinstance(cfg.head_only, tuple)
    )
    assert hash(cfg) == hash(make_config("cpu"))


def test_the_stored_form_is_a_plain_dict_of_every_field_and_reads_back():
    for name in PRESETS:
        cfg = make_config(name, tasks=["grasp", "identity"])
        stored = cfg.to_dict()
        assert list(stored) == STORED_KEYS == list(FIELDS)
        assert (
            type(stored["tasks"]) is list and type(stored["augment"]) is list
        )  # JSON arrays, as always
        assert TrainConfig.from_dict(json.loads(json.dumps(stored))) == cfg


def test_a_config_stored_before_a_field_existed_reads_as_it_trained():
    """augment, identity_loss, identity_temperature, grasp_angles, grasp_symmetric, poke_target,
    head_only and workers came later: without them a run had no augmentation, the paper's cosine
    loss, the paper's 18-bin grasp head (asked once an angle) and poke target, whatever
    its preset says now."""
    old = {
        k: v
        for k, v in make_config("cpu").to_dict().items()
        if k
        not in (
            "augment",
            "identity_loss",
            "identity_temperature",
            "grasp_angles",
            "grasp_symmetric",
            "poke_target",
            "head_only",
            "workers",
            "grasp_distill_steps",
            "colour_jitter",
            "colour_pairs",
            "grayscale",
            "blur",
        )
    }
    cfg = TrainConfig.from_dict(old)
    assert (cfg.augment, cfg.identity_loss, cfg.identity_temperature) == ((), "cosine", 0.1)
    assert cfg.grasp_angles == "bins" and make_config("cpu").grasp_angles == "turned"
    assert cfg.grasp_symmetric is False
    assert cfg.poke_target == "line" and cfg.head_only == ()  # every task trained the root
    assert cfg.colour_jitter == 0.0 and cfg.grayscale == 0.0 and cfg.blur == 0.0  # looks kept
    assert cfg.colour_pairs == "both"
    assert cfg.workers == 1  # one rank, as every job trained before data-parallel training
    assert cfg.grasp_distill_steps == 0  # its grasp head was served as it was
    assert cfg.preset == "cpu" and cfg.input_size == PRESETS["cpu"].input_size
