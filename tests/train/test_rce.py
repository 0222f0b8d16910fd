"""RCE: loss pieces against a plain loop, the critic ranks states near success above far ones,
and policy ``rce`` trains the RCE objective on the data of ``uds`` (fit, ensembles, compare)."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch

from relabel.registry import REGISTRY
from tests.train.conftest import TINY_TRAINER, record_identity, write_fake_out
from train.agent import Agent
from train.algos import rce
from train.compare import _fit_chunk
from train.config import ConfigError, TrainError, make_config
from train.loop import fit, fit_many, run_algorithm
from train.losses import Batch
from train.report import RunRef
from train.trainer import Job


def _bce(logit: float, label: float) -> float:
    c = 1.0 / (1.0 + math.exp(-logit))
    return -(label * math.log(c) + (1.0 - label) * math.log(1.0 - c))


def test_labels_and_classifier_loss_equal_a_loop_reference():
    g = torch.Generator().manual_seed(0)
    runs, rows, gamma = 2, 7, 0.9
    logits, example_logits = torch.randn(runs, 2, rows, generator=g), torch.randn(runs, 2, rows, generator=g)
    next_logits = torch.randn(runs, rows, generator=g) * 2
    terminals = (torch.rand(runs, rows, generator=g) < 0.3).float()
    examples = (torch.rand(runs, rows, generator=g) < 0.4).float()
    examples[1] = 0.0  # a run whose batch holds no success example
    weights = torch.rand(runs, rows, generator=g)
    targets, label_weights = rce.labels(next_logits, terminals, gamma)
    got = rce.classifier_loss(logits, example_logits, targets, label_weights, examples, weights, gamma)
    for r in range(runs):
        transitions, positives, count = 0.0, 0.0, 0
        for b in range(rows):
            w = (1 - terminals[r, b].item()) * math.exp(next_logits[r, b].item())  # C'/(1-C')
            y = gamma * w / (1 + gamma * w)
            assert targets[r, b].item() == pytest.approx(y, rel=1e-5)
            assert label_weights[r, b].item() == pytest.approx(1 + gamma * w, rel=1e-5)
            for k in range(2):
                transitions += weights[r, b].item() * (1 + gamma * w) * _bce(logits[r, k, b].item(), y) / rows
                if examples[r, b]:
                    positives += weights[r, b].item() * _bce(example_logits[r, k, b].item(), 1.0)
            count += int(examples[r, b].item())
        want = transitions + (1 - gamma) * positives / max(count, 1)
        assert got[r].item() == pytest.approx(want, rel=1e-5)


def test_examples_are_the_raw_reward_1_rows_and_a_zero_scale_is_refused():
    rewards = torch.tensor([[-5.0, 5.0, -5.0]])  # 10 r - 5
    assert rce.example_mask(rewards, 10.0, -5.0).tolist() == [[0.0, 1.0, 0.0]]
    with pytest.raises(ConfigError, match="reward_scale"):
        make_config("cpu", algorithm="rce", reward_scale=0.0)


@pytest.fixture
def one_thread():
    """Tiny networks run fastest on one thread (and do not fight a loaded machine's other work)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("cql_alpha", [0.1, 0.0])
def test_critic_ranks_states_near_success_above_far_ones(one_thread, cql_alpha):
    """A 1-D chain s' = s + 0.1 a on [0, 1]; the examples are the rows at s >= 0.9. With
    ``cql_alpha: 0`` the CQL term and its sampled actions are gone (plain RCE)."""
    g = torch.Generator().manual_seed(0)
    cfg = make_config("cpu", algorithm="rce", actor_hidden=(16, 16), critic_hidden=(16, 16), n_sampled_actions=2,
                      discount=0.9, critic_lr=1e-3, actor_lr=1e-3, cql_alpha=cql_alpha, eval_episodes=0)  # fmt: skip
    n, rows = 1000, 64
    s = torch.rand(n, 1, generator=g)
    a = torch.rand(n, 1, generator=g) * 2 - 1
    s_next, rewards = (s + 0.1 * a).clamp(0, 1), (s[:, 0] >= 0.9).float()
    model = Agent(cfg, 1, 1, 1)
    for _ in range(150):
        i = torch.randint(0, n, (rows,), generator=g)
        metrics = model.update(Batch(obs=s[i][None], action=a[i][None], reward=rewards[i][None],
                                     next_obs=s_next[i][None], terminal=torch.zeros(1, rows),
                                     weight=torch.ones(1, rows), task=torch.zeros(1, rows, dtype=torch.long)))
    probe = torch.tensor([0.1, 0.5, 0.95])[None, :, None]
    task = torch.zeros(1, 3, dtype=torch.long)
    logits = model.q(probe, model.act(probe, task), task)[0]
    assert logits[0] < logits[1] < logits[2], logits
    assert ("cql_gap" in metrics) == (cql_alpha > 0)


def _with_rce(out):
    """Add policy ``rce`` to a fake build: the files of ``uds``, the registry's facts."""
    shutil.copytree(out / "uds", out / "rce")
    manifest = json.loads((out / "manifest.json").read_text())
    entry = json.loads(json.dumps(manifest["policies"]["uds"]).replace("uds/", "rce/").replace("uds.hdf5", "rce.hdf5"))
    manifest["policies"]["rce"] = {**entry, "kind": "rce", "facts": REGISTRY["rce"].facts()}
    (out / "manifest.json").write_text(json.dumps(manifest))
    return record_identity(out)


def test_policy_rce_trains_the_rce_objective_on_the_uds_rows(tmp_path):
    out = _with_rce(write_fake_out(tmp_path / "out"))
    cfg = make_config("cpu", **TINY_TRAINER, steps=3)
    assert run_algorithm(out, "rce", cfg) == "rce" and run_algorithm(out, "uds", cfg) == "cql"
    fit(out, "rce", cfg, tmp_path / "run", progress=False)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["algorithm"] == "rce"
    with pytest.raises(TrainError, match="one algorithm"):
        fit_many(out, [Job("uds", 0, tmp_path / "a"), Job("rce", 0, tmp_path / "b")], cfg, progress=False)


def test_compare_trains_rce_in_an_ensemble_of_its_own(tmp_path):
    out = _with_rce(write_fake_out(tmp_path / "out"))
    calls = []

    def record(out_dir, jobs, config, **kwargs):
        calls.append(sorted(j.policy for j in jobs))

    chunk = [RunRef(p, 0, tmp_path / p) for p in ("none", "uds", "rce")]
    _fit_chunk(out, chunk, make_config("cpu", **TINY_TRAINER, steps=3), record, progress=False)
    assert sorted(calls) == [["none", "uds"], ["rce"]]
    assert REGISTRY["rce"].name == "RCE" and REGISTRY["rce"].plan is REGISTRY["uds"].plan
