"""Pre-training health scalars (pcdet_trail/trail/health.py) on crafted embeddings, features and scores."""
import logging

import numpy as np
import pytest
import torch

from pcdet_trail.trail import health


def test_embedding_std_tells_a_spread_embedding_from_a_collapsed_one():
    torch.manual_seed(0)
    spread = torch.randn(2048, 32)
    assert health.embedding_std(spread) == pytest.approx(1.0, abs=0.05)
    collapsed = torch.ones(2048, 32) + 1e-3 * torch.randn(2048, 32)
    assert health.embedding_std(collapsed) < 0.01 < health.EMB_STD_FLOOR
    assert np.isnan(health.embedding_std(torch.randn(1, 32)))


def test_effective_rank_counts_the_directions_used():
    torch.manual_seed(0)
    line = torch.randn(500, 1) * torch.randn(1, 64)  # rank 1
    assert health.effective_rank(line) == pytest.approx(1.0, abs=1e-3)
    three = torch.randn(500, 3) @ torch.linalg.qr(torch.randn(64, 3))[0].t()  # 3 equal directions
    assert health.effective_rank(three) == pytest.approx(3.0, abs=0.3)
    iso = torch.randn(4000, 64)
    assert 55.0 < health.effective_rank(iso) <= 64.0
    assert health.effective_rank(torch.ones(10, 8)) == 0.0  # constant features: nothing after centring


def test_prototype_entropy_is_one_for_uniform_and_zero_for_one_prototype():
    uniform = torch.eye(16).repeat(8, 1)  # every prototype wins 8 times
    assert health.prototype_entropy(uniform) == pytest.approx(1.0)
    single = torch.zeros(100, 16)
    single[:, 3] = 1.0
    assert health.prototype_entropy(single) == pytest.approx(0.0)


def test_health_scalars_keys():
    out = health.health_scalars(torch.randn(64, 8), torch.randn(64, 4), torch.randn(64, 16),
                                torch.tensor([1.0, 0.0] * 32))
    assert set(out) == {"health_emb_std", "health_rank", "health_proto_entropy", "health_on_plane"}
    assert out["health_on_plane"] == pytest.approx(0.5)
    assert "health_on_plane" not in health.health_scalars(torch.randn(4, 8), torch.randn(4, 4), torch.randn(4, 16))


def test_collapse_monitor_warns_after_patience_then_every_repeat(caplog):
    monitor = health.CollapseMonitor(patience=3, repeat=5, logger=logging.getLogger("tests.health"))
    healthy = {"health_emb_std": 0.8, "health_rank": 20.0}
    collapsed = {"health_emb_std": 0.01, "health_rank": 20.0}
    with caplog.at_level(logging.WARNING, logger="tests.health"):
        said = [monitor.update(collapsed) for _ in range(2)] + [monitor.update(healthy)]  # interrupted: reset
        said += [monitor.update(collapsed) for _ in range(13)]
    warned_at = [i for i, text in enumerate(said) if text]
    assert warned_at == [5, 10, 15]  # 3rd, 8th and 13th bad step in a row
    assert "instance-embedding std 0.010" in said[5] and monitor.warnings == 3
    assert sum("collapsing" in r.getMessage() for r in caplog.records) == 3
    low_rank = health.CollapseMonitor(patience=1)
    assert "effective rank" in low_rank.update({"health_emb_std": 0.8, "health_rank": 1.2})
