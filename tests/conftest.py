import pytest
import torch

from torchhand.hand.model import HandModel
from torchhand.layout import PALM_R, PALM_T
from torchhand.observe import voxels

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def pytest_collection_modifyitems(config, items):
    """Tests marked ``gpu`` need CUDA: skipped, with the reason, where torch sees none."""
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs CUDA (marked gpu)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request):
    return request.param


@pytest.fixture(scope="session")
def model64():
    return HandModel(dtype=torch.float64)


@pytest.fixture(scope="session")
def model(model64):
    """The float64 default hand of the estimator tests."""
    return model64


def fill_frames(model, pose, voxel_size=0.004):
    """Filled-cylinder voxels ``(points, mask, labels)`` of ``pose (B, 27)``, without noise."""
    s, e, r, seg = model.cylinders(pose)
    return voxels.fill_cylinders(s, e, r, seg, voxel_size)


@pytest.fixture(scope="session")
def model32():
    return HandModel()


def random_poses(model, n, seed=0, rot=1.0, trans=0.1):
    """In-limit joint angles, random palm placement; built on CPU, then moved."""
    g = torch.Generator().manual_seed(seed)
    pose = model.random_pose(n, generator=g).cpu()
    pose[:, PALM_T] = torch.randn(n, 3, generator=g, dtype=torch.float64).to(pose.dtype) * trans
    pose[:, PALM_R] = torch.randn(n, 3, generator=g, dtype=torch.float64).to(pose.dtype) * rot
    return pose.to(model.device)
