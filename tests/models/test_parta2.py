"""Part-A2 (PartA2Net; PartA2_free = OpenPCDet's PointRCNN detector with the Part-A2 heads): state_dicts equal to
OpenPCDet's own for its three cfgs, the cfgs shipped as byte copies, UNetV2 / PointIntraPartOffsetHead /
PartA2FCHead on hand-made cases, forward in train/eval mode on the tiny cfgs, the loss falls, CUDA = CPU,
scripts end to end on simulated KITTI frames, a short overfit, and (with OPENPCDET_ROOT) equality with
OpenPCDet's own model code in eval and train mode."""
import copy
import hashlib
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.models import backbones_3d, build_network, dense_heads, detectors, roi_heads
from pcdet_trail.models.backbones_3d.spconv_unet import UNetV2
from pcdet_trail.ops import spconv
from box_scenes import SMALL_PCR, VOXEL, fresh, synthetic_batch

REPO = Path(__file__).resolve().parents[2]
KEY_LIST = REPO / "tests" / "data" / "reference" / "openpcdet_state_dict_keys_parta2.txt"
FULL_CFGS = ["cfgs/kitti_models/PartA2.yaml", "cfgs/kitti_models/PartA2_free.yaml", "cfgs/waymo_models/PartA2.yaml"]
TINY_CFGS = {"cfgs/kitti_models/PartA2_tiny.yaml": "cfgs/kitti_models/PartA2.yaml",
             "cfgs/kitti_models/PartA2_free_tiny.yaml": "cfgs/kitti_models/PartA2_free.yaml"}
# sha256 of OpenPCDet 0.6.0 @8cacccec's tools/cfgs/ files, which ours copy byte for byte
OPENPCDET_SHA256 = {
    "kitti_models/PartA2.yaml": "f435dbd8542f400132a75c03a00575165b7d2c6a8fe0e0ad0177cc12cf86bfe6",
    "kitti_models/PartA2_free.yaml": "5aa80c34b941d3cb8bfeeb54d06ef20a253c28b25884903c61a38447897989c6",
    "waymo_models/PartA2.yaml": "3e20162c5ecb4f79b1d4ea92c72ed4a7af04884bcfb7f5c9e2fb162af8c9380e",
}


def reference(cfg_name):
    """(header fields, [(key, shape, dtype)], module_list line) of one cfg in the stored OpenPCDet dump."""
    rows, fields, modules, current = [], None, None, None
    for line in KEY_LIST.read_text().splitlines():
        if line.startswith("====="):
            current = line.split()[1]
            if current == cfg_name:
                words = line.split()
                fields = {"nkeys": int(words[words.index("nkeys") + 1]),
                          "nparams": int(words[words.index("nparams") + 1])}
        elif current != cfg_name or not line.strip() or line.startswith("#"):
            continue
        elif line.startswith("module_list:"):
            modules = line
        else:
            key, rest = line.split(" ", 1)
            shape, dtype = rest.rsplit(" ", 1)
            rows.append((key, shape, dtype))
    return fields, rows, modules


def dataset_stub(cfg, pcr=None):
    pcr = np.array(pcr or cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == "transform_points_to_voxels"][0].VOXEL_SIZE
    grid = np.round((pcr[3:6] - pcr[0:3]) / np.array(voxel)).astype(np.int64)
    num_features = len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    return SimpleNamespace(class_names=cfg.CLASS_NAMES, grid_size=grid, point_cloud_range=pcr, voxel_size=voxel,
                           depth_downsample_factor=None,
                           point_feature_encoder=SimpleNamespace(num_point_features=num_features))


def load(cfg_file):
    return cfg_from_yaml_file(str(REPO / cfg_file), EasyDict())


def rows_of(model):
    return [(k, str(tuple(v.shape)), str(v.dtype).replace("torch.", "")) for k, v in model.state_dict().items()]


# ------------------------------------------------------------------------------------ structure, cfgs
@pytest.mark.parametrize("cfg_file", FULL_CFGS)
def test_state_dict_keys_order_shapes_equal_openpcdet(cfg_file):
    cfg = load(cfg_file)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset_stub(cfg))
    fields, rows, modules = reference(cfg_file)
    assert rows_of(model) == rows and len(rows) == fields["nkeys"]
    assert sum(p.numel() for p in model.parameters()) == fields["nparams"]
    assert modules == f"module_list: {[type(m).__name__ for m in model.module_list]}"


def test_registries_and_module_chains():
    assert detectors.__all__["PartA2Net"].__module__ == "pcdet_trail.models.detectors.PartA2_net"
    assert backbones_3d.__all__["UNetV2"] is UNetV2
    assert dense_heads.__all__["PointIntraPartOffsetHead"].__module__.endswith("point_intra_part_head")
    assert roi_heads.__all__["PartA2FCHead"].__module__ == "pcdet_trail.models.roi_heads.partA2_head"
    cfg = load("cfgs/kitti_models/PartA2_free.yaml")
    assert cfg.MODEL.NAME == "PointRCNN" and cfg.MODEL.BACKBONE_3D.RETURN_ENCODED_TENSOR is False


@pytest.mark.parametrize("tiny, full", sorted(TINY_CFGS.items()))
def test_tiny_cfgs_build_with_the_same_key_names(tiny, full):
    cfg = load(tiny)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset_stub(cfg))
    full_keys = [k for k, _, _ in reference(full)[1]]
    assert [k for k in model.state_dict() if not k.startswith("backbone_2d")] == \
        [k for k in full_keys if not k.startswith("backbone_2d")]  # BEV backbone: fewer blocks (LAYER_NUMS [2, 2])
    assert set(model.state_dict()) <= set(full_keys)
    assert model.roi_head.roiaware_pool3d_layer.out_size == 6 and model.roi_head.conv_part[1][0].out_channels == 32


@pytest.mark.parametrize("rel", sorted(OPENPCDET_SHA256))
def test_cfgs_are_openpcdets_files_and_load_from_any_cwd(rel, tmp_path, monkeypatch):
    ours = REPO / "cfgs" / rel
    assert hashlib.sha256(ours.read_bytes()).hexdigest() == OPENPCDET_SHA256[rel]
    if os.environ.get("OPENPCDET_ROOT"):
        assert ours.read_bytes() == (Path(os.environ["OPENPCDET_ROOT"]) / "tools" / "cfgs" / rel).read_bytes()
    monkeypatch.chdir(tmp_path)
    cfg = cfg_from_yaml_file(str(ours), EasyDict())
    assert cfg.MODEL.ROI_HEAD.NAME == "PartA2FCHead" and "POINT_CLOUD_RANGE" in cfg.DATA_CONFIG


# ------------------------------------------------------------------------------------- hand-made cases
def test_channel_reduction_sums_runs_of_consecutive_channels():
    x = spconv.SparseConvTensor(torch.arange(12.0).view(2, 6), torch.zeros(2, 4, dtype=torch.int32), [1, 1, 1], 1)
    assert UNetV2.channel_reduction(x, 3).features.tolist() == [[1.0, 5.0, 9.0], [13.0, 17.0, 21.0]]
    with pytest.raises(ValueError, match="cannot be summed"):
        UNetV2.channel_reduction(x, 4)


def small_cfg(cfg_file="cfgs/kitti_models/PartA2_tiny.yaml"):
    cfg = load(cfg_file)
    head = cfg.MODEL.ROI_HEAD
    head.NMS_CONFIG.TRAIN.NMS_POST_MAXSIZE = 64
    head.NMS_CONFIG.TEST.NMS_POST_MAXSIZE = 32
    head.NMS_CONFIG.TRAIN.NMS_PRE_MAXSIZE = head.NMS_CONFIG.TEST.NMS_PRE_MAXSIZE = 1024
    head.TARGET_CONFIG.ROI_PER_IMAGE = 32
    head.ROI_AWARE_POOL.POOL_SIZE = 4
    return cfg


def small_model(cfg_file="cfgs/kitti_models/PartA2_tiny.yaml", seed=0):
    cfg = small_cfg(cfg_file)
    torch.manual_seed(seed)
    return build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset_stub(cfg, SMALL_PCR))


def test_unet_point_features_sit_at_the_input_voxel_centres():
    model = small_model()
    batch = synthetic_batch()
    data = model.vfe(fresh(batch))
    backbone = model.backbone_3d.eval()
    with torch.no_grad():
        out = backbone(data)
    coords = batch["voxel_coords"]
    assert out["point_features"].shape == (coords.shape[0], 16)
    centres = (coords[:, [3, 2, 1]] + 0.5) * torch.tensor(VOXEL) + torch.tensor(SMALL_PCR[0:3])
    torch.testing.assert_close(out["point_coords"], torch.cat([coords[:, 0:1], centres], 1))
    encoded = out["encoded_spconv_tensor"]
    assert encoded.spatial_shape == [2, 32, 32] and encoded.features.shape[1] == 128
    assert out["encoded_spconv_tensor_stride"] == 8

    free = small_model("cfgs/kitti_models/PartA2_free_tiny.yaml").backbone_3d.eval()
    assert free.conv_out is None and not any(k.startswith("conv_out") for k in free.state_dict())
    with torch.no_grad():
        out = free(model.vfe(fresh(batch)))
    assert "encoded_spconv_tensor" not in out and out["point_features"].shape == (coords.shape[0], 16)


def _point_head(cfg_file="cfgs/kitti_models/PartA2_tiny.yaml", num_class=1):
    cfg = load(cfg_file).MODEL.POINT_HEAD
    return dense_heads.__all__["PointIntraPartOffsetHead"](num_class=num_class, input_channels=16, model_cfg=cfg)


def test_part_targets_are_the_points_place_in_its_box():
    head = _point_head()
    box = [10.0, 0.0, -1.0, 4.0, 2.0, 1.6, 0.5, 1.0]
    c, s = np.cos(0.5), np.sin(0.5)
    local = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.4], [-1.9, -0.9, -0.7], [2.05, 0.0, 0.0], [8.0, 8.0, 0.0]])
    xyz = np.stack([10 + local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, -1 + local[:, 2]], 1)
    points = torch.from_numpy(np.pad(xyz, ((0, 0), (1, 0)))).float()
    targets = head.assign_targets({"point_coords": points, "gt_boxes": torch.tensor([[box]])})
    assert targets["point_cls_labels"].tolist() == [1, 1, 1, -1, 0]  # the 4th is in the 0.2 m ignore band
    expected = [[0.5, 0.5, 0.5], [0.75, 0.75, 0.75], [0.025, 0.05, 0.0625], [0, 0, 0], [0, 0, 0]]
    torch.testing.assert_close(targets["point_part_labels"], torch.tensor(expected), atol=1e-5, rtol=0)
    assert targets["point_box_labels"] is None and head.box_layers is None


def test_point_head_outputs_and_the_box_branch_of_the_free_variant():
    feats = torch.randn(50, 16)
    coords = torch.cat([torch.zeros(50, 1), torch.rand(50, 3) * 10], 1)
    head = _point_head().eval()
    out = head({"point_features": feats, "point_coords": coords, "batch_size": 1})
    assert out["point_cls_scores"].shape == (50,) and out["point_part_offset"].shape == (50, 3)
    assert ((out["point_part_offset"] > 0) & (out["point_part_offset"] < 1)).all() and "batch_box_preds" not in out
    free = _point_head("cfgs/kitti_models/PartA2_free_tiny.yaml", num_class=3).eval()
    out = free({"point_features": feats, "point_coords": coords, "batch_size": 1})
    assert out["batch_cls_preds"].shape == (50, 3) and out["batch_box_preds"].shape == (50, 7)
    assert torch.equal(out["batch_index"], coords[:, 0]) and out["cls_preds_normalized"] is False
    assert free.box_coder.code_size == 8 and free.box_layers[-1].out_features == 8


def _roi_head(cfg_file="cfgs/kitti_models/PartA2_tiny.yaml", pool_size=3):
    cfg = load(cfg_file).MODEL.ROI_HEAD
    cfg.ROI_AWARE_POOL.POOL_SIZE = pool_size
    torch.manual_seed(0)
    return roi_heads.__all__["PartA2FCHead"](input_channels=16, model_cfg=cfg, num_class=1)


def test_part_features_mask_low_scores_and_disable_part_uses_xyz():
    batch = {"point_coords": torch.tensor([[0, 1.0, 2.0, 3.0], [0, 4.0, 5.0, 6.0]]),
             "point_part_offset": torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]),
             "point_cls_scores": torch.tensor([0.2, 0.9])}
    features = _roi_head().part_features(batch)  # SEG_MASK_SCORE_THRESH 0.3
    torch.testing.assert_close(features, torch.tensor([[0.0, 0.0, 0.0, 0.2], [0.4, 0.5, 0.6, 0.9]]))
    free = _roi_head("cfgs/kitti_models/PartA2_free_tiny.yaml").part_features(batch)  # DISABLE_PART, thresh 0
    torch.testing.assert_close(free, torch.tensor([[1.0, 2.0, 3.0, 0.2], [4.0, 5.0, 6.0, 0.9]]))


def test_roi_pooling_sparse_grid_and_predictions_of_empty_rois():
    head = _roi_head().eval()
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(200, 3, generator=gen) * torch.tensor([4.0, 2.0, 1.5]) + torch.tensor([8.0, -1.0, -1.7])
    batch = {"batch_size": 1, "point_coords": torch.cat([torch.zeros(200, 1), pts], 1),
             "point_features": torch.rand(200, 16, generator=gen), "point_cls_scores": torch.rand(200, generator=gen),
             "point_part_offset": torch.rand(200, 3, generator=gen),
             "rois": torch.tensor([[[10.0, 0.0, -0.95, 4.0, 2.0, 1.5, 0.0], [30.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.0],
                                    [0.0] * 7]]), "roi_labels": torch.ones(1, 3, dtype=torch.long)}
    pooled_part, pooled_rpn = head.roiaware_pool(batch)
    assert pooled_part.shape == (3, 3, 3, 3, 4) and pooled_rpn.shape == (3, 3, 3, 3, 16)
    assert (pooled_part[0].abs().sum(-1) > 0).all() and pooled_part[1:].abs().sum() == 0
    part, rpn = head.sparse_features(pooled_part, pooled_rpn)
    assert part.indices.shape == (27, 4) and (part.indices[:, 0] == 0).all() and part.spatial_shape == [3, 3, 3]
    with torch.no_grad():
        out = head(batch)
    assert out["batch_cls_preds"].shape == (1, 3, 1) and out["batch_box_preds"].shape == (1, 3, 7)
    torch.testing.assert_close(out["batch_cls_preds"][0, 1], out["batch_cls_preds"][0, 2])  # both empty: same score
    assert not torch.allclose(out["batch_cls_preds"][0, 0], out["batch_cls_preds"][0, 1])


def test_nearly_empty_rois_fall_back_to_one_voxel_each_and_are_ignored_in_training():
    head = _roi_head()
    pooled_part, pooled_rpn = torch.zeros(4, 3, 3, 3, 4), torch.zeros(4, 3, 3, 3, 16)
    pooled_part[2, 1, 1, 1] = 1.0  # one non-empty voxel in all: fewer than 3
    targets = {"rcnn_cls_labels": torch.ones(4), "reg_valid_mask": torch.ones(4, dtype=torch.long)}
    part, _ = head.sparse_features(pooled_part, pooled_rpn, targets)
    assert part.indices.tolist() == [[0, 0, 0, 0], [1, 0, 0, 0], [2, 0, 0, 0], [3, 0, 0, 0]]
    assert targets["rcnn_cls_labels"].tolist() == [-1] * 4 and targets["reg_valid_mask"].tolist() == [-1] * 4


# ------------------------------------------------------------------------------------- tiny models
@pytest.mark.parametrize("cfg_file", sorted(TINY_CFGS))
def test_forward_train_and_eval_keys_and_shapes(cfg_file):
    model = small_model(cfg_file)
    free = model.dense_head is None
    batch = synthetic_batch()
    model.train()
    data = fresh(batch)
    ret, tb, disp = model(data)
    assert set(ret) == {"loss"} and torch.isfinite(ret["loss"]) and disp == {}
    expected = {"point_loss_cls", "point_loss_part", "rcnn_loss_cls", "rcnn_loss_reg", "rcnn_loss"}
    expected |= {"point_loss_box"} if free else {"rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir", "rpn_loss"}
    assert expected <= set(tb)
    assert data["rois"].shape == (2, 32, 7) and data["roi_labels"].shape == (2, 32)
    assert model.roi_head.forward_ret_dict["rcnn_cls"].shape == (64, 1)
    assert model.roi_head.forward_ret_dict["rcnn_reg"].shape == (64, 7)
    ret["loss"].backward()
    names = ["point_head.cls_layers.0.weight", "point_head.part_reg_layers.0.weight", "roi_head.conv_part.0.0.weight",
             "roi_head.conv_rpn.0.0.weight", "roi_head.shared_fc_layer.0.weight", "backbone_3d.conv_up_t1.conv1.weight",
             "backbone_3d.inv_conv4.0.weight", "backbone_3d.conv_input.0.weight"]
    names += ["point_head.box_layers.0.weight"] if free else ["dense_head.conv_cls.weight"]
    params = dict(model.named_parameters())
    for name in names:
        assert params[name].grad is not None and params[name].grad.abs().sum() > 0, name

    model.eval()
    data = fresh(batch)
    with torch.no_grad():
        pred_dicts, recall = model(data)
    num_voxels = batch["voxel_coords"].shape[0]
    assert data["point_features"].shape == (num_voxels, 16) and data["point_coords"].shape == (num_voxels, 4)
    assert data["point_part_offset"].shape == (num_voxels, 3) and data["point_cls_scores"].shape == (num_voxels,)
    assert data["rois"].shape == (2, 32, 7) and data["batch_box_preds"].shape == (2, 32, 7)
    assert data["batch_cls_preds"].shape == (2, 32, 1) and data["cls_preds_normalized"] is False
    assert recall["gt"] == 3 and {"roi_0.3", "rcnn_0.7"} <= set(recall)
    for d in pred_dicts:
        assert set(d) == {"pred_boxes", "pred_scores", "pred_labels"} and d["pred_boxes"].shape[1] == 7
        assert (d["pred_scores"] >= 0.1).all() and set(d["pred_labels"].tolist()) <= {1, 2, 3}


@pytest.mark.parametrize("cfg_file", sorted(TINY_CFGS))
def test_loss_falls_in_a_few_steps(cfg_file):
    model = small_model(cfg_file, seed=1)
    batch = synthetic_batch(seed=1)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(6):
        optimizer.zero_grad()
        ret, _, _ = model(fresh(batch))
        ret["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
        optimizer.step()
        losses.append(ret["loss"].item())
    assert np.isfinite(losses).all()
    assert np.mean(losses[-2:]) < 0.7 * np.mean(losses[:2]), losses


@pytest.mark.cuda
@pytest.mark.parametrize("cfg_file", sorted(TINY_CFGS))
def test_cuda_forward_equals_cpu(cfg_file):
    model = small_model(cfg_file).eval()
    batch = synthetic_batch()
    with torch.no_grad():
        cpu = model(fresh(batch))[0]
        model.cuda()
        gpu = model({k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in fresh(batch).items()})[0]
    for c, g in zip(cpu, gpu):
        assert c["pred_boxes"].shape == g["pred_boxes"].shape
        for key in ("pred_boxes", "pred_scores", "pred_labels"):
            torch.testing.assert_close(g[key].cpu(), c[key], rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------------------- oracle
@pytest.mark.skipif(not os.environ.get("OPENPCDET_ROOT"), reason="needs an OpenPCDet checkout in OPENPCDET_ROOT")
@pytest.mark.parametrize("cfg_file", sorted(TINY_CFGS))
def test_eval_and_train_equal_openpcdet_model_code(cfg_file):
    pytest.importorskip("spconv.pytorch", reason="OpenPCDet's U-Net needs spconv")
    sys.path.insert(0, str(REPO / "benchmarks"))
    import compare_openpcdet_parta2 as compare

    cfg = load(cfg_file)
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = SMALL_PCR
    saved = compare.snapshot()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = compare.compare_all(Path(os.environ["OPENPCDET_ROOT"]), frames=2, num_points=4000, seed=0,
                                   cfg=copy.deepcopy(cfg))
    finally:
        compare.uninstall_openpcdet(saved)
        torch.set_num_threads(threads)
    failed = [r for r in rows if not r[2]]
    assert rows and not failed, failed[:5]
    names = " ".join(r[0] for r in rows)
    assert "pred_dicts[0].pred_boxes" in names and "rcnn_loss_corner" in names and "param grads" in names


# ------------------------------------------------------------------------------------ scripts, e2e
def simulate(data, frames):
    env = dict(os.environ, OMP_NUM_THREADS="2")
    sim = subprocess.run([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", str(data), "--format",
                          "kitti", "--frames", str(frames), "--seed", "0", "--create_infos"], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=600)
    assert sim.returncode == 0, sim.stderr[-2000:]
    return env


E2E_CFG = """_BASE_CONFIG_: {repo}/cfgs/kitti_models/PartA2_tiny.yaml
DATA_CONFIG:
    DATA_PATH: {data}
    INFO_PATH: {{'train': [kitti_infos_train.pkl, kitti_infos_val.pkl], 'test': [kitti_infos_train.pkl, kitti_infos_val.pkl]}}
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['gt_sampling', 'random_world_flip', 'random_world_rotation', 'random_world_scaling']
MODEL:
    ROI_HEAD:
        NMS_CONFIG:
            TRAIN: {{NMS_TYPE: nms_gpu, MULTI_CLASSES_NMS: False, NMS_PRE_MAXSIZE: 1024, NMS_POST_MAXSIZE: 64, NMS_THRESH: 0.8}}
            TEST: {{NMS_TYPE: nms_gpu, MULTI_CLASSES_NMS: False, NMS_PRE_MAXSIZE: 512, NMS_POST_MAXSIZE: 32, NMS_THRESH: 0.7}}
        TARGET_CONFIG:
            ROI_PER_IMAGE: 32
"""


@pytest.mark.slow
def test_train_and_test_scripts_end_to_end(tmp_path):
    """scripts/train.py then scripts/test.py on 2 simulated KITTI frames: checkpoint, eval results, AP table."""
    from pcdet_trail.utils.checkpoint import load_checkpoint

    data = tmp_path / "kitti"
    env = simulate(data, 2)
    cfg_file = tmp_path / "cfgs" / "kitti_models" / "parta2_e2e.yaml"
    cfg_file.parent.mkdir(parents=True)
    cfg_file.write_text(E2E_CFG.format(repo=REPO, data=data))
    out = tmp_path / "out"
    common = ["--cfg_file", str(cfg_file), "--batch_size", "2", "--workers", "0", "--output_dir", str(out)]
    train = subprocess.run([sys.executable, str(REPO / "scripts" / "train.py"), *common, "--epochs", "1"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert train.returncode == 0, train.stderr[-3000:]
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    state = load_checkpoint(ckpt)["model_state"]
    assert "roi_head.conv_part.0.0.weight" in state and "backbone_3d.conv_up_m1.0.weight" in state
    test = subprocess.run([sys.executable, str(REPO / "scripts" / "test.py"), *common, "--ckpt", str(ckpt)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert test.returncode == 0, test.stderr[-3000:]
    result_dir = out / "eval" / "epoch_1" / "val" / "default"
    assert (result_dir / "result.pkl").is_file()
    log = next(result_dir.glob("log_eval_*.txt")).read_text()
    assert "Car AP" in log and "recall_roi_0.3" in log


OVERFIT_STEPS = 50  # epochs of one batch (2 frames); 30 was marginal: on an AVX-512 VM the loss did not halve


@pytest.mark.slow
def test_short_overfit_raises_ap_and_recall(tmp_path):
    """benchmarks/overfit_parta2.py in brief: 2 simulated frames, a few Adam steps; the Car 3D AP (BN statistics
    re-estimated on the frames, frames listed 10 times) and the 0.5 recall rise from their untrained values.
    The full check (4 frames, 60 epochs, AP >= 90) is the benchmark's."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    import overfit_parta2 as overfit
    from overfit_point_detectors import evaluate

    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.utils import common_utils

    spec = overfit.DETECTORS["parta2"]
    data = tmp_path / "kitti"
    simulate(data, 2)
    cfg = overfit.overfit_cfg(spec, data)
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = [0.0, -25.6, -3.0, 51.2, 25.6, 1.0]  # the simulated cars lie within
    common_utils.set_random_seed(0)
    logger = common_utils.create_logger(log_level=30)
    _, train_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False, workers=0,
                                          seed=0, logger=logger, training=True)
    test_set, test_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False,
                                                workers=0, logger=logger, training=False)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_loader.dataset)

    def score():
        result = evaluate(model, train_loader, test_set, test_loader, cfg.CLASS_NAMES, spec["metric"], 10)["bn_recal"]
        return result["repeated"], result["recall"]["rcnn_0.5"]

    ap_before, recall_before = score()
    history = overfit.train(model, train_loader, epochs=OVERFIT_STEPS, lr=5e-3, terms=spec["terms"])
    ap_after, recall_after = score()
    print(f"Car AP x10 {ap_before:.2f} -> {ap_after:.2f}, rcnn recall 0.5 {recall_before} -> {recall_after}")
    assert np.mean(history["loss"][-3:]) < 0.5 * np.mean(history["loss"][:3])
    assert ap_after > ap_before + 5 and recall_after > recall_before, (ap_before, ap_after, recall_before,
                                                                       recall_after)

