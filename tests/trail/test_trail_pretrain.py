"""TrailPretrain: BEV / point feature sampling, cfg variants, a few pre-training steps with a falling loss
(transfer into the fine-tuning detectors: test_trail_transfer.py; scripts/train.py: test_trail_train_script.py)."""
import copy

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.models import build_network, load_data_to_device
from pcdet_trail.trail.bev_sampling import bev_bilinear_sample, point_feature_interpolate
from pcdet_trail.utils.errors import ConfigError
from trail_helpers import BACKBONE_MODULES, TINY, kitti_root, load_cfg, make_dataset  # noqa: F401 (fixture)

# ----------------------------------------------------------------------------------------------- sampling
def test_bev_sampling_is_bilinear_with_exact_pixels():
    torch.manual_seed(0)
    features = torch.randn(2, 3, 6, 8)  # (B, C, H, W)
    pcr, voxel, stride = [0.0, -4.0, -3.0, 6.4, 4.0, 1.0], [0.1, 0.1, 0.2], 8.0  # a pixel is 0.8 m
    # pixel (v=2, u=5) exactly, and a point between pixels
    xyz = torch.tensor([[[5 * 0.8, -4.0 + 2 * 0.8, 0.0], [0.8 * 2.25, -4.0 + 0.8 * 3.5, 1.0]]]).repeat(2, 1, 1)
    out = bev_bilinear_sample(features, xyz, pcr, voxel, stride)  # (B, Q, C)
    torch.testing.assert_close(out[:, 0], features[:, :, 2, 5])
    manual = (features[:, :, 3, 2] * 0.75 * 0.5 + features[:, :, 3, 3] * 0.25 * 0.5
              + features[:, :, 4, 2] * 0.75 * 0.5 + features[:, :, 4, 3] * 0.25 * 0.5)
    torch.testing.assert_close(out[:, 1], manual)
    # outside the map: clamped to the border pixel
    far = torch.tensor([[[100.0, 100.0, 0.0]]]).repeat(2, 1, 1)
    torch.testing.assert_close(bev_bilinear_sample(features, far, pcr, voxel, stride)[:, 0], features[:, :, 5, 7])


def test_bev_sampling_equals_grid_sample_align_corners_border():
    torch.manual_seed(1)
    features = torch.randn(2, 5, 9, 11, dtype=torch.float64)
    pcr, voxel, stride = [-4.4, -3.6, -3.0, 4.4, 3.6, 1.0], [0.1, 0.1, 0.2], 8.0
    xyz = torch.rand(2, 50, 3, dtype=torch.float64) * 12 - 6  # some points outside the map
    u = (xyz[..., 0] - pcr[0]) / voxel[0] / stride
    v = (xyz[..., 1] - pcr[1]) / voxel[1] / stride
    grid = torch.stack([2 * u / (11 - 1) - 1, 2 * v / (9 - 1) - 1], dim=-1)[:, :, None]
    expected = torch.nn.functional.grid_sample(features, grid, mode="bilinear", padding_mode="border",
                                               align_corners=True)[..., 0].transpose(1, 2)
    torch.testing.assert_close(bev_bilinear_sample(features, xyz, pcr, voxel, stride), expected)


def test_point_feature_interpolation_hits_backbone_points():
    coords = torch.tensor([[0, 0.0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [1, 5, 5, 5], [1, 6, 5, 5], [1, 5, 6, 5]])
    feats = torch.arange(12, dtype=torch.float32).reshape(6, 2)
    xyz = torch.tensor([[[1.0, 0, 0]], [[5.0, 5, 5]]])
    out = point_feature_interpolate(coords, feats, xyz)
    torch.testing.assert_close(out[0, 0], feats[1], atol=1e-5, rtol=0)
    torch.testing.assert_close(out[1, 0], feats[3], atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------------------- model
@pytest.fixture(scope="module")
def tiny_batch(kitti_root):
    torch.manual_seed(0)
    np.random.seed(0)
    cfg = load_cfg(TINY)
    dataset, loader = make_dataset(cfg.DATA_CONFIG, kitti_root, cfg.CLASS_NAMES, training=True)
    return cfg, dataset, next(iter(loader))


def _copy(batch: dict) -> dict:
    out = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in batch.items()}
    return load_data_to_device(out, "cpu")


def test_backbone_keys_are_those_of_the_fine_tuning_detector(tiny_batch):
    cfg, dataset, _ = tiny_batch
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    ft_cfg = load_cfg(ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml")
    finetune = build_network(ft_cfg.MODEL, len(ft_cfg.CLASS_NAMES), dataset)
    ours = {k: v.shape for k, v in model.state_dict().items() if k.startswith(BACKBONE_MODULES)}
    theirs = {k: v.shape for k, v in finetune.state_dict().items() if k.startswith(BACKBONE_MODULES)}
    assert ours == theirs and len(ours) > 50
    others = {k.split(".")[0] for k in model.state_dict() if not k.startswith(BACKBONE_MODULES)}
    assert others == {"global_step", "trail_input", "trail_mae", "trail_head", "trail_embed"}  # EMBED bn: its statistics
    assert model.has_predictions is False


def test_pretraining_steps_lower_the_loss(tiny_batch):
    cfg, dataset, batch = tiny_batch
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(4):
        ret, tb_dict, disp_dict = model(_copy(batch))
        optimizer.zero_grad()
        ret["loss"].backward()
        optimizer.step()
        losses.append(ret["loss"].item())
    assert set(tb_dict) >= {"loss_ipd", "loss_ics", "ipd_acc", "loss_ds"} and disp_dict == {}
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0] and losses[-1] < losses[-2], losses
    assert tb_dict["trail_valid_neighbours"] > 1.0  # balls hold more than their centre
    # the health scalars (trail/health.py) are logged every step, in their ranges
    assert 0.0 < tb_dict["health_emb_std"] <= 1.5 and 1.0 <= tb_dict["health_rank"] <= 256.0  # C = 256 BEV channels
    assert 0.0 < tb_dict["health_proto_entropy"] <= 1.0 and 0.0 <= tb_dict["health_on_plane"] <= 1.0
    assert model.collapse_monitor.bad_steps == 0  # a healthy start does not count towards the warning


@pytest.mark.parametrize("overrides", [
    {"DESCRIPTOR": {"ENABLED": False}},  # ProposalContrast-style baseline
    {"MAE": {"NUM_HEADS": 1, "NUM_LAYERS": 1, "D_MODEL": 64}},  # multi-head off
    {"DESCRIPTOR": {"RING_RESTRICTED": True, "LEXSORT": False, "CENTER_ROW": "first", "NORMALIZE": "radius",
                    "POINTS": "slots", "BALL_SCALE": "view"}},
    {"DESCRIPTOR": {"RING_RESTRICTED": True}},  # R-TraIL over the whole ball (POINTS cloud)
    {"DESCRIPTOR": {"ROWS": "point", "NORMALIZE": "proposal_max"}},
    {"DESCRIPTOR": {"ROWS": "tokens", "RESIZE": [24, 7]}},
    {"DESCRIPTOR": {"ROWS": "tokens"}},  # as many rows as slots: still the rows, not the slots
    {"DESCRIPTOR": {"EMBED": "bn"}},
    {"DESCRIPTOR": {"EMBED": "mlp", "EMBED_CHANNELS": 24, "ROWS": "point"}},
])
def test_cfg_variants_run(tiny_batch, overrides):
    cfg, dataset, batch = tiny_batch
    model_cfg = copy.deepcopy(cfg.MODEL)
    for block, values in overrides.items():
        model_cfg.TRAIL[block].update(values)
    model = build_network(model_cfg, len(cfg.CLASS_NAMES), dataset)
    model.eval()
    with torch.no_grad():
        ret, tb_dict, _ = model(_copy(batch))
    assert torch.isfinite(ret["loss"])
    if model.trail_cfg.rows_are_tokens:  # the neighbour features are the centre's, once per TraIL row
        with torch.no_grad():
            batch_dict = model.run_backbone(_copy(batch))
            group = model.group(batch_dict)
            x_c, x_n = model.backbone_proposal_features(batch_dict, group)
        assert x_n.shape[2] == model_cfg.TRAIL.DESCRIPTOR.RESIZE[0] and torch.equal(x_n[:, :, -1], x_c)
        assert bool(model.token_valid(group).all())
    if not model.trail_cfg.use_trail:
        assert isinstance(model.trail_input, torch.nn.Linear) and model.trail_input.in_features == 256  # no TraIL
    if model.trail_cfg.use_trail:  # P* = F (256) ⊕ the embedded TraIL (W_t for none / bn, EMBED_CHANNELS for mlp)
        width = 24 if model.trail_cfg.embed == "mlp" else 7
        assert model.trail_input.in_features == 256 + width


def test_proposalcontrast_encoder_variant_trains_and_uses_positions(tiny_batch):
    """ENCODER proposalcontrast with the descriptor off: ProposalContrast's own pre-training (its encoder, not the
    MAE); its loss falls over a few steps and the relative positions reach the encoder."""
    cfg, dataset, batch = tiny_batch
    model_cfg = copy.deepcopy(cfg.MODEL)
    model_cfg.TRAIL.ENCODER = "proposalcontrast"
    model_cfg.TRAIL.DESCRIPTOR.ENABLED = False
    torch.manual_seed(0)
    model = build_network(model_cfg, len(cfg.CLASS_NAMES), dataset)
    assert hasattr(model, "trail_pc_encoder") and not hasattr(model, "trail_mae")
    width = model_cfg.TRAIL.MAE.get("ATTN_CHANNELS", None) or 64 // 4  # the cfg's, else ProposalContrast's C / 4
    assert model.trail_pc_encoder.query.out_features == width
    seen = []
    model.trail_pc_encoder.pos_mlp.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].abs().max()))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    model.train()
    for _ in range(3):
        ret, _, _ = model(_copy(batch))
        optimizer.zero_grad()
        ret["loss"].backward()
        optimizer.step()
        losses.append(ret["loss"].item())
    assert losses[-1] < losses[0] and 0.0 < float(seen[0]) <= model.trail_cfg.radius + 1e-4
    model_cfg.TRAIL.ENCODER = "pointnet"
    with pytest.raises(ConfigError, match="MODEL.TRAIL.ENCODER: expected one of"):
        build_network(model_cfg, 3, dataset)


def test_bad_trail_cfg_is_a_one_line_error(tiny_batch):
    cfg, dataset, _ = tiny_batch
    model_cfg = copy.deepcopy(cfg.MODEL)
    model_cfg.TRAIL.DESCRIPTOR.RESIZE = [8, 7]
    with pytest.raises(ConfigError, match="RESIZE: expected \\[rows, width\\] with rows = NSAMPLE=16 for ROWS rank"):
        build_network(model_cfg, 3, dataset)
    for key, value, message in (("POINTS", "ball", "POINTS: expected one of"), ("ROWS", "pairs", "ROWS: expected one of")):
        model_cfg = copy.deepcopy(cfg.MODEL)
        model_cfg.TRAIL.DESCRIPTOR[key] = value
        with pytest.raises(ConfigError, match=message):
            build_network(model_cfg, 3, dataset)
    model_cfg = copy.deepcopy(cfg.MODEL)
    model_cfg.TRAIL.DESCRIPTOR.update({"ROWS": "point", "RESIZE": [16, 5]})
    with pytest.raises(ConfigError, match="ROWS point gives each neighbour its own k=7 distances"):
        build_network(model_cfg, 3, dataset)
    model_cfg = copy.deepcopy(cfg.MODEL)
    model_cfg.DENSE_HEAD = EasyDict({"NAME": "AnchorHeadSingle"})
    with pytest.raises(ConfigError, match="MODEL.DENSE_HEAD: TrailPretrain builds only the backbone"):
        build_network(model_cfg, 3, dataset)


def test_descriptor_nsample_computes_the_trail_over_a_larger_ball_sample(tiny_batch):
    """DESCRIPTOR.POINTS pool: a second ball query of K_t = NSAMPLE points of the pool, whose lexsorted TraIL is
    resized to RESIZE."""
    from pcdet_trail.trail.descriptor import trail_descriptor

    cfg, dataset, batch = tiny_batch
    model_cfg = copy.deepcopy(cfg.MODEL)
    model_cfg.TRAIL.DESCRIPTOR.update({"NSAMPLE": 64, "POINTS": "pool", "BALL_SCALE": "view"})
    model = build_network(model_cfg, len(cfg.CLASS_NAMES), dataset)
    model.eval()
    with torch.no_grad():
        torch.manual_seed(0)
        batch_dict = model.run_backbone(_copy(batch))
        group = model.group(batch_dict)
        rows, centre = model.trail_rows(group)
        batch_size, num = group["centers"].shape[:2]
        assert group["trail_points"].shape == (batch_size, num, 64, 3) and rows.shape == (batch_size, num, 16, 7)
        expected = trail_descriptor(group["trail_points"].reshape(-1, 64, 3), group["trail_valid"].reshape(-1, 64),
                                    k=7, out_size=(16, 7), radius=1.0).reshape(rows.shape)
        assert torch.allclose(rows, expected) and torch.allclose(centre, rows.mean(dim=2))
        slots = trail_descriptor(group["neighbours"].reshape(-1, 16, 3), group["valid"].reshape(-1, 16), k=7,
                                 out_size=(16, 7)).reshape(rows.shape)
        fuller = group["trail_valid"].sum(-1) > group["valid"].sum(-1)  # balls holding more than 16 points
        assert fuller.any() and not torch.allclose(rows[fuller], slots[fuller])
        ret, _, _ = model(_copy(batch))
    assert torch.isfinite(ret["loss"])
    model_cfg.TRAIL.DESCRIPTOR.LEXSORT = False  # slot-aligned rows need the TraIL over the slots themselves
    with pytest.raises(ConfigError, match="POINTS pool needs NSAMPLE >= 2 and LEXSORT True"):
        build_network(model_cfg, 3, dataset)


def test_default_trail_is_computed_over_the_nearest_points_of_the_whole_view(tiny_batch):
    """DESCRIPTOR.POINTS cloud (the default): the TraIL's points are every point of the view within RADIUS, the
    NSAMPLE nearest first, read from batch_dict['points'] itself (not from the random neighbour pool)."""
    cfg, dataset, batch = tiny_batch
    model_cfg = copy.deepcopy(cfg.MODEL)
    model_cfg.TRAIL.DESCRIPTOR.update({"NSAMPLE": 48, "BALL_SCALE": "view"})  # RADIUS in the view's metres
    model = build_network(model_cfg, len(cfg.CLASS_NAMES), dataset)
    assert model.trail_cfg.desc_points == "cloud"
    model.eval()
    with torch.no_grad():
        batch_dict = model.run_backbone(_copy(batch))
        group = model.group(batch_dict)
    centers, xyz, valid = group["centers"], group["trail_points"], group["trail_valid"]
    assert xyz.shape == centers.shape[:2] + (48, 3)
    d = (xyz - centers[:, :, None]).norm(dim=-1)  # (B, N, 48)
    assert bool((d[valid] < 1.0).all()) and bool((d[~valid] >= 1.0 - 1e-6).all())
    assert bool((d[:, :, 1:] >= d[:, :, :-1] - 1e-6).all())  # nearest first
    frame = batch_dict["points"][batch_dict["points"][:, 0] == 0, 1:4]
    inside = ((frame[None] - centers[0, :, None]).norm(dim=-1) < 1.0).sum(-1)  # (N,) points of each ball
    assert torch.equal(valid[0].sum(-1), inside.clamp_max(48))


@pytest.mark.parametrize("embed", ["none", "mlp"])
def test_shortcut_measure_is_logged_and_does_not_change_training(tiny_batch, embed):
    """HEALTH.INTERVAL: every N steps the IPD accuracy with view 2's geometry / features permuted is logged; the
    extra passes leave the step itself as it was (same loss, same weights and BatchNorm statistics after the step,
    also those of a TraIL embedding)."""
    cfg, dataset, batch = tiny_batch
    states, logs = [], []
    for interval in (0, 1):
        model_cfg = copy.deepcopy(cfg.MODEL)
        model_cfg.TRAIL.HEALTH = EasyDict({"INTERVAL": interval, "WARMUP": 1})
        model_cfg.TRAIL.DESCRIPTOR.EMBED = embed
        torch.manual_seed(0)
        model = build_network(model_cfg, len(cfg.CLASS_NAMES), dataset)
        model.train()
        optimizer = torch.optim.SGD(model.parameters(), lr=1e-2)
        for _ in range(2):
            torch.manual_seed(1)
            ret, tb_dict, _ = model(_copy(batch))
            optimizer.zero_grad()
            ret["loss"].backward()
            optimizer.step()
        states.append({k: v.clone() for k, v in model.state_dict().items()})
        logs.append(tb_dict)
    assert "ipd_acc_geometry_permuted" not in logs[0]
    measured = logs[1]
    assert {"ipd_acc_geometry_permuted", "ipd_acc_features_permuted", "ipd_acc_chance"} <= set(measured)
    for key in ("ipd_acc_geometry_permuted", "ipd_acc_features_permuted"):
        assert 0.0 <= measured[key] <= 100.0
    assert measured["ipd_acc_chance"] == pytest.approx(100.0 / (2 * 128 - 1))
    assert measured["loss_ds"] == logs[0]["loss_ds"]
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_point_backbone_variant_runs(kitti_root):
    """PointRCNN's PointNet2MSG as the backbone: features at centres / neighbours by 3-NN interpolation."""
    cfg = load_cfg(ROOT_DIR / "cfgs" / "trail_models" / "pointrcnn_kitti.yaml")
    tiny = load_cfg(TINY)
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = tiny.DATA_CONFIG.POINT_CLOUD_RANGE
    cfg.DATA_CONFIG.DATA_PROCESSOR[1].NUM_POINTS = EasyDict({"train": 4096, "test": 4096})
    cfg.DATA_CONFIG.TRAIL_VIEWS = tiny.DATA_CONFIG.TRAIL_VIEWS
    cfg.MODEL.BACKBONE_3D.SA_CONFIG.NPOINTS = [1024, 256, 64, 16]
    cfg.MODEL.TRAIL = tiny.MODEL.TRAIL
    dataset, loader = make_dataset(cfg.DATA_CONFIG, kitti_root, cfg.CLASS_NAMES, training=True)
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    assert not model.uses_bev and model.backbone_2d is None
    ret, tb_dict, _ = model(_copy(next(iter(loader))))
    ret["loss"].backward()
    assert torch.isfinite(ret["loss"]) and tb_dict["trail_valid_neighbours"] > 1.0
    assert model.backbone_3d.SA_modules[0].mlps[0][0].weight.grad is not None


def _paper_views_batch(cfg: EasyDict, root) -> dict:
    """One scene's two views under the paper's per-view augmentation (flips, any yaw, scale 0.5-1.5, dropout)."""
    data_cfg = copy.deepcopy(cfg.DATA_CONFIG)
    data_cfg.TRAIL_VIEWS.VIEW_AUG = EasyDict({"FLIP_X": True, "FLIP_Y": True, "ROT_RANGE": [-3.14159265, 3.14159265],
                                              "SCALE_RANGE": [0.5, 1.5], "TRANSLATE_STD": [0.0, 0.0, 0.0],
                                              "DROPOUT": 0.1, "MAX_POINTS": None})
    np.random.seed(3)
    _, loader = make_dataset(data_cfg, root, cfg.CLASS_NAMES, training=True)
    return next(iter(loader))


def _raw_partner_match(rows: torch.Tensor) -> float:
    nearest = torch.cdist(rows[0].flatten(1).double(), rows[1].flatten(1).double()).argmin(dim=1)
    return float((nearest == torch.arange(rows.shape[1])).double().mean() * 100)


def test_scene_ball_over_shared_points_gives_both_views_the_same_trail(kitti_root):
    """BALL_SCALE scene (RADIUS · s_b in view b, distances / s_b) + POINT_SET shared (the points both views hold):
    under the paper's views the two views' TraIL of a proposal are the same matrix, so each finds its partner; in
    each view's own metres and points (ProposalContrast's ball query) most do not."""
    from pcdet_trail.trail import proposals

    cfg = load_cfg(TINY)
    batch = _paper_views_batch(cfg, kitti_root)
    dataset = make_dataset(cfg.DATA_CONFIG, kitti_root, cfg.CLASS_NAMES, training=True)[0]
    scales = proposals.view_scales(torch.as_tensor(batch["lidar_aug_matrix"]))
    assert scales.shape == (2,) and bool(((scales >= 0.5 - 1e-6) & (scales <= 1.5 + 1e-6)).all())
    matches = {}
    for ball_scale, point_set in (("view", "view"), ("scene", "shared")):
        model_cfg = copy.deepcopy(cfg.MODEL)
        model_cfg.TRAIL.DESCRIPTOR.update({"BALL_SCALE": ball_scale, "POINT_SET": point_set})
        model = build_network(model_cfg, len(cfg.CLASS_NAMES), dataset)
        with torch.no_grad():
            batch_dict = _copy(batch)
            group = model.group(batch_dict)
            rows, _ = model.trail_rows(group)
        matches[ball_scale] = _raw_partner_match(rows)
        if ball_scale == "scene":  # the ball is RADIUS in scene metres: every valid point within it, once un-scaled
            d = (group["trail_points"] - group["centers"][:, :, None] / scales[:, None, None, None]).norm(dim=-1)
            assert bool((d[group["trail_valid"]] < model.trail_cfg.radius + 1e-5).all())
            per_view = group["trail_valid"].sum(-1)  # (2, N): the same count in both views
            assert torch.equal(per_view[0], per_view[1])
    assert matches["scene"] >= 99.0 and matches["view"] < 50.0, matches


def test_points_in_both_views_and_view_scales():
    from pcdet_trail.trail import proposals

    index = torch.tensor([4, 7, 9, 7, 4, 2, 5, 5])  # scene 0: views 0 / 1; scene 1: views 2 / 3
    batch_idx = torch.tensor([0, 0, 0, 1, 1, 2, 2, 3])
    assert proposals.points_in_both_views(index, batch_idx, 4).tolist() == [True, True, False, True, True,
                                                                            False, True, True]
    with pytest.raises(ValueError, match="even batch"):
        proposals.points_in_both_views(index, batch_idx, 3)
    matrix = torch.eye(4).repeat(2, 1, 1)
    yaw = torch.tensor(2.1)
    matrix[1, :2, :2] = torch.tensor([[torch.cos(yaw), -torch.sin(yaw)], [torch.sin(yaw), torch.cos(yaw)]]) * 1.3
    matrix[1, 2, 2] = -1.3  # a flip
    assert torch.allclose(proposals.view_scales(matrix), torch.tensor([1.0, 1.3]))
    with pytest.raises(ValueError, match="expected lidar_aug_matrix of shape"):
        proposals.view_scales(torch.eye(4))


def test_ball_scale_and_point_set_errors(tiny_batch):
    cfg, dataset, _ = tiny_batch
    for key, value, message in (("EMBED", "linear", "EMBED: expected one of"),
                                ("BALL_SCALE", "metric", "BALL_SCALE: expected one of"),
                                ("POINT_SET", "both", "POINT_SET: expected one of")):
        model_cfg = copy.deepcopy(cfg.MODEL)
        model_cfg.TRAIL.DESCRIPTOR[key] = value
        with pytest.raises(ConfigError, match=message):
            build_network(model_cfg, 3, dataset)
    model_cfg = copy.deepcopy(cfg.MODEL)
    model_cfg.TRAIL.DESCRIPTOR.update({"BALL_SCALE": "scene", "POINTS": "slots"})  # the shipped scene ball needs cloud
    with pytest.raises(ConfigError, match="BALL_SCALE scene needs POINTS cloud"):
        build_network(model_cfg, 3, dataset)
