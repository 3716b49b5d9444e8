"""Plugin mode (`pcdet_trail.openpcdet`): TrailPretrain pre-trains inside OpenPCDet's own code.

Always: the CLI's one-line errors and the bash wrappers' syntax. With OPENPCDET_ROOT (its python files on our
ops, real spconv; see tests/openpcdet_stub.py): `register()` puts TrailPretrain and the paired-view KittiDataset
into OpenPCDet's registries; OpenPCDet's `build_network` then builds OpenPCDet's own VFE / spconv backbone / BEV
modules under TrailPretrain; its KittiDataset (real augmentor, encoder, spconv voxel generator) yields the paired
views of a simulated KITTI folder; three iterations run through its `train_one_epoch` with its
`model_fn_decorator`, `build_optimizer` / `build_scheduler`; its `checkpoint_state` / `save_checkpoint` write the
checkpoint and its SECONDNet's `load_params_from_file` takes every backbone key (values checked), as
`tools/train.py --pretrained_model` would. `python -m pcdet_trail.openpcdet <tools>/train.py` is run too, on a
tools/ script that reports what it sees.
"""
from __future__ import annotations

import logging
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
from openpcdet_stub import HAVE_OPENPCDET, SKIP_REASON, openpcdet_installed  # noqa: E402

needs_openpcdet = pytest.mark.skipif(not HAVE_OPENPCDET, reason=SKIP_REASON)
BACKBONE = ("vfe.", "backbone_3d.", "map_to_bev_module.", "backbone_2d.")


def test_cli_errors_are_one_line(capsys):
    from pcdet_trail.openpcdet.__main__ import main

    with pytest.raises(SystemExit) as bad:
        main(["/no/such/train.py"])
    assert bad.value.code == 2 and "no such .py file" in capsys.readouterr().err.strip().splitlines()[-1]
    with pytest.raises(SystemExit) as usage:
        main([])
    assert usage.value.code == 2 and "tools/train.py" in capsys.readouterr().out


def test_register_wraps_given_registries_once():
    """register() on registry modules passed in (any Detector3DTemplate-like base; here the project's own)."""
    from pcdet_trail.models.detectors.detector3d_template import Detector3DTemplate
    from pcdet_trail.models.detectors.trail_pretrain import TrailPretrain
    from pcdet_trail.openpcdet import register, trail_pretrain_class

    class Base(torch.utils.data.Dataset):
        @staticmethod
        def collate_batch(batch_list, _unused=False):
            return {"batch_size": len(batch_list), "keys": sorted(batch_list[0])}

    dets = types.SimpleNamespace(__name__="fake.detectors", __all__={"Detector3DTemplate": Detector3DTemplate})
    data = types.SimpleNamespace(__name__="fake.datasets", __all__={"DatasetTemplate": Base, "KittiDataset": Base})
    first = register(dets, data)
    again = register(dets, data)
    assert first["TrailPretrain"] is again["TrailPretrain"] is dets.__all__["TrailPretrain"]
    assert issubclass(dets.__all__["TrailPretrain"], TrailPretrain)
    assert dets.__all__["TrailPretrain"].build_networks is Detector3DTemplate.build_networks
    wrapped = data.__all__["KittiDataset"]
    assert wrapped is data.__all__["TrailKittiDataset"] and wrapped.trail_base is Base
    assert data.__all__["DatasetTemplate"] is Base  # the base template is not wrapped
    views = {"trail_views": [{"trail_point_index": np.arange(3), "a": 0}, {"trail_point_index": np.arange(2), "a": 1}],
             "image_shape": (1, 2)}
    batch = wrapped.collate_batch([views])
    assert batch["batch_size"] == 2 and batch["keys"] == ["a", "image_shape"]
    assert batch["trail_point_index"].tolist() == [0, 1, 2, 0, 1]
    with pytest.raises(TypeError, match="not OpenPCDet's Detector3DTemplate"):
        trail_pretrain_class(torch.nn.Module)


@pytest.mark.parametrize("name", ["openpcdet_plugin_train.sh", "openpcdet_plugin_dist_train.sh"])
def test_bash_wrappers(name, tmp_path):
    script = REPO / "scripts" / name
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    env = dict(os.environ, OPENPCDET_ROOT=str(tmp_path / "missing"))
    out = subprocess.run(["bash", str(script), "2", "--cfg_file", "x.yaml"], capture_output=True, text=True,
                         env=env, timeout=60)
    assert out.returncode != 0 and "tools/train.py" in out.stderr


@pytest.fixture(scope="module")
def sim_kitti(tmp_path_factory) -> Path:
    data = tmp_path_factory.mktemp("plugin") / "kitti"
    subprocess.run([sys.executable, "-m", "pcdet_trail.datasets.synthetic", "--out", str(data), "--format", "kitti",
                    "--frames", "4", "--seed", "0", "--create_infos"], cwd=REPO, check=True, capture_output=True,
                   env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300)
    return data


def _pretrain_cfg(data: Path) -> EasyDict:
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "trail_models" / "second_tiny_kitti.yaml", EasyDict())
    cfg.DATA_CONFIG.DATA_PATH = str(data)
    cfg.DATA_CONFIG.TRAIL_VIEWS.NUM_PROPOSALS = 32
    cfg.OPTIMIZATION.NUM_EPOCHS = 1
    return cfg


class _Records(logging.Handler):
    def __init__(self):
        super().__init__()
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


@needs_openpcdet
def test_pretrain_through_openpcdet_train_one_epoch(sim_kitti, tmp_path):
    pytest.importorskip("spconv.pytorch", reason="OpenPCDet's sparse backbone needs spconv")
    import tqdm

    from pcdet_trail.openpcdet import register

    cfg = _pretrain_cfg(sim_kitti)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # spconv's CPU rulebook is racy with several threads
    try:
        with openpcdet_installed() as pc:
            added = register(pc.detectors, pc.datasets)
            assert pc.detectors.__all__["TrailPretrain"] is added["TrailPretrain"]
            dataset_cls = pc.datasets.__all__[cfg.DATA_CONFIG.DATASET]
            assert issubclass(dataset_cls, pc.datasets.__all__["DatasetTemplate"]) and dataset_cls.trail_base
            logger = logging.getLogger("tests.interop.plugin")
            dataset = dataset_cls(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, training=True,
                                  root_path=sim_kitti, logger=logger)
            model = pc.models.build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
            chain = {name: type(getattr(model, name)).__module__ for name in
                     ("vfe", "backbone_3d", "map_to_bev_module", "backbone_2d")}
            assert all(m.startswith("pcdet.models.") for m in chain.values()), chain  # OpenPCDet's modules
            assert "spconv.pytorch" in type(model.backbone_3d.conv_input[0]).__module__

            np.random.seed(0), torch.manual_seed(0)
            loader = torch.utils.data.DataLoader(dataset, batch_size=1, shuffle=True, num_workers=0,
                                                 collate_fn=dataset.collate_batch)
            batch = next(iter(loader))
            assert batch["batch_size"] == 2 and list(batch["trail_view"]) == [0, 1]
            assert batch["trail_centers"].shape == (2, 32, 3) and len(batch["trail_point_index"]) == len(
                batch["points"])
            optimizer = pc.optimization.build_optimizer(model, cfg.OPTIMIZATION)
            iters = 3
            # a 20-step OneCycle schedule (its phases need >= 1 step each), of which the first 3 run
            scheduler, _ = pc.optimization.build_scheduler(optimizer, total_iters_each_epoch=20, total_epochs=1,
                                                          last_epoch=-1, optim_cfg=cfg.OPTIMIZATION)
            before = {k: v.clone() for k, v in model.state_dict().items()}
            model_func = pc.models.model_fn_decorator()
            losses = []

            def recording_model_func(m, batch_dict):
                out = model_func(m, batch_dict)
                losses.append(float(out.loss))
                return out

            with tqdm.tqdm(total=1, disable=True) as tbar:
                it = pc.train_utils.train_one_epoch(
                    model, optimizer, loader, recording_model_func, scheduler, accumulated_iter=0,
                    optim_cfg=cfg.OPTIMIZATION, rank=0, tbar=tbar, total_it_each_epoch=iters,
                    dataloader_iter=iter(loader), leave_pbar=False, logger=logger, cur_epoch=0, total_epochs=1,
                    ckpt_save_dir=tmp_path, ckpt_save_time_interval=10 ** 6)
            assert it == iters and len(losses) == iters and all(np.isfinite(losses)), losses
            assert int(model.global_step) == iters
            moved = [k for k in before if k.startswith("backbone_3d.") and not torch.equal(before[k],
                                                                                      model.state_dict()[k])]
            assert moved, "OpenPCDet's backbone did not train"

            ckpt = tmp_path / "trail_pretrain"
            pc.train_utils.save_checkpoint(pc.train_utils.checkpoint_state(model, optimizer, 0, it), filename=ckpt)
            pre_state = model.state_dict()

            second_cfg = cfg_from_yaml_file(REPO / "cfgs" / "kitti_models" / "second_tiny.yaml", EasyDict())
            second = pc.models.build_network(model_cfg=second_cfg.MODEL, num_class=3, dataset=_dataset_stub(
                second_cfg))
            records = _Records()
            logger.addHandler(records)
            logger.setLevel(logging.INFO)
            try:
                _openpcdet_load(second.load_params_from_file, filename=str(ckpt) + ".pth", logger=logger,
                                to_cpu=True)
            finally:
                logger.removeHandler(records)
            backbone_keys = [k for k in second.state_dict() if k.startswith(BACKBONE)]
            done = [line for line in records.lines if line.startswith("==> Done")]
            # every backbone key + global_step; only the dense head is left to fine-tuning
            assert done == [f"==> Done (loaded {len(backbone_keys) + 1}/{len(second.state_dict())})"], done
            assert all(line.split()[3].startswith("dense_head.") for line in records.lines
                       if line.startswith("Not updated weight")), records.lines
            for key in backbone_keys:
                assert torch.equal(second.state_dict()[key], pre_state[key]), key
    finally:
        torch.set_num_threads(threads)


def _dataset_stub(cfg: EasyDict) -> types.SimpleNamespace:
    """What OpenPCDet's `Detector3DTemplate.build_networks` reads from a dataset."""
    proc = [p for p in cfg.DATA_CONFIG.DATA_PROCESSOR if p.NAME == "transform_points_to_voxels"]
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel = np.asarray(proc[0].VOXEL_SIZE, dtype=np.float32) if proc else None
    grid = np.round((pcr[3:6] - pcr[0:3]) / voxel).astype(np.int64) if proc else None
    return types.SimpleNamespace(
        class_names=cfg.CLASS_NAMES, grid_size=grid, voxel_size=None if voxel is None else voxel.tolist(),
        point_cloud_range=pcr, depth_downsample_factor=None, point_feature_encoder=types.SimpleNamespace(
            num_point_features=len(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)))


def _openpcdet_load(load, **kwargs):
    """OpenPCDet's loader calls `torch.load(filename)`; torch >= 2.6 makes that a weights_only load, which
    refuses the numpy scalars of its own optimizer state: allow exactly those, as a user of that torch must."""
    from pcdet_trail.utils.pickle_io import numpy_scalar_globals

    with torch.serialization.safe_globals(numpy_scalar_globals()):
        return load(**kwargs)


TOOLS_SCRIPT = '''import sys
from pcdet.config import cfg, cfg_from_yaml_file
from pcdet.datasets import __all__ as datasets
from pcdet.models.detectors import __all__ as detectors
from test import repeat_eval_ckpt
cfg_from_yaml_file(sys.argv[2], cfg)
print("argv", sys.argv[1:])
print("model", cfg.MODEL.NAME, detectors[cfg.MODEL.NAME].__module__)
print("dataset", cfg.DATA_CONFIG.DATASET, datasets[cfg.DATA_CONFIG.DATASET].__module__)
print("eval", repeat_eval_ckpt(detectors[cfg.MODEL.NAME], None, None, None, None, None))
'''


@needs_openpcdet
def test_module_cli_runs_a_tools_script(tmp_path, monkeypatch, capsys):
    """`python -m pcdet_trail.openpcdet <tools>/train.py --cfg_file cfgs/trail_models/...`: argv, registries,
    cfg resolution (project cfgs and their `_BASE_CONFIG_`) and the skipped after-training evaluation."""
    pytest.importorskip("spconv.pytorch", reason="OpenPCDet's sparse backbone needs spconv")
    from pcdet_trail.openpcdet.__main__ import main

    tools = tmp_path / "tools"
    tools.mkdir()
    (tools / "train.py").write_text(TOOLS_SCRIPT)
    (tools / "test.py").write_text("def repeat_eval_ckpt(model, *args):\n    return 'evaluated'\n")
    monkeypatch.chdir(tmp_path)
    with openpcdet_installed() as pc:
        monkeypatch.setattr(sys, "argv", list(sys.argv))
        main([str(tools / "train.py"), "--cfg_file", "cfgs/trail_models/second_tiny_kitti.yaml", "--epochs", "1"])
        assert pc.detectors.__all__["TrailPretrain"].openpcdet_template is pc.detectors.__all__["Detector3DTemplate"]
    out = capsys.readouterr().out.splitlines()
    assert "argv ['--cfg_file', 'cfgs/trail_models/second_tiny_kitti.yaml', '--epochs', '1']" in out
    assert "model TrailPretrain pcdet_trail.openpcdet.detector" in out
    assert "dataset KittiDataset pcdet_trail.openpcdet.dataset" in out
    assert "eval None" in out  # TrailPretrain has_predictions = False: skipped
