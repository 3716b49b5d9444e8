"""Mixed precision on the CPU (pcdet_trail/engine/amp.py): the policy per device and CPU, bf16 (forced, so it
runs on any CPU) against float32 on a tiny SECOND, float32 left bit-identical, the sparse conv under autocast,
and evaluation through eval_utils with `use_amp`."""
import logging
import os
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "models"))
from test_detectors import BOXES, _fresh, _synthetic_batch, _tiny_model, _tiny_second_cfg  # noqa: E402

from pcdet_trail.engine import amp as amp_mod  # noqa: E402
from pcdet_trail.engine.amp import AmpContext, resolve_amp, to_float32  # noqa: E402
from pcdet_trail.ops import spconv  # noqa: E402
from pcdet_trail.ops.spconv.functional import sparse_conv_features  # noqa: E402
from pcdet_trail.utils.cpu_features import Bf16Support  # noqa: E402

CPU = torch.device("cpu")
NO_BF16 = Bf16Support(False, (), "amx_bf16+amx_tile or avx512_bf16", "test")
AMX = Bf16Support(True, ("amx_bf16", "amx_tile"), "", "test")
BF16_RTOL = 2e-2  # bf16 keeps 8 mantissa bits (relative step 2^-8 = 3.9e-3); a few layers accumulate more


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().float(), b.detach().float()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-12))


def _bn_statistics(model, seed=0):
    """Non-trivial BN statistics, as a trained model has them (fresh ones are 0 / 1)."""
    gen = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.05)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) * 0.5 + 0.5)
    return model


@pytest.fixture(scope="module")
def second():
    return _bn_statistics(_tiny_model(_tiny_second_cfg())), _synthetic_batch(BOXES)


# ------------------------------------------------------------------------------------------------- policy
def test_policy_per_device_and_cpu():
    assert resolve_amp(CPU, False).enabled is False
    on_amx = resolve_amp(CPU, True, force_bf16=False, support=AMX)
    assert (on_amx.enabled, on_amx.dtype, on_amx.emulated) == (True, torch.bfloat16, False)
    plain = resolve_amp(CPU, True, force_bf16=False, support=NO_BF16)
    assert plain.enabled is False and "amx_bf16+amx_tile or avx512_bf16" in plain.reason
    assert "float32" in plain.reason and "PCDET_TRAIL_FORCE_BF16" in plain.reason
    forced = resolve_amp(CPU, True, force_bf16=True, support=NO_BF16)
    assert (forced.enabled, forced.dtype, forced.emulated) == (True, torch.bfloat16, True)
    cuda = resolve_amp(torch.device("cuda"), True)
    assert (cuda.enabled, cuda.dtype) == (True, torch.float16)


def test_force_env_and_grad_scaler_only_for_fp16(monkeypatch):
    monkeypatch.setenv("PCDET_TRAIL_FORCE_BF16", "1")
    ctx = AmpContext(CPU, True, policy=resolve_amp(CPU, True, support=NO_BF16))
    assert ctx.enabled and ctx.dtype == torch.bfloat16 and not ctx.scaler.is_enabled()
    monkeypatch.setenv("PCDET_TRAIL_FORCE_BF16", "0")
    assert not resolve_amp(CPU, True, support=NO_BF16).enabled


def test_reason_is_logged_once(caplog):
    logger = logging.getLogger("test_amp_once")
    policy = resolve_amp(CPU, True, force_bf16=False, support=Bf16Support(False, ("bf16",), "test-only flags", "x"))
    with caplog.at_level(logging.INFO, logger="test_amp_once"):
        amp_mod.log_once(logger, policy)
        amp_mod.log_once(logger, policy)
    assert sum("test-only flags" in r.message for r in caplog.records) == 1


def test_to_float32_keeps_containers():
    sparse = spconv.SparseConvTensor(torch.ones(2, 3, dtype=torch.bfloat16), torch.zeros(2, 4, dtype=torch.int32),
                                     [4, 4, 4], 1)
    data = {"a": torch.ones(2, dtype=torch.bfloat16), "b": [torch.ones(1, dtype=torch.float16)], "n": np.ones(2),
            "s": sparse, "i": torch.ones(2, dtype=torch.int64)}
    out = to_float32(data)
    assert out is data and data["a"].dtype == torch.float32 and data["b"][0].dtype == torch.float32
    assert data["s"].features.dtype == torch.float32 and data["i"].dtype == torch.int64


# ------------------------------------------------------------------------------------------- tiny SECOND
def test_fp32_path_unchanged(second):
    """Amp off, and --use_amp on a CPU without bf16: the very same float32 numbers as a plain forward."""
    model, batch = second
    model.eval()
    with torch.no_grad():
        plain = model(_fresh(batch))[0]
        for ctx in (AmpContext(CPU, False), AmpContext(CPU, True, policy=resolve_amp(CPU, True, False, NO_BF16))):
            assert not ctx.enabled
            with ctx.autocast(model):
                again = model(_fresh(batch))[0]
            for p, q in zip(plain, again):
                for key in p:
                    assert torch.equal(p[key], q[key]), key


def test_bf16_eval_agrees_with_fp32(second):
    model, batch = second
    model.eval()
    ctx = AmpContext(CPU, True, force_bf16=True)
    d32, d16 = _fresh(batch), _fresh(batch)
    with torch.no_grad():
        model(d32)
        with ctx.autocast(model):
            model(d16)
    for key in ("spatial_features", "spatial_features_2d", "batch_cls_preds", "batch_box_preds"):
        assert d16[key].dtype == torch.float32, key  # the heads and post-processing get float32
        assert _rel(d16[key], d32[key]) < BF16_RTOL, key
    assert _rel(d16["spatial_features_2d"], d32["spatial_features_2d"]) > 0  # bf16 really ran
    assert d16["spatial_features_2d"].is_contiguous(memory_format=torch.channels_last)  # auto under CPU autocast
    assert d32["spatial_features_2d"].is_contiguous()


def test_bf16_train_step_matches_fp32_losses_and_grads(second):
    model, batch = second
    model.train()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    ctx = AmpContext(CPU, True, force_bf16=True)
    results = []
    for use in (False, True):
        model.load_state_dict(state)
        model.zero_grad()
        with (ctx.autocast(model) if use else torch.autocast("cpu", enabled=False)):
            ret, tb, _ = model(_fresh(batch))
        assert ret["loss"].dtype == torch.float32
        ret["loss"].backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        results.append((tb, grads))
        bn = model.backbone_2d.blocks[0][2]
        assert bn.running_mean.dtype == torch.float32  # BN statistics stay float32
    (tb32, g32), (tb16, g16) = results
    model.load_state_dict(state)
    for key in ("rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir"):
        assert abs(tb16[key] - tb32[key]) <= BF16_RTOL * abs(tb32[key]) + 1e-3, key
    assert set(g16) == set(g32)
    # bf16 rounding compounds over the ~20 backbone layers of the backward: measured cosines 0.88-0.98 in the
    # backbones (0.999 with the 2D backbone alone in bf16), 0.9996+ in the float32 head
    for name, grad in g32.items():
        cos = float(torch.nn.functional.cosine_similarity(g16[name].flatten(), grad.flatten(), dim=0))
        assert cos > (0.99 if name.startswith("dense_head") else 0.8), (name, cos)


# ------------------------------------------------------------------------------------------- sparse conv
def _sparse_input(channels: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    coords = torch.unique(torch.randint(0, 12, (400, 3), generator=gen), dim=0)
    indices = torch.cat([torch.zeros(len(coords), 1, dtype=torch.int64), coords], 1).int()
    return spconv.SparseConvTensor(torch.randn(len(coords), channels, generator=gen), indices, [12, 12, 12], 1)


@pytest.mark.parametrize("backend", ["torch", "numba"])
@pytest.mark.parametrize("channels", [(8, 16), (32, 64)], ids=["fused-kernel", "gemm"])
def test_sparse_conv_under_autocast(backend, channels):
    from pcdet_trail.ops import _numba

    if backend == "numba" and not _numba.use_kernels(CPU):
        pytest.skip("numba kernels are switched off (PCDET_TRAIL_NO_NUMBA) or numba is missing")
    torch.manual_seed(0)
    conv = spconv.SubMConv3d(channels[0], channels[1], 3, bias=False, indice_key="k")
    x = _sparse_input(channels[0])
    book = conv._rulebook(x, dict(x.indice_dict))
    feats = x.features.clone().requires_grad_(True)
    ref = sparse_conv_features(feats, conv.weight, book, backend=backend)
    (ref_gx, ref_gw) = torch.autograd.grad(ref.square().sum(), (feats, conv.weight))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = sparse_conv_features(feats, conv.weight, book, backend=backend)
    assert out.dtype == torch.float32  # sums over kernel offsets in float32
    gx, gw = torch.autograd.grad(out.square().sum(), (feats, conv.weight))
    assert _rel(out, ref) < BF16_RTOL and _rel(gx, ref_gx) < BF16_RTOL and _rel(gw, ref_gw) < BF16_RTOL
    if backend == "torch" or channels[0] * channels[1] > 512:  # the GEMM ran in bf16
        assert _rel(out, ref) > 0


@pytest.mark.parametrize("conv_kind", ["subm", "strided"])
def test_bf16_rows_equal_the_per_offset_casts(conv_kind, monkeypatch):
    """The wide layers' bf16 path (input cast once, bf16 rows moved, GEMMs over bucketed row counts) gives what
    casting each gathered block did: forward and both gradients bit for bit, with row counts below, at and above
    the bucket size."""
    from pcdet_trail.ops import _numba
    from pcdet_trail.ops.spconv import functional

    if not _numba.use_kernels(CPU):
        pytest.skip("numba kernels are switched off (PCDET_TRAIL_NO_NUMBA) or numba is missing")
    monkeypatch.setattr(functional, "ROW_BUCKET", 32)
    torch.manual_seed(0)
    if conv_kind == "subm":
        conv = spconv.SubMConv3d(32, 48, 3, bias=False, indice_key="k")
    else:
        conv = spconv.SparseConv3d(32, 48, 3, stride=2, padding=1, bias=False)
    x = _sparse_input(32)
    book = conv._rulebook(x, dict(x.indice_dict))
    counts = np.diff(np.asarray(book.pair_ptr))
    assert (counts % 32 != 0).any() and counts.max() > 32  # padded and multi-bucket offsets both occur
    results = {}
    for rows in (False, True):
        monkeypatch.setattr(functional, "BF16_ROWS", rows)
        feats = x.features.clone().requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = sparse_conv_features(feats, conv.weight, book, backend="numba")
        results[rows] = (out, *torch.autograd.grad(out.square().sum(), (feats, conv.weight)))
    for old, new in zip(results[False], results[True]):
        assert torch.equal(old, new)


# -------------------------------------------------------------------------------------------- evaluation
def test_eval_utils_honours_use_amp(second, tmp_path, monkeypatch):
    from pcdet_trail.engine import eval_utils

    model, batch = second
    seen = []
    monkeypatch.setattr(eval_utils, "_infer_batches",
                        lambda cfg, model, loader, rank, save_dir, infer_time, logger, amp=None: (seen.append(amp), (
                            [], eval_utils.new_recall_metric(cfg)))[1])
    monkeypatch.setattr(eval_utils, "_evaluate_on_rank0", lambda *a, **k: {"ok": True})
    monkeypatch.setenv("PCDET_TRAIL_FORCE_BF16", "1")
    cfg = SimpleNamespace(MODEL=_tiny_second_cfg().MODEL)
    loader = SimpleNamespace(dataset=[0])
    for use_amp in (False, True):
        args = SimpleNamespace(use_amp=use_amp, fuse=False, save_to_file=False, infer_time=False)
        assert eval_utils.eval_one_epoch(cfg, args, model, loader, 1, logging.getLogger("t"),
                                         result_dir=tmp_path) == {"ok": True}
    assert [a.enabled for a in seen] == [False, True] and seen[1].dtype == torch.bfloat16


def test_train_model_with_forced_bf16(tmp_path, monkeypatch):
    """The training loop with --use_amp and bf16 forced: steps run, no GradScaler, weights stay float32."""
    sys.path.insert(0, os.path.dirname(__file__))
    from test_train_utils import run, setup  # the tiny plugin detector and its loader

    monkeypatch.setenv("PCDET_TRAIL_FORCE_BF16", "1")
    cfg, loader, model, optimizer = setup(tmp_path, epochs=1)
    before = [p.detach().clone() for p in model.parameters()]
    assert run(cfg, loader, model, optimizer, tmp_path / "ckpt", use_amp=True) == 2
    assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in model.parameters())
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters()))


def test_pointrcnn_runs_under_forced_bf16(tmp_path):
    """PointNet++ (channels-last shared MLPs, first-conv projection) under CPU autocast: a train step with
    finite float32 losses and gradients, and an eval forward close to float32."""
    from easydict import EasyDict
    from test_pointrcnn import dataset_stub, synthetic_batch, write_tiny_cfg

    from pcdet_trail.config import cfg_from_yaml_file
    from pcdet_trail.models import build_network

    cfg = cfg_from_yaml_file(str(write_tiny_cfg(tmp_path)), EasyDict())
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset_stub(cfg))
    ctx = AmpContext(CPU, True, force_bf16=True)
    batch = synthetic_batch()
    model.train()
    np.random.seed(0)
    with ctx.autocast(model):
        ret, tb, _ = model(_fresh(batch))
    assert ret["loss"].dtype == torch.float32 and torch.isfinite(ret["loss"])
    ret["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    model.eval()
    with torch.no_grad():
        d32, d16 = _fresh(batch), _fresh(batch)
        model(d32)
        with ctx.autocast(model):
            model(d16)
    assert d16["point_features"].dtype == torch.float32
    assert _rel(d16["point_features"], d32["point_features"]) < 5e-2


def test_amp_modules_choose_the_autocast_regions():
    """cfg OPTIMIZATION.AMP_MODULES: the named child modules run under autocast, the others in float32; a name the
    detector does not have is a ConfigError naming the key and the modules it has."""
    from pcdet_trail.utils.errors import ConfigError

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.backbone_3d, self.trail_mae, self.trail_loss = (torch.nn.Linear(4, 4) for _ in range(3))

        def forward(self, x):
            return self.trail_loss(self.trail_mae(self.backbone_3d(x)))

    net, seen = Net(), {}
    for name, module in net.named_children():
        module.register_forward_hook(lambda m, i, o, name=name: seen.__setitem__(name, o.dtype))
    policy = resolve_amp(torch.device("cpu"), True, force_bf16=True)
    default = AmpContext(torch.device("cpu"), True, policy=policy)
    with default.autocast(net):
        net(torch.randn(2, 4))
    assert seen == {"backbone_3d": torch.bfloat16, "trail_mae": torch.float32, "trail_loss": torch.float32}
    wider = AmpContext(torch.device("cpu"), True, policy=policy, modules=["backbone_3d", "trail_mae"])
    with wider.autocast(net):
        net(torch.randn(2, 4))
    assert seen == {"backbone_3d": torch.bfloat16, "trail_mae": torch.bfloat16, "trail_loss": torch.float32}
    wrong = AmpContext(torch.device("cpu"), True, policy=policy, modules=["backbone_3d", "trail_head"])
    with pytest.raises(ConfigError, match="OPTIMIZATION.AMP_MODULES: 'trail_head' is not a module of Net; "
                                          "expected some of backbone_3d, trail_mae, trail_loss"):
        wrong.autocast(net)
