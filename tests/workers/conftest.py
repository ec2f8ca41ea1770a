import numpy as np
import pytest
import torch

from curiosity.service.jobs.presets import make_config
from curiosity.workers.data import synthetic

# the smallest valid input at conv1 stride 1; 1/16 widths (6, 16, 24, 24, 16 maps; fc 256); no
# distillation stage (a grasp head is served as it is) unless a test asks for one
# (tests/workers/test_distill.py)
TINY = {
    "input_size": 57,
    "conv1_stride": 1,
    "width": 1 / 16,
    "batch_size": 8,
    "stage1_iters": 3,
    "stage2_cycles": 3,
    "checkpoint_every": 1,
    "threads": 1,
    "lr": 1e-3,
    "seed": 0,
    "grasp_distill_steps": 0,
}

# the grasp heads a test may run through: the paper's 18-bin head and the turned one, each asked
# once an angle or as the mean over the jaws' four symmetries (the cpu preset's: turned, four ways)
GRASP_HEADS = {
    "bins": {"grasp_angles": "bins", "grasp_symmetric": False},
    "turned": {"grasp_angles": "turned", "grasp_symmetric": False},
    "symmetric": {"grasp_angles": "turned", "grasp_symmetric": True},
    "bins_symmetric": {"grasp_angles": "bins", "grasp_symmetric": True},
}


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)  # the test machine is shared


@pytest.fixture(scope="session")
def tiny_cfg():
    return make_config("cpu", **TINY)  # frozen: tests change a copy (tiny_cfg.replace(...))


@pytest.fixture(scope="session")
def tiny_data():
    objs = synthetic.make_objects(12, np.random.default_rng(0))
    return synthetic.make_training_data(objs, 48, TINY["input_size"], seed=0)
