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
    dropping = health.CollapseMonitor(patience=2)  # the rank falls far below its value at the start
    said = [dropping.update({"health_emb_std": 1.0, "health_rank": r}) for r in (131.0, 60.0, 25.0, 25.5)]
    assert said[:3] == [None, None, None] and "fell to 25.5 from 131.0" in said[3]


def test_permute_view2_leaves_view1_and_reorders_view2():
    x = torch.arange(4 * 3).reshape(4, 3).float()  # (B=4, N=3): scenes 0, 1, views 1, 2
    perms = torch.tensor([[0, 1, 2], [2, 0, 1], [0, 1, 2], [1, 2, 0]])
    out = health.permute_view2(x, perms)
    assert torch.equal(out[0::2], x[0::2])
    assert torch.equal(out[1], x[1][[2, 0, 1]]) and torch.equal(out[3], x[3][[1, 2, 0]])
    assert torch.equal(health.view2_permutations(4, 5, 7, torch.device("cpu")),
                       health.view2_permutations(4, 5, 7, torch.device("cpu")))


def test_shortcut_accuracies_permute_one_input_group_at_a_time():
    """A crafted 'encoder' that matches by features only: permuting the geometry costs nothing, the features all."""
    feats = torch.randn(2, 6, 4)
    feats[1] = feats[0]  # view 2 = view 1: every proposal finds its partner by its feature
    geometry = {"rows": torch.randn(2, 6, 3)}

    def accuracy(inputs):
        f = inputs["feat"]
        return float((torch.cdist(f[0], f[1]).argmin(1) == torch.arange(6)).float().mean() * 100)

    perms = torch.stack([torch.arange(6), torch.tensor([5, 4, 3, 2, 1, 0])])
    out = health.shortcut_accuracies(accuracy, geometry, {"feat": feats}, perms)
    assert out == {"ipd_acc_geometry_permuted": 100.0, "ipd_acc_features_permuted": 0.0}
    scalars = {"ipd_acc": 100.0, **out}
    assert health.shortcut_verdict(scalars) == "backbone"  # solved by the features alone, geometry unused


def test_shortcut_monitor_warns_when_one_input_solves_it_or_it_stays_at_chance(caplog):
    monitor = health.ShortcutMonitor(interval=10, warmup=20, logger=logging.getLogger("test.shortcut"))
    assert [monitor.due() for _ in range(10)] == [True] + [False] * 8 + [True]
    healthy = {"ipd_acc": 95.0, "ipd_acc_geometry_permuted": 60.0, "ipd_acc_features_permuted": 30.0,
               "ipd_acc_chance": 0.4}
    assert monitor.update(healthy) is None
    with caplog.at_level(logging.WARNING, logger="test.shortcut"):
        text = monitor.update(dict(healthy, ipd_acc_geometry_permuted=94.0))
    assert "solved by the backbone alone" in text and "TraIL / geometry are not used" in text
    assert "solved by the backbone alone" in caplog.text
    assert "geometry alone" in monitor.update(dict(healthy, ipd_acc_features_permuted=93.0))
    at_chance = {"ipd_acc": 1.0, "ipd_acc_geometry_permuted": 1.0, "ipd_acc_features_permuted": 1.0,
                 "ipd_acc_chance": 0.4}
    assert monitor.update(at_chance) is None  # step 10 < warm-up 20
    for _ in range(10):
        monitor.due()
    assert "still at chance after 20 steps" in monitor.update(at_chance)
    assert monitor.update(dict(at_chance, ipd_acc=3.0)) is None  # 3 % > 5 x 0.4 %: learning
    assert len(monitor.warnings) == 3


def test_pretext_health_check_from_logged_scalars():
    used = [{"step": s, "ipd_acc": min(95.0, s / 2), "ipd_acc_geometry_permuted": min(95.0, s / 2) * 0.5,
             "ipd_acc_features_permuted": 1.0} for s in range(10, 201, 10)]
    out = health.pretext_health(used, total_steps=200)
    assert out["passed"] and out["descriptor_used"] and out["backbone_used"] and out["not_solved_early"]
    assert out["geometry_gap"] == pytest.approx(38.5) and out["measures"] == 20
    ignored = [dict(r, ipd_acc_geometry_permuted=r["ipd_acc"] - 1.0) for r in used]
    assert not health.pretext_health(ignored, 200)["descriptor_used"]
    geometry_only = [dict(r, ipd_acc_features_permuted=r["ipd_acc"] - 2.0) for r in used]  # the TraIL alone solves it
    result = health.pretext_health(geometry_only, 200)
    assert result["descriptor_used"] and not result["backbone_used"] and not result["passed"]
    early = [dict(r, ipd_acc=99.0) for r in used]  # solved from the first measure on
    result = health.pretext_health(early, 200)
    assert not result["not_solved_early"] and not result["passed"] and result["early_max_ipd_acc"] == 99.0
    with pytest.raises(ValueError, match="no shortcut measures"):
        health.pretext_health([{"step": 1, "ipd_acc": 5.0}], 10)
