"""torch-native behaviour of the learning-pipeline layer: compile, autocast, DistributedDataParallel."""

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from torchhand.errors import value_checks
from torchhand.estimate.em import ECMConfig, ecm_step
from torchhand.estimate.likelihood import initial_log_weights
from torchhand.estimate.mixture import outlier_log_density, voxel_features
from torchhand.hand.model import HandModel
from torchhand.nn.loss import mixture_nll
from torchhand.nn.refiner import HandRefiner, refiner_config

from .conftest import fill_frames, random_poses


@pytest.fixture(scope="module")
def frames(model32):
    truth = random_poses(model32, 2, seed=4, rot=0.5, trans=0.02)
    points, mask, _ = fill_frames(model32, truth, 0.006)
    start = truth + 0.02
    start[:, :3] = truth[:, :3] + 0.003
    return truth, points, mask, model32.clamp(start)


def _step_inputs(model, truth, points, mask):
    pts = (points - points.mean(1, keepdim=True)) * mask[..., None]
    return voxel_features(pts), initial_log_weights(model, truth.shape[0], True), outlier_log_density(pts, mask)


@pytest.mark.parametrize("backend", ["eager", pytest.param("inductor", marks=pytest.mark.slow)])
def test_mixture_nll_compiles_without_graph_breaks(model32, frames, backend):
    truth, points, mask, _ = frames
    torch._dynamo.reset()
    with value_checks(False):
        fn = torch.compile(lambda p, x, m: mixture_nll(model32, p, x, m), fullgraph=True, backend=backend)
        got = fn(truth, points, mask)
    torch.testing.assert_close(got, mixture_nll(model32, truth, points, mask), rtol=1e-5, atol=0.0)


def test_ecm_iteration_compiles_without_graph_breaks(model32, frames):
    """One E-step + M-step step traces into one graph (the inductor speed-up is measured by the benchmark)."""
    truth, points, mask, start = frames
    feats, lw, olog = _step_inputs(model32, truth, points, mask)
    cfg = ECMConfig()
    torch._dynamo.reset()
    with value_checks(False):
        fn = torch.compile(lambda x, w: ecm_step(model32, feats, mask, x, w, start, olog, cfg), fullgraph=True,
                           backend="eager")  # fmt: skip
        got = fn(start, lw)
    ref = ecm_step(model32, feats, mask, start, lw, start, olog, cfg)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_ecm_step_descends_and_is_differentiable(model64):
    truth = random_poses(model64, 2, seed=1, rot=0.5, trans=0.02)
    points, mask, _ = fill_frames(model64, truth, 0.006)
    feats, lw, olog = _step_inputs(model64, truth, points, mask)
    x = model64.clamp(truth + 0.01).requires_grad_()
    x1, lw1, ll0 = ecm_step(model64, feats, mask, x, lw, x.detach(), olog, ECMConfig(outlier_density="box"))
    _, _, ll1 = ecm_step(model64, feats, mask, x1, lw1, x.detach(), olog, ECMConfig(outlier_density="box"))
    assert (ll1 > ll0).all()
    (g,) = torch.autograd.grad(x1.sum(), x)
    assert torch.isfinite(g).all()


def test_autocast_bfloat16_loss_and_refiner_match_float32(model32, frames):
    truth, points, mask, start = frames
    ref_loss = mixture_nll(model32, start, points, mask)
    refiner = HandRefiner(model32, config=refiner_config(coarse_to_fine=()))
    ref = refiner(points, mask, init_pose=start)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        net_out = torch.nn.Linear(27, 27).to(torch.float32)(start)  # a network's bfloat16 output
        assert net_out.dtype == torch.bfloat16
        loss = mixture_nll(model32, start.bfloat16(), points.bfloat16(), mask)
        loss32 = mixture_nll(model32, start, points, mask)
        got = refiner(points, mask, init_pose=start.bfloat16())  # a start rounded to bfloat16
    assert loss.dtype == torch.float32 and loss32.dtype == torch.float32
    # bfloat16 inputs are rounded (8 bits of mantissa): the loss of the rounded inputs, computed in float32
    torch.testing.assert_close(loss, mixture_nll(model32, start.bfloat16().float(), points.bfloat16().float(), mask))
    torch.testing.assert_close(loss32, ref_loss)
    assert (got.keypoints - ref.keypoints).norm(dim=-1).max() < 1e-4  # within 0.1 mm of float32
    assert got.pose.dtype == torch.float32


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Net(torch.nn.Module):
    """A toy pose network with a refiner inside: a learned offset of the start pose, refined."""

    def __init__(self):
        super().__init__()
        self.offset = torch.nn.Linear(27, 27)
        torch.nn.init.zeros_(self.offset.weight)
        torch.nn.init.zeros_(self.offset.bias)
        self.refiner = HandRefiner(HandModel(), backward="unroll", config=refiner_config(coarse_to_fine=()),
                                   unroll_steps=1)  # fmt: skip

    def forward(self, points, mask, start):
        return self.refiner(points, mask, init_pose=start + self.offset(start)).keypoints


def _ddp_worker(rank, world, port, data, out):
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    try:
        torch.manual_seed(0)
        net = torch.nn.parallel.DistributedDataParallel(_Net())
        opt = torch.optim.SGD(net.parameters(), lr=1e-3)
        truth_kp, points, mask, start = (t[rank : rank + 1] for t in data)
        losses = []
        for _ in range(2):
            kp = net(points, mask, start)
            loss = (kp - truth_kp).norm(dim=-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        out[rank] = (torch.cat([p.detach().flatten() for p in net.parameters()]), losses)
    finally:
        torch.distributed.destroy_process_group()


def test_refiner_trains_inside_distributed_data_parallel(model32, frames):
    truth, points, mask, start = frames
    data = (model32.keypoints(truth), points, mask, start)
    with mp.Manager() as manager:
        out = manager.dict()
        mp.spawn(_ddp_worker, args=(2, _free_port(), data, out), nprocs=2, join=True)
        params = {r: out[r][0] for r in range(2)}
        losses = {r: out[r][1] for r in range(2)}
    assert torch.equal(params[0], params[1])  # DDP kept the replicas in step
    assert params[0].abs().sum() > 0  # the gradients reached the network through the refiner
    assert all(torch.isfinite(torch.tensor(v)).all() for v in losses.values())
