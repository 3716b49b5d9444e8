"""benchmarks/pretext_shortcut.py: the input-group ablations remove exactly the group they name.

A crafted stand-in for TrailPretrain carries each proposal's identity in one input group only (backbone features,
or TraIL rows, or relative xyz); the real DSLoss scores the embeddings. The ablation that permutes the group holding
the identity must drop the IPD accuracy to chance, the others must leave it at 100 %.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from pcdet_trail.trail.losses import DSLoss

REPO = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("pretext_shortcut", REPO / "benchmarks" / "pretext_shortcut.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


shortcut = _load()
SCENES, NUM, K, C = 2, 32, 4, 8


class IdentityInOneGroup:
    """The embedding of a proposal is a fixed random code (the same in both views) stored in `carrier`
    ('backbone', 'trail' or 'rel_pos'); the other groups hold fresh noise, different in every view."""

    def __init__(self, carrier: str):
        self.carrier = carrier
        self.trail_cfg = SimpleNamespace(use_trail=True)
        self.loss = DSLoss()
        self.generator = torch.Generator().manual_seed(0)

    def _noise(self, *shape) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generator)

    def _code(self, *shape) -> torch.Tensor:  # (B, N, ...): one code per proposal, repeated in both views
        return self._noise(SCENES, 1, *shape).expand(SCENES, 2, *shape).reshape(2 * SCENES, *shape).clone()

    def run_backbone(self, batch):
        return batch

    def group(self, batch):
        neighbours = -self._code(NUM, K, 3) if self.carrier == "rel_pos" else self._noise(2 * SCENES, NUM, K, 3)
        return {"centers": torch.zeros(2 * SCENES, NUM, 3), "neighbours": neighbours,
                "valid": torch.ones(2 * SCENES, NUM, K, dtype=torch.bool)}

    def trail_rows(self, group):
        rows = self._code(NUM, K, C) if self.carrier == "trail" else self._noise(2 * SCENES, NUM, K, C)
        return rows, rows.mean(dim=2)

    def backbone_proposal_features(self, batch, group):
        x_c = self._code(NUM, C) if self.carrier == "backbone" else self._noise(2 * SCENES, NUM, C)
        return x_c, x_c[:, :, None].expand(-1, -1, K, -1).clone()

    def proposal_features(self, batch, group, trail, backbone):
        x_c, x_n = backbone
        x_c, x_n = torch.cat([x_c, trail[1]], dim=-1), torch.cat([x_n, trail[0]], dim=-1)
        return x_c.reshape(-1, 2 * C), x_n.reshape(-1, K, 2 * C)

    def pretext_inputs(self, group, trail, backbone):  # TrailPretrain's input groups
        return {"x_c": backbone[0], "x_n": backbone[1], "valid": group["valid"],
                "rel_pos": group["centers"][:, :, None] - group["neighbours"], "rows": trail[0], "centre_row": trail[1]}

    def embed_inputs(self, batch, group, inputs):
        x_c, x_n = self.proposal_features(batch, group, (inputs["rows"], inputs["centre_row"]),
                                          (inputs["x_c"], inputs["x_n"]))
        return self.embed(x_c, x_n, inputs["valid"], 2 * SCENES, inputs["rel_pos"].reshape(-1, K, 3))

    def embed(self, x_c, x_n, valid, batch, rel_pos):
        z = {"backbone": x_c[:, :C], "trail": x_c[:, C:], "rel_pos": rel_pos.reshape(rel_pos.shape[0], -1)}
        z = torch.nn.functional.normalize(z[self.carrier], dim=1).reshape(batch // 2, 2, NUM, -1)
        return z, z[..., :4]

    def compute_loss(self, z, s):
        z1, z2 = z[:, 0].reshape(-1, z.shape[-1]), z[:, 1].reshape(-1, z.shape[-1])
        s1, s2 = s[:, 0].reshape(-1, s.shape[-1]), s[:, 1].reshape(-1, s.shape[-1])
        return self.loss(z1, z2, s1, s2)


@pytest.mark.parametrize("carrier, removed_by", [("backbone", {"backbone off", "both off"}),
                                                 ("trail", {"geometry off", "both off"}),
                                                 ("rel_pos", {"geometry off", "both off"})])
def test_each_ablation_removes_only_its_group(carrier, removed_by):
    model = IdentityInOneGroup(carrier)
    for ablation in shortcut.ABLATIONS:
        acc = shortcut.ipd_accuracy(model, {}, ablation, seed=0)["ipd_acc"]
        if ablation in removed_by:
            assert acc < 40.0, (carrier, ablation, acc)  # view 2 permuted: only the rows the permutation fixes match
        else:
            assert acc == pytest.approx(100.0), (carrier, ablation, acc)


def test_cli_rejects_mismatched_names():
    with pytest.raises(SystemExit, match="one --names per --ckpt"):
        shortcut.main(["--cfg_file", "a.yaml", "--ckpt", "x.pth", "y.pth", "--names", "only-one"])


def test_raw_match_accuracy_tells_shared_codes_from_noise():
    generator = torch.Generator().manual_seed(1)
    codes = torch.randn(3, 1, 40, 6, generator=generator).expand(3, 2, 40, 6).reshape(6, 40, 6)
    assert shortcut.raw_match_accuracy(codes) == pytest.approx(100.0)  # the same code in both views
    noisy = codes + 0.05 * torch.randn(6, 40, 6, generator=generator)
    assert shortcut.raw_match_accuracy(noisy) == pytest.approx(100.0)
    assert shortcut.raw_match_accuracy(torch.randn(6, 40, 6, generator=generator)) < 20.0  # chance 2.5 %


def test_full_ablation_reports_the_raw_matches():
    out = shortcut.ipd_accuracy(IdentityInOneGroup("trail"), {}, "full", seed=0)
    assert out["match_trail"] == pytest.approx(100.0) and out["match_backbone"] < 40.0
    table = shortcut.format_table({"crafted": {a: out for a in shortcut.ABLATIONS}})
    assert table.splitlines()[2].startswith("| crafted | 100.0 |") and table.count("---:|") == len(shortcut.ABLATIONS) + 2
