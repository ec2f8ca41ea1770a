"""The Curious Robot's shared ConvNet (paper Section 3.5, docs/design.md "Network"), in one file.

root:  conv1 96x11x11/s  ReLU LRN pool3/2 -> conv2 256x5x5 ReLU LRN pool3/2 -> conv3 384x3x3 ReLU
       -> conv4 384x3x3 ReLU -> conv5 256x3x3 ReLU pool3/2 -> fc6 4096 ReLU -> fc7 4096 ReLU
heads: grasp (conv4): conv 256x3x3 ReLU pool3/2 -> fc 4096 -> fc 1024 -> fc 18x2 (cfg.grasp_angles
       "bins": a classifier per angle bin) or fc 1x2 ("turned": one classifier for jaws along the
       input's horizontal; an angle is asked about by turning the input, `turn`)
       push (conv3 of both images): conv 48x3x3 each, concat 96 -> fc 1024 -> fc 5
       poke (fc6): fc 512 -> fc 2 (cfg.poke_target "line": slope, intercept) or fc 1 ("log_slope")
       grasp_student (only where cfg distils a turned head, `distills`): the "bins" head's layout on
       conv4, trained after stage 2 to answer what the turned head answers
       (curiosity.workers.train), the map the export serves in one pass
       identity: no parameters; cosine embedding loss on fc7 of two images
       autoencoder (baseline only, fc7): fc -> 3 x ae_size x ae_size thumbnail

Every convolution is unpadded ("valid") so the grasp head, whose fully connected layers are
stored as convolutions, evaluated over a whole image equals patch-by-patch evaluation
(`grasp_map`; stride and offset in `grasp_geometry`). Widths scale with cfg.width
(cfg: a curiosity.service.jobs.presets.TrainConfig).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from curiosity.service.jobs.presets import TrainConfig, distills
from curiosity.service.preprocess import ANGLE_BINS

BIN_DEG = 180 / ANGLE_BINS
# the poke head's outputs for each TrainConfig.poke_target
# (curiosity.workers.data.arrays.poke_target)
POKE_OUTPUTS = {"line": 2, "log_slope": 1}

DEPTH = {"conv3": 0, "conv4": 1, "fc6": 2, "fc7": 3}
NEEDS = {"grasp": "conv4", "push": "conv3", "poke": "fc6", "identity": "fc7", "autoencoder": "fc7"}


def _w(n: int, width: float) -> int:
    return max(1, round(n * width))


def _pool_out(n: int) -> int:
    return (n - 3) // 2 + 1


def spatial_sizes(input_size: int, conv1_stride: int) -> dict[str, int]:
    """Side of each map for a square input; raises ValueError if the input is too small."""
    s = {"conv1": (input_size - 11) // conv1_stride + 1}
    s["pool1"] = _pool_out(s["conv1"])
    s["conv2"] = s["pool1"] - 4
    s["pool2"] = _pool_out(s["conv2"])
    s["conv3"] = s["pool2"] - 2
    s["conv4"] = s["conv3"] - 2
    s["conv5"] = s["conv4"] - 2
    s["pool5"] = _pool_out(s["conv5"])
    s["gr_conv1"] = s["conv4"] - 2
    s["gr_pool"] = _pool_out(s["gr_conv1"])
    s["pu_conv1"] = s["conv3"] - 2
    if min(s.values()) < 1:
        raise ValueError(f"input_size: {input_size} too small for conv1 stride {conv1_stride}: {s}")
    return s


class _BandLRN(torch.autograd.Function):
    """y = x * (k + band(x^2))^-beta, its gradient by hand: autograd's through pow and div costs
    two more full-size pows and divisions."""

    @staticmethod
    def forward(ctx, x, band, k, beta):
        d = F.conv2d(x * x, band).add_(k)
        inv = d.pow(-beta)
        ctx.save_for_backward(x, d, inv, band)
        ctx.beta = beta
        return x * inv

    @staticmethod
    def backward(ctx, gy):
        x, d, inv, band = ctx.saved_tensors
        gx = gy * inv
        gd = (gx * x).div_(d).mul_(-ctx.beta)  # dL/dd
        # d_i sums x_j^2 over j in i's window: dL/d(x_j^2) sums dL/dd_i over the i
        # whose window holds j
        gx.addcmul_(F.conv2d(gd, band.transpose(0, 1)), x, value=2.0)
        return gx, None, None, None


class LRN(nn.LocalResponseNorm):
    """Local response normalisation across channels, torch's formula and window, with the window's
    sum of squares as a 1x1 convolution by a banded matrix: torch's own (pad, avg_pool3d, pow) took
    over half of a cpu-preset training step on CPU; this is several times faster and equal to float
    rounding (tests/workers/test_network.py). Exported the same way, as plain ops: ONNX's one LRN
    op took 63% of embed.onnx's time in ONNX Runtime (a cpu-preset batch of 16), and with it
    ONNX Runtime ran at 0.6x torch eager; and AlexNet's beta of 3/4 as two square roots, which
    ONNX Runtime runs faster than its Pow (docs/benchmarks.md, "Embedding")."""

    def forward(self, x):
        band = self._band(x)
        if not torch.onnx.is_in_onnx_export():
            return _BandLRN.apply(x, band, self.k, self.beta)
        d = F.conv2d(x * x, band) + self.k
        if self.beta == 0.75:  # d^-3/4 = 1 / (sqrt(d) sqrt(sqrt(d)))
            root = torch.sqrt(d)
            return x / (root * torch.sqrt(root))
        return x * d.pow(-self.beta)

    def _band(self, x: torch.Tensor) -> torch.Tensor:
        """(C, C, 1, 1): alpha / size where input channel j lies in output channel i's window."""
        channels = int(x.shape[1])
        key = (channels, x.dtype, x.device)
        cache = self.__dict__.setdefault("_bands", {})  # not state: checkpoints stay as they were
        if key not in cache:
            # from numpy, so that an ONNX export that builds it carries it as one constant
            i = np.arange(channels)
            lag = (
                i[None, :] - i[:, None]
            )  # window of i: i - size//2 .. i + (size-1)//2, as torch pads
            inside = (lag >= -(self.size // 2)) & (lag <= (self.size - 1) // 2)
            band = torch.from_numpy(inside * (self.alpha / self.size)).to(
                device=x.device, dtype=x.dtype
            )
            cache[key] = band[:, :, None, None]
        return cache[key]


class Root(nn.Module):
    def __init__(self, cfg: TrainConfig):
        super().__init__()
        w, s = cfg.width, spatial_sizes(cfg.input_size, cfg.conv1_stride)
        c1, c2, c3, c4, c5, fc = (_w(n, w) for n in (96, 256, 384, 384, 256, 4096))
        self.conv1 = nn.Conv2d(3, c1, 11, stride=cfg.conv1_stride)
        self.conv2 = nn.Conv2d(c1, c2, 5)
        self.conv3 = nn.Conv2d(c2, c3, 3)
        self.conv4 = nn.Conv2d(c3, c4, 3)
        self.conv5 = nn.Conv2d(c4, c5, 3)
        self.fc6 = nn.Linear(c5 * s["pool5"] ** 2, fc)
        self.fc7 = nn.Linear(fc, fc)
        self.lrn = LRN(5, alpha=1e-4, beta=0.75, k=2.0)  # AlexNet's constants
        self.dims = {"conv3": c3, "conv4": c4, "fc6": fc, "fc7": fc}

    def forward(self, x: torch.Tensor, upto: str = "fc7") -> dict[str, torch.Tensor]:
        out = {}
        x = F.max_pool2d(self.lrn(F.relu(self.conv1(x))), 3, 2)
        x = F.max_pool2d(self.lrn(F.relu(self.conv2(x))), 3, 2)
        out["conv3"] = x = F.relu(self.conv3(x))
        if DEPTH[upto] >= 1:
            out["conv4"] = x = F.relu(self.conv4(x))
        if DEPTH[upto] >= 2:
            x = F.max_pool2d(F.relu(self.conv5(x)), 3, 2)
            out["fc6"] = x = F.relu(self.fc6(x.flatten(1)))
        if DEPTH[upto] >= 3:
            out["fc7"] = F.relu(self.fc7(x))
        return out


class GraspHead(nn.Module):
    """fc layers as convolutions: on a patch the output is 1x1, on a larger image a dense map."""

    def __init__(self, cfg: TrainConfig, c_in: int, angles: int | None = None):
        super().__init__()
        w, s = cfg.width, spatial_sizes(cfg.input_size, cfg.conv1_stride)
        self.angles = angles or (ANGLE_BINS if cfg.grasp_angles == "bins" else 1)
        self.conv1 = nn.Conv2d(c_in, _w(256, w), 3)
        self.fc1 = nn.Conv2d(_w(256, w), _w(4096, w), s["gr_pool"])
        self.fc2 = nn.Conv2d(_w(4096, w), _w(1024, w), 1)
        self.fc3 = nn.Conv2d(_w(1024, w), self.angles * 2, 1)

    def forward(self, conv4: torch.Tensor) -> torch.Tensor:
        """conv4 (B, C, H, W) -> logits (B, A, 2, H', W'), A = 18 angle bins or 1 (turned); 1x1
        spatial for a patch."""
        x = F.max_pool2d(F.relu(self.conv1(conv4)), 3, 2)
        x = self.fc3(F.relu(self.fc2(F.relu(self.fc1(x)))))
        return x.unflatten(1, (self.angles, 2))


class PushHead(nn.Module):
    def __init__(self, cfg: TrainConfig, c_in: int):
        super().__init__()
        w, s = cfg.width, spatial_sizes(cfg.input_size, cfg.conv1_stride)
        self.conv1 = nn.Conv2d(c_in, _w(48, w), 3)  # one weight set applied to both images
        self.fc1 = nn.Linear(2 * _w(48, w) * s["pu_conv1"] ** 2, _w(1024, w))
        self.fc2 = nn.Linear(_w(1024, w), 5)

    def forward(self, conv3_a: torch.Tensor, conv3_b: torch.Tensor) -> torch.Tensor:
        x = torch.cat([F.relu(self.conv1(conv3_a)), F.relu(self.conv1(conv3_b))], 1)
        return self.fc2(F.relu(self.fc1(x.flatten(1))))


class PokeHead(nn.Module):
    def __init__(self, cfg: TrainConfig, c_in: int):
        super().__init__()
        self.fc1 = nn.Linear(c_in, _w(512, cfg.width))
        self.fc2 = nn.Linear(_w(512, cfg.width), POKE_OUTPUTS[cfg.poke_target])

    def forward(self, fc6: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.relu(self.fc1(fc6)))


class Decoder(nn.Module):
    """Auto-encoder baseline: fc7 -> a normalized ae_size x ae_size thumbnail of the input."""

    def __init__(self, cfg: TrainConfig, c_in: int):
        super().__init__()
        self.size = cfg.ae_size
        self.fc1 = nn.Linear(c_in, 3 * self.size**2)

    def forward(self, fc7: torch.Tensor) -> torch.Tensor:
        return self.fc1(fc7).unflatten(1, (3, self.size, self.size))


class CuriousNet(nn.Module):
    def __init__(self, cfg: TrainConfig):
        super().__init__()
        self.cfg = cfg
        self.root = Root(cfg)
        d = self.root.dims
        self.heads = nn.ModuleDict(
            {
                "grasp": GraspHead(cfg, d["conv4"]),
                "push": PushHead(cfg, d["conv3"]),
                "poke": PokeHead(cfg, d["fc6"]),
                "autoencoder": Decoder(cfg, d["fc7"]),
            }
        )

    def forward(
        self,
        x: torch.Tensor,
        x2: torch.Tensor | None = None,
        task: str = "embed",
        train_root: bool = True,
    ) -> dict:
        """Root features of x (and of x2 through the shared-weight twin) up to what `task` needs,
        plus the head's output under the task's name. task "embed" returns fc7 only.
        `train_root` False: the root's features carry no graph, so a loss trains the head alone."""
        upto = NEEDS.get(task, "fc7")
        with torch.set_grad_enabled(train_root and torch.is_grad_enabled()):
            out = self.root(x, upto)
            out2 = self.root(x2, upto) if x2 is not None else None
        if task == "grasp":
            out["grasp"] = (
                self.heads["grasp"](out["conv4"]).flatten(3).squeeze(3)
            )  # (B, 18 or 1, 2)
        elif task == "push":
            out["push"] = self.heads["push"](out["conv3"], out2["conv3"])
        elif task == "poke":
            out["poke"] = self.heads["poke"](out["fc6"])
        elif task == "autoencoder":
            out["autoencoder"] = self.heads["autoencoder"](out["fc7"])
        if out2 is not None:
            out.update({f"{k}_2": v for k, v in out2.items()})
        return out

    def _grasp_p(self, image: torch.Tensor, head: str = "grasp") -> torch.Tensor:
        return torch.softmax(self.heads[head](self.root(image, "conv4")["conv4"]), dim=2)[:, :, 1]

    def student_map(self, image: torch.Tensor) -> torch.Tensor:
        """The distilled head's map (B, 18, H', W') of (B, 3, H, W): one pass, exact on every cell
        like the 18-bin head's (the `grasp_student` head, `distills`)."""
        return self._grasp_p(image, "grasp_student")

    def grasp_map(self, image: torch.Tensor, bins: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, H, W) at network scale, H, W >= input_size -> success probability (B, K, H', W')
        of the patch at each cell (grasp_geometry) for each angle bin of `bins` ((K,) int64; None:
        all 18).

        A turned head answers bin b by turning the image by -10b degrees about the map's centre (so
        that bin b's jaws lie along bin 0's), taking bin 0's map of it, and reading that map,
        bilinearly, where each cell's patch went: exact for bin 0 and on a patch (a 1x1 map);
        elsewhere within a cell of it, and a turned patch's corners are the image's own pixels, not
        reflections. The K turns of each image run as one batch: memory grows with K x H x W (the
        serving engine asks for a few bins at a time on a large image). `cfg.grasp_symmetric`: the
        mean over the jaws' four symmetries (`_turned_maps`), 4x the passes; a half turn or a mirror
        image about the map's centre takes cells onto cells, so for the 18-bin head it is exact."""
        if self.heads["grasp"].angles == ANGLE_BINS:
            p = (
                self._turned_maps(image, torch.zeros_like(image[:, 0, 0, 0]))
                if self.cfg.grasp_symmetric
                else self._grasp_p(image)
            )
            return p if bins is None else p[:, bins]
        if bins is None:
            bins = torch.arange(ANGLE_BINS)
        degs = (
            torch.zeros_like(image[:, 0, 0, :1]) - BIN_DEG * bins.to(image.dtype)
        ).flatten()  # (B x K,)
        many = image[:, None].expand(-1, bins.shape[0], -1, -1, -1).flatten(0, 1)
        return self._turned_maps(many, degs)[:, 0].unflatten(0, (image.shape[0], -1))

    def grasp_at(self, patches: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) patches, (B,) angle bins -> (B,) success probability of each at its bin."""
        if self.heads["grasp"].angles == ANGLE_BINS:
            return self.grasp_map(patches)[torch.arange(len(bins)), bins, 0, 0]
        return self._turned_maps(patches, -bins.to(patches.dtype) * BIN_DEG)[:, 0, 0, 0]

    def _turned_maps(self, images: torch.Tensor, degs: torch.Tensor) -> torch.Tensor:
        """The head's maps (N, A, H', W') of `images` (N, 3, H, W) turned by `degs` (N,) about the
        map's centre, each read back at the unturned image's cells (`_sample_turned_map`).
        `cfg.grasp_symmetric`: the mean over that and its half turn and two mirror images. Parallel
        jaws grasp the same at theta and theta + 180, and a grasp's mirror image is the same grasp
        of the mirrored object (bin b of a mirror image is bin -b); training shows the head all four
        (curiosity.workers.data.arrays.turn_to_bin0, turn_grasps), and asking all four evens out
        what it did not learn."""
        g = grasp_geometry(self.cfg)
        centre = _map_centre(images, g)
        ways = (
            ((0.0, False), (180.0, False), (0.0, True), (180.0, True))
            if self.cfg.grasp_symmetric
            else ((0.0, False),)
        )
        total = 0
        for extra, mirror in ways:
            d = degs + extra
            p = self._grasp_p(turn(images, d, centre, mirror))  # (N, A, H', W')
            a = p.shape[1]
            p = _sample_turned_map(
                p.flatten(0, 1), images, d[:, None].expand(-1, a).flatten(), g, mirror
            )
            p = p.unflatten(0, (-1, a))
            total = total + (
                p[:, (-torch.arange(a)) % a] if mirror else p
            )  # a turned head's one bin is bin 0
        return total / len(ways)


def _pixel_grid(image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Column and row coordinates (W,), (H,) of an image's pixels, from its shape as tensors (so an
    ONNX export keeps H and W dynamic)."""
    xs = torch.cumsum(torch.ones_like(image[0, 0, 0]), 0) - 1
    ys = torch.cumsum(torch.ones_like(image[0, 0, :, 0]), 0) - 1
    return xs, ys


def turn(
    images: torch.Tensor,
    deg: float | torch.Tensor,
    centre: tuple | None = None,
    mirror: bool = False,
) -> torch.Tensor:
    """(B, C, H, W) turned counterclockwise on screen by `deg` (a number, or (B,) one per image)
    about `centre` ((x, y) pixels; None: each image's centre), bilinear, reflected past the borders;
    `mirror`: then mirrored left to right about the centre's column. Turning a grasp patch by d
    degrees turns its jaws by d: a grasp at bin b, turned by -10b degrees, lies along bin 0."""
    xs, ys = _pixel_grid(images)
    cx, cy = centre if centre is not None else (xs[-1] / 2, ys[-1] / 2)
    rad = torch.as_tensor(deg, dtype=images.dtype).reshape(-1, 1, 1) * (math.pi / 180)
    cos, sin = torch.cos(rad), torch.sin(rad)
    dx, dy = (xs - cx)[None, None, :], (ys - cy)[None, :, None]
    if mirror:
        dx = -dx
    # the output pixel p' shows the input at c + R(-deg)(p' - c) (y points down on screen)
    sx, sy = cx + cos * dx - sin * dy, cy + sin * dx + cos * dy
    grid = torch.stack([(2 * sx + 1) / (xs[-1] + 1) - 1, (2 * sy + 1) / (ys[-1] + 1) - 1], -1)
    grid = grid.expand(images.shape[0], -1, -1, -1)
    return F.grid_sample(
        images, grid, mode="bilinear", padding_mode="reflection", align_corners=False
    )


def _map_cells(image: torch.Tensor, g: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """The dense map's column and row indices (W',), (H',) from the image's pixels (cell j: the
    patch ending at column S - 1 + stride j), not from the map's own shape, which an ONNX export
    would freeze at the example's."""
    xs, ys = _pixel_grid(image)
    last = g["patch"] - 1
    return (xs[last :: g["stride"]] - last) / g["stride"], (ys[last :: g["stride"]] - last) / g[
        "stride"
    ]


def _map_centre(image: torch.Tensor, g: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """The centre (x, y) of the patches the map covers (the image's, less the rows and columns past
    the last whole stride): turned or mirrored about it, the map's cells fall on one another."""
    js, is_ = _map_cells(image, g)
    return g["offset"] + g["stride"] * js[-1] / 2, g["offset"] + g["stride"] * is_[-1] / 2


def _sample_turned_map(
    turned: torch.Tensor, image: torch.Tensor, deg: torch.Tensor, g: dict, mirrored: bool = False
) -> torch.Tensor:
    """Maps (N, H', W') of an image turned by `deg` (N,) about the map's centre c (and `mirrored`,
    `turn`), each read at the unturned map's cells: the patch centred at q went to c + R(deg)(q - c)
    in the turned image (mirrored: column x of that to 2 cx - x)."""
    js, is_ = _map_cells(image, g)
    cx, cy = _map_centre(image, g)
    qx = (g["offset"] + g["stride"] * js - cx)[None, None, :]
    qy = (g["offset"] + g["stride"] * is_ - cy)[None, :, None]
    rad = deg.reshape(-1, 1, 1) * (math.pi / 180)
    px = cx + torch.cos(rad) * qx + torch.sin(rad) * qy  # where q's patch went, in turned pixels
    if mirrored:
        px = 2 * cx - px
    py = cy - torch.sin(rad) * qx + torch.cos(rad) * qy
    cj, ci = (
        (px - g["offset"]) / g["stride"],
        (py - g["offset"]) / g["stride"],
    )  # in turned map cells
    grid = torch.stack([(2 * cj + 1) / (js[-1] + 1) - 1, (2 * ci + 1) / (is_[-1] + 1) - 1], -1)
    return F.grid_sample(
        turned[:, None], grid, mode="bilinear", padding_mode="border", align_corners=False
    )[:, 0]


def grasp_geometry(cfg: TrainConfig) -> dict[str, int]:
    """Dense grasp map cell (i, j) == the patch whose top-left pixel is (stride*j, stride*i), i.e.
    centred at (offset + stride*j, offset + stride*i) in network-scale pixels (see crop_patch)."""
    stride = cfg.conv1_stride * 2 * 2 * 2  # conv1, pool1, pool2, grasp pool
    return {"stride": stride, "offset": (cfg.input_size - 1) / 2, "patch": cfg.input_size}


def student_from_teacher(model: CuriousNet) -> None:
    """The student's start: the teacher's layers, its one classifier copied to each of the 18 bins,
    so it begins answering every bin as the teacher answers bin 0 of the unturned input."""
    teacher, student = model.heads["grasp"], model.heads["grasp_student"]
    with torch.no_grad():
        for name in ("conv1", "fc1", "fc2"):
            getattr(student, name).weight.copy_(getattr(teacher, name).weight)
            getattr(student, name).bias.copy_(getattr(teacher, name).bias)
        student.fc3.weight.copy_(teacher.fc3.weight.repeat(ANGLE_BINS, 1, 1, 1))
        student.fc3.bias.copy_(teacher.fc3.bias.repeat(ANGLE_BINS))


def init_gaussian(model: nn.Module, std: float | None = None) -> None:
    """Gaussian init (paper): N(0, std^2), or with std=None N(0, 2/fan_in) so a ReLU stack keeps its
    signal at any width (a fixed 0.01 vanishes through eight layers). Biases zero."""
    for m in model.modules():
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            fan_in = m.weight[0].numel()
            nn.init.normal_(m.weight, 0.0, std if std is not None else math.sqrt(2.0 / fan_in))
            nn.init.zeros_(m.bias)


def build_model(cfg: TrainConfig, seed: int | None = None) -> CuriousNet:
    """The network for a config (presets.make_config), Gaussian-initialised from cfg seed."""
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(cfg.seed if seed is None else seed)
    model = CuriousNet(cfg)
    init_gaussian(model, cfg.init_std)
    if distills(
        cfg
    ):  # added after every other draw, so a seed's other weights are what they were without it
        model.heads["grasp_student"] = GraspHead(cfg, model.root.dims["conv4"], ANGLE_BINS)
        init_gaussian(
            model.heads["grasp_student"], cfg.init_std
        )  # replaced from the teacher when distilling
    torch.random.set_rng_state(gen_state)  # building a model must not disturb the caller's RNG
    # conv weights stored channels-last: oneDNN's convolutions then run ~20% faster on CPU (inputs
    # stay NCHW tensors; values and state dicts are the same, only the layout in memory differs)
    return model.to(memory_format=torch.channels_last)
