"""pcdet_trail.tools.precise_bn: BatchNorm statistics re-estimated for frozen weights (the campaign's smoke run
exercises the command line on a real detector: tests/test_campaign.py)."""
import numpy as np
import pytest
import torch

from pcdet_trail.tools.precise_bn import precise_bn_checkpoint, recompute_bn_statistics
from pcdet_trail.utils.errors import UsageError


class _Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(3, 3)
        self.bn = torch.nn.BatchNorm1d(3, momentum=0.01)

    def forward(self, batch):
        return self.bn(self.lin(batch["x"]))


def test_statistics_are_the_plain_mean_over_the_batches_and_weights_stay():
    torch.manual_seed(0)
    net = _Net()
    batches = [{"x": np.random.default_rng(i).normal(i, 1.0 + i, size=(16, 3)).astype(np.float32)} for i in range(3)]
    weights = {k: v.clone() for k, v in net.state_dict().items() if "running" not in k and "num_batches" not in k}
    net.eval()
    assert recompute_bn_statistics(net, batches, passes=2) == 6
    assert not net.training and net.bn.momentum == 0.01  # mode and momentum restored
    with torch.no_grad():
        outs = [net.lin(torch.as_tensor(b["x"])) for b in batches]  # (converted in place by the passes)
    torch.testing.assert_close(net.bn.running_mean, torch.stack([o.mean(0) for o in outs]).mean(0))
    torch.testing.assert_close(net.bn.running_var, torch.stack([o.var(0, unbiased=True) for o in outs]).mean(0))
    for key, value in weights.items():
        assert torch.equal(net.state_dict()[key], value)


def test_clear_errors():
    with pytest.raises(UsageError, match="no BatchNorm"):
        recompute_bn_statistics(torch.nn.Linear(2, 2), [], passes=1)
    with pytest.raises(UsageError, match="no batch"):
        recompute_bn_statistics(_Net(), [], passes=1)
    with pytest.raises(UsageError, match="--ckpt .*missing.pth: no such file"):
        precise_bn_checkpoint("cfgs/kitti_models/second_tiny.yaml", "missing.pth", "out.pth")
    with pytest.raises(UsageError, match="--passes"):
        precise_bn_checkpoint("cfgs/kitti_models/second_tiny.yaml", "missing.pth", "out.pth", passes=0)
