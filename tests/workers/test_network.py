import numpy as np
import pytest
import torch
from torch.testing import assert_close

from curiosity.service.jobs.presets import make_config
from curiosity.workers.data.arrays import to_tensor
from curiosity.workers.network import LRN, build_model, grasp_geometry, spatial_sizes, turn
from tests.workers.conftest import GRASP_HEADS


def _inputs():
    return to_tensor(np.random.default_rng(0).integers(0, 256, (2, 57, 57, 3), dtype=np.uint8))


@pytest.mark.parametrize("size", [5, 4])  # AlexNet's window, and one that is not centred
def test_lrn_is_torchs_formula_and_gradient(size):
    x = (3 * torch.randn(2, 11, 6, 6, dtype=torch.double)).requires_grad_()
    ours, torchs = (
        LRN(size, alpha=1e-4, beta=0.75, k=2.0),
        torch.nn.LocalResponseNorm(size, 1e-4, 0.75, 2.0),
    )
    g = torch.randn(2, 11, 6, 6, dtype=torch.double)
    (want,) = torch.autograd.grad((torchs(x) * g).sum(), x)
    (got,) = torch.autograd.grad((ours(x) * g).sum(), x)
    assert_close(ours(x), torchs(x))
    assert_close(got, want)


def test_golden_forward(tiny_cfg):
    """Values recorded from this implementation (seed 0); a change to layers, init or
    preprocessing shows up here."""
    # recorded with the paper's heads: their shapes move the whole init stream
    # (construction draws first)
    m = build_model(tiny_cfg.replace(grasp_angles="bins", poke_target="line"), seed=0).eval()
    x = _inputs()
    with torch.no_grad():
        fc7 = m(x)["fc7"]
        grasp = m(x, task="grasp")["grasp"]
        push = m(x, x.flip(0), task="push")["push"]
        poke = m(x, task="poke")["poke"]
    assert fc7.shape == (2, 256) and grasp.shape == (2, 18, 2)
    assert_close(
        fc7[:, :6],
        torch.tensor(
            [
                [5.933060646057129, 0.0, 0.0, 0.0, 0.0, 3.5238077640533447],
                [6.09224796295166, 0.0, 0.0, 0.0, 0.0, 3.74346923828125],
            ]
        ),
    )
    assert_close(fc7.sum(1), torch.tensor([564.7578125, 549.8565063476562]))
    assert_close(
        grasp[:, :3],
        torch.tensor(
            [
                [
                    [-5.503320217132568, -2.772690773010254],
                    [-4.690468788146973, -0.42392635345458984],
                    [-2.823875904083252, -0.9916812181472778],
                ],
                [
                    [-5.731410026550293, -3.2223081588745117],
                    [-4.645637035369873, -0.49137628078460693],
                    [-3.020026683807373, -1.0381224155426025],
                ],
            ]
        ),
    )
    assert_close(
        push,
        torch.tensor(
            [
                [
                    -0.9119176268577576,
                    -0.14129036664962769,
                    0.3661179542541504,
                    -0.8244069814682007,
                    0.22428196668624878,
                ],
                [
                    -1.207714319229126,
                    0.29619669914245605,
                    0.7448437213897705,
                    -0.43839484453201294,
                    -0.04544898867607117,
                ],
            ]
        ),
    )
    assert_close(
        poke,
        torch.tensor(
            [[5.9456400871276855, 5.881411552429199], [5.821768283843994, 5.657626628875732]]
        ),
    )


def test_build_is_seeded_and_leaves_global_rng_alone(tiny_cfg):
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a, b = build_model(tiny_cfg, seed=5), build_model(tiny_cfg, seed=5)
    assert torch.equal(torch.get_rng_state(), before)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert not torch.equal(a.root.conv1.weight, build_model(tiny_cfg, seed=6).root.conv1.weight)


def test_paper_preset_is_designs_network():
    cfg = make_config("paper")
    s = spatial_sizes(227, 4)
    assert (s["conv4"], s["pool5"], s["conv3"]) == (
        7,
        2,
        9,
    )  # docs/design.md "Network": conv4 7x7, 2x2 into fc6
    m = build_model(cfg)
    r = m.root
    assert [c.out_channels for c in (r.conv1, r.conv2, r.conv3, r.conv4, r.conv5)] == [
        96,
        256,
        384,
        384,
        256,
    ]
    assert [c.kernel_size[0] for c in (r.conv1, r.conv2, r.conv3, r.conv4, r.conv5)] == [
        11,
        5,
        3,
        3,
        3,
    ]
    assert r.conv1.stride == (4, 4) and all(
        c.padding == (0, 0) for c in (r.conv1, r.conv2, r.conv3)
    )
    assert (r.fc6.in_features, r.fc6.out_features, r.fc7.out_features) == (256 * 2 * 2, 4096, 4096)
    g = m.heads["grasp"]
    assert (g.conv1.out_channels, g.fc1.out_channels, g.fc2.out_channels, g.fc3.out_channels) == (
        256,
        4096,
        1024,
        36,
    )
    p = m.heads["push"]
    assert (p.conv1.out_channels, p.fc1.in_features, p.fc1.out_features, p.fc2.out_features) == (
        48,
        96 * 7 * 7,
        1024,
        5,
    )
    k = m.heads["poke"]
    assert (k.fc1.in_features, k.fc1.out_features, k.fc2.out_features) == (4096, 512, 2)
    assert grasp_geometry(cfg) == {"stride": 32, "offset": 113.0, "patch": 227}
    assert make_config("paper").batch_size == 128 and make_config("paper").stage1_iters == 20_000


def test_too_small_input_is_rejected():
    with pytest.raises(ValueError, match="input_size"):
        spatial_sizes(100, 2)


@pytest.mark.parametrize("head", list(GRASP_HEADS))
def test_dense_grasp_map_equals_patches(tiny_cfg, head):
    """The paper's head: every bin of the map is the patch's answer. A turned head: bin 0 is, and on
    a square image a whole number of strides past a patch so is bin 9 (a quarter turn about the
    centre, and a half turn or a mirror image, take the map's cells onto cells); other bins are
    read between cells."""
    angles = GRASP_HEADS[head]["grasp_angles"]
    m = build_model(tiny_cfg.replace(**GRASP_HEADS[head])).eval()
    g = grasp_geometry(tiny_cfg)
    st, P = g["stride"], g["patch"]
    img = torch.randn(1, 3, P + 2 * st, P + 2 * st)
    exact = list(range(18)) if angles == "bins" else [0, 9]
    with torch.no_grad():
        dense = m.grasp_map(img)
        assert dense.shape == (1, 18, 3, 3)
        for i in range(3):
            for j in range(3):
                patch = img[:, :, st * i : st * i + P, st * j : st * j + P]
                p = m.grasp_map(patch)[:, :, 0, 0]
                assert_close(
                    dense[:, exact, i, j], p[:, exact], atol=5e-5, rtol=0
                )  # turning by 0: float rounding
        if head == "bins":  # a patch's own map is the head's output
            assert_close(
                m.grasp_map(patch)[:, :, 0, 0],
                torch.softmax(m(patch, task="grasp")["grasp"], 2)[:, :, 1],
            )


def test_a_turned_head_answers_an_angle_by_turning_the_patch(tiny_cfg):
    """Bin b is bin 0 of the patch turned by -10b degrees: bin 9 is bin 0 of the patch turned a
    quarter clockwise (np.rot90 turns counterclockwise: curiosity.workers.data.arrays.turn_grasps'
    convention)."""
    m = build_model(tiny_cfg.replace(grasp_angles="turned", grasp_symmetric=False)).eval()
    assert m.heads["grasp"].fc3.out_channels == 2
    patches = torch.randn(2, 3, tiny_cfg.input_size, tiny_cfg.input_size)
    with torch.no_grad():
        every = m.grasp_map(patches)[:, :, 0, 0]
        bin0 = lambda x: m.grasp_map(x)[:, 0, 0, 0]  # noqa: E731
        assert_close(every[:, 9], bin0(torch.rot90(patches, -1, (2, 3))), atol=1e-5, rtol=0)
        assert_close(every[:, 4], bin0(turn(patches, -40.0)), atol=1e-6, rtol=0)
        bins = torch.tensor([4, 13])
        assert_close(m.grasp_at(patches, bins), every[torch.arange(2), bins], atol=1e-6, rtol=0)
    assert (every.std(1) > 0).all()  # the answers do depend on the angle


@pytest.mark.parametrize("angles", ["turned", "bins"])
def test_a_symmetric_head_is_the_mean_over_the_jaws_symmetries(tiny_cfg, angles):
    """Parallel jaws grasp the same at theta and theta + 180 degrees, and the mirror image of a
    grasp is a grasp of the mirrored object: asked at bin b, the symmetric head answers the plain
    head's mean over the patch and its half turn at bin b and its two mirror images at bin -b; so a
    half turn or a mirror image of the patch changes nothing."""
    plain = build_model(tiny_cfg.replace(grasp_angles=angles, grasp_symmetric=False)).eval()
    sym = build_model(tiny_cfg.replace(grasp_angles=angles, grasp_symmetric=True)).eval()
    sym.load_state_dict(plain.state_dict())
    x = torch.randn(3, 3, tiny_cfg.input_size, tiny_cfg.input_size)
    bins, mirrored = torch.tensor([0, 4, 13]), torch.tensor([0, 14, 5])  # -b mod 18
    with torch.no_grad():
        want = (
            plain.grasp_at(x, bins)
            + plain.grasp_at(x.rot90(2, (2, 3)), bins)
            + plain.grasp_at(x.flip(3), mirrored)
            + plain.grasp_at(x.flip(2), mirrored)
        ) / 4
        assert_close(sym.grasp_at(x, bins), want, atol=1e-6, rtol=0)
        assert_close(sym.grasp_at(x.rot90(2, (2, 3)), bins), want, atol=1e-6, rtol=0)
        assert_close(sym.grasp_at(x.flip(3), mirrored), want, atol=1e-6, rtol=0)
        assert not torch.allclose(
            plain.grasp_at(x, bins), want, atol=1e-4
        )  # the plain head is not symmetric
