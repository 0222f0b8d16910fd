"""The engine on a GPU (marker ``cuda``; skipped where torch sees none, as in CI):
``benchmarks/gpu_check.sh`` runs these on a lent device. An update on CUDA equals the same update
on the CPU where the algorithm draws no noise (IQL), every algorithm's compiled bf16 update stays
finite and moves the parameters, and a CUDA state round trips."""

from __future__ import annotations

import copy

import pytest
import torch

from tests.train.test_agent import ACT, OBS, TASKS, random_batch, small_config
from train.agent import Agent

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
]


def test_iql_update_on_cuda_equals_cpu():
    cfg = small_config(algorithm="iql")
    batch = random_batch(torch.Generator().manual_seed(0), 2, 24)
    cpu, gpu = (Agent(cfg, OBS, ACT, TASKS, n_runs=2, device=d) for d in ("cpu", "cuda"))
    for _ in range(3):
        cpu.update(batch)
        gpu.update(batch.map(lambda v: v.to("cuda")))
    for name, net in cpu.nets.items():
        for (key, a), b in zip(net.state_dict().items(), gpu.nets[name].state_dict().values(), strict=True):
            assert torch.allclose(a, b.cpu(), atol=1e-4, rtol=1e-4), f"{name}.{key}"


@pytest.mark.parametrize("algorithm", ["cql", "iql", "td3bc"])
def test_compiled_bf16_update_on_cuda_is_finite_and_learns(algorithm):
    cfg = small_config(algorithm=algorithm, precision="bf16", compile=True)
    agent = Agent(cfg, OBS, ACT, TASKS, n_runs=3, device="cuda")
    batch = random_batch(torch.Generator().manual_seed(1), 3, 24).map(lambda v: v.to("cuda"))
    before = [p.detach().clone() for p in agent.nets.parameters()]
    for _ in range(5):
        metrics = agent.update(batch)
    assert all(torch.isfinite(v).all() for v in metrics.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.nets.parameters(), strict=True))


def test_cuda_state_round_trips():
    cfg = small_config(algorithm="cql")
    agent = Agent(cfg, OBS, ACT, TASKS, n_runs=2, device="cuda")
    batch = random_batch(torch.Generator().manual_seed(2), 2, 24).map(lambda v: v.to("cuda"))
    agent.update(batch)
    twin = Agent(cfg, OBS, ACT, TASKS, n_runs=2, seeds=[7, 8], device="cuda")
    twin.load_state_dict(copy.deepcopy(agent.state_dict()))  # a copy, as a checkpoint is
    obs, task = batch.obs, batch.task
    assert torch.equal(agent.act(obs, task), twin.act(obs, task))
    agent.update(batch)
    twin.update(batch)
    assert torch.equal(agent.act(obs, task), twin.act(obs, task))
