"""The training loop in-process on the tiny plugin: checkpoints, rotation, resume, NaN handling, scalars."""
import logging
import os
import sys

import pytest
import torch
from easydict import EasyDict

sys.path.insert(0, os.path.dirname(__file__))
import engine_tiny_plugin  # noqa: E402  (registers TinyPointDetector / TinySceneDataset)

from pcdet_trail.config import cfg_from_yaml_file  # noqa: E402
from pcdet_trail.datasets import build_dataloader  # noqa: E402
from pcdet_trail.engine.optimization import build_optimizer, build_scheduler  # noqa: E402
from pcdet_trail.engine.tb_logger import create_summary_writer, read_scalars  # noqa: E402
from pcdet_trail.engine.train_utils import (AmpContext, NonFiniteLossError, TrainSettings, TrainStats,  # noqa: E402
                                            resume_from_latest, rotate_checkpoints, train_model)
from pcdet_trail.models import build_network, model_fn_decorator  # noqa: E402
from pcdet_trail.utils.checkpoint import load_checkpoint  # noqa: E402

LOGGER = logging.getLogger("pcdet_trail")


@pytest.fixture
def pcdet_log(caplog):
    """caplog on the project logger itself (create_logger turns propagation off)."""
    level = LOGGER.level
    LOGGER.addHandler(caplog.handler)
    LOGGER.setLevel(logging.INFO)
    yield caplog
    LOGGER.removeHandler(caplog.handler)
    LOGGER.setLevel(level)


def setup(tmp_path, epochs=2, overrides=None, num_frames=4, batch_size=2, optimizer="adam_onecycle"):
    torch.manual_seed(0)
    cfg_file = engine_tiny_plugin.write_tiny_cfg(tmp_path, epochs=epochs, num_frames=num_frames,
                                                 batch_size=batch_size, optimizer=optimizer,
                                                 overrides=overrides or {})
    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    dataset, loader, sampler = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=batch_size, dist=False,
                                                workers=0, training=True)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    return cfg, loader, model, optimizer


def run(cfg, loader, model, optimizer, ckpt_dir, start_epoch=0, start_iter=0, **kwargs):
    scheduler, warmup = build_scheduler(optimizer, len(loader), cfg.OPTIMIZATION.NUM_EPOCHS, start_epoch,
                                        cfg.OPTIMIZATION)
    kwargs.setdefault("lr_warmup_scheduler", warmup)
    kwargs.setdefault("tb_log", None)
    return train_model(model, optimizer, loader, model_fn_decorator(), scheduler, cfg.OPTIMIZATION,
                       start_epoch=start_epoch, total_epochs=cfg.OPTIMIZATION.NUM_EPOCHS, start_iter=start_iter,
                       rank=0, ckpt_save_dir=ckpt_dir, logger=LOGGER, **kwargs)


def test_epochs_checkpoints_and_scalars(tmp_path):
    cfg, loader, model, optimizer = setup(tmp_path, epochs=2)
    tb = create_summary_writer(tmp_path / "tensorboard")
    stats = TrainStats()
    final_it = run(cfg, loader, model, optimizer, tmp_path / "ckpt", tb_log=tb, stats=stats)
    tb.close()
    assert final_it == 4 and int(model.global_step) == 4
    ckpt = load_checkpoint(tmp_path / "ckpt" / "checkpoint_epoch_2.pth")  # weights_only=True inside
    assert list(ckpt) == ["epoch", "it", "model_state", "optimizer_state", "version"]
    assert (ckpt["epoch"], ckpt["it"]) == (2, 4)
    assert [len(g["params"]) for g in ckpt["optimizer_state"]["param_groups"]] == [7, 2]
    scalars = read_scalars(tmp_path / "tensorboard")
    assert [s for s, _ in scalars["train/loss"]] == [1, 2, 3, 4]
    assert {"train/loss_cls", "train/loss_box", "meta_data/learning_rate"} <= set(scalars)
    assert stats.batch_time.count == 4 and 0.0 <= stats.data_share <= 1.0


def test_rotation_keeps_the_newest(tmp_path):
    cfg, loader, model, optimizer = setup(tmp_path, epochs=3)
    run(cfg, loader, model, optimizer, tmp_path / "ckpt", max_ckpt_save_num=2)
    assert sorted(p.name for p in (tmp_path / "ckpt").glob("*.pth")) == [
        "checkpoint_epoch_2.pth", "checkpoint_epoch_3.pth"]
    removed = rotate_checkpoints(tmp_path / "ckpt", 1)
    assert [p.name for p in removed] == ["checkpoint_epoch_2.pth"]
    assert [p.name for p in (tmp_path / "ckpt").glob("*.pth")] == ["checkpoint_epoch_3.pth"]


def test_resume_skips_a_corrupt_newest_checkpoint_and_finishes_with_the_same_count(tmp_path, pcdet_log):
    cfg, loader, model, optimizer = setup(tmp_path, epochs=2, overrides={"OPTIMIZATION.NUM_EPOCHS": 3})
    run(cfg, loader, model, optimizer, tmp_path / "ckpt")
    corrupt = tmp_path / "ckpt" / "checkpoint_epoch_3.pth"
    corrupt.write_bytes(b"\x80\x02not a checkpoint")
    cfg2, loader2, model2, optimizer2 = setup(tmp_path, epochs=3)
    it, epoch, path = resume_from_latest(model2, optimizer2, tmp_path / "ckpt", logger=LOGGER)
    assert (it, epoch, path.name) == (4, 2, "checkpoint_epoch_2.pth")
    assert "skipping" in pcdet_log.text and "checkpoint_epoch_3.pth" in pcdet_log.text
    saved = load_checkpoint(path)["model_state"]
    for key, val in model2.state_dict().items():
        torch.testing.assert_close(val, saved[key])
    assert run(cfg2, loader2, model2, optimizer2, tmp_path / "ckpt", start_epoch=epoch, start_iter=it) == 6


def test_resume_names_the_reason_and_never_hides_a_bug(tmp_path, pcdet_log):
    """Only checkpoint problems (CheckpointError) are skipped, each with its file and reason; a bug inside the
    loader (any other exception) stops auto-resume with its traceback."""
    _, _, model, optimizer = setup(tmp_path)
    ckpt_dir = tmp_path / "ckpt"
    ckpt_dir.mkdir()
    torch.save({"model_state": {"bogus": torch.zeros(1)}}, ckpt_dir / "checkpoint_epoch_1.pth")
    assert resume_from_latest(model, optimizer, ckpt_dir, logger=LOGGER) == (0, 0, None)
    assert "auto-resume: skipping" in pcdet_log.text and "checkpoint_epoch_1.pth" in pcdet_log.text
    assert "does not match the model built from the cfg" in pcdet_log.text

    class BuggyLoader(torch.nn.Module):
        def load_params_with_optimizer(self, *args, **kwargs):
            raise RuntimeError("shape bug inside the loader")

    with pytest.raises(RuntimeError, match="shape bug"):
        resume_from_latest(BuggyLoader(), optimizer, ckpt_dir, logger=LOGGER)


def test_resume_from_an_empty_folder_starts_fresh(tmp_path):
    _, _, model, optimizer = setup(tmp_path)
    assert resume_from_latest(model, optimizer, tmp_path / "none", logger=LOGGER) == (0, 0, None)


def test_nan_loss_stops_with_the_iteration(tmp_path):
    cfg, loader, model, optimizer = setup(tmp_path, epochs=2, overrides={"MODEL.NAN_AT_STEP": 2})
    with pytest.raises(NonFiniteLossError, match=r"at iteration 2 \(epoch 1, batch 0\).*SKIP_NONFINITE_LOSS"):
        run(cfg, loader, model, optimizer, tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "checkpoint_epoch_1.pth").is_file()
    assert not (tmp_path / "ckpt" / "checkpoint_epoch_2.pth").exists()


def test_nan_loss_batch_skipped_when_configured(tmp_path, pcdet_log):
    overrides = {"MODEL.NAN_AT_STEP": 1, "OPTIMIZATION.SKIP_NONFINITE_LOSS": True}
    cfg, loader, model, optimizer = setup(tmp_path, epochs=2, overrides=overrides)
    stats = TrainStats()
    assert run(cfg, loader, model, optimizer, tmp_path / "ckpt", stats=stats) == 4
    assert stats.skipped == [1]
    assert "iteration 1" in pcdet_log.text and "batch skipped" in pcdet_log.text
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_latest_model_is_saved_within_an_epoch_and_resumes_mid_epoch(tmp_path):
    cfg, loader, model, optimizer = setup(tmp_path, epochs=1, num_frames=6)
    run(cfg, loader, model, optimizer, tmp_path / "ckpt", ckpt_save_time_interval=1e-9)
    latest = load_checkpoint(tmp_path / "ckpt" / "latest_model.pth")
    assert latest["epoch"] == 0 and latest["it"] >= 1
    cfg2, loader2, model2, optimizer2 = setup(tmp_path, epochs=1, num_frames=6)
    start = {"epoch": 0, "it": 1}
    assert run(cfg2, loader2, model2, optimizer2, tmp_path / "ckpt2", start_epoch=start["epoch"],
               start_iter=start["it"]) == 3  # 2 iterations left of the 3 in the epoch


def test_warmup_scheduler_drives_the_first_epochs(tmp_path):
    overrides = {"OPTIMIZATION.LR_WARMUP": True, "OPTIMIZATION.WARMUP_EPOCH": 1}
    cfg, loader, model, optimizer = setup(tmp_path, epochs=2, overrides=overrides, optimizer="adam")

    class Recorder:
        def __init__(self, name, log):
            self.name, self.log = name, log

        def step(self, it):
            self.log.append((self.name, it))

    log = []
    train_model(model, optimizer, loader, model_fn_decorator(), Recorder("main", log), cfg.OPTIMIZATION, 0, 2, 0,
                rank=0, tb_log=None, ckpt_save_dir=tmp_path / "ckpt", lr_warmup_scheduler=Recorder("warmup", log),
                logger=LOGGER)
    assert log == [("warmup", 0), ("warmup", 1), ("main", 2), ("main", 3)]


def test_settings_object_and_openpcdet_keywords_train_the_same(tmp_path):
    results = []
    for style in ("settings", "keywords"):
        cfg, loader, model, optimizer = setup(tmp_path / style, epochs=1)
        torch.manual_seed(0)
        scheduler, _ = build_scheduler(optimizer, len(loader), 1, 0, cfg.OPTIMIZATION)
        kwargs = dict(rank=0, tb_log=None, ckpt_save_dir=tmp_path / style / "ckpt", logger=LOGGER,
                      max_ckpt_save_num=3)
        if style == "settings":
            it = train_model(model, optimizer, loader, model_fn_decorator(), scheduler,
                             TrainSettings(optim_cfg=cfg.OPTIMIZATION, **kwargs), total_epochs=1)
        else:
            it = train_model(model, optimizer, loader, model_fn_decorator(), scheduler, cfg.OPTIMIZATION, 0, 1, 0,
                             **kwargs)
        results.append((it, load_checkpoint(tmp_path / style / "ckpt" / "checkpoint_epoch_1.pth")["it"]))
    assert results[0] == results[1] == (2, 2)
    with pytest.raises(TypeError, match="unexpected keyword argument 'ckpt_interval'"):
        train_model(model, optimizer, loader, model_fn_decorator(), scheduler, cfg.OPTIMIZATION, ckpt_interval=2)


def test_empty_loader_is_a_clear_error(tmp_path):
    cfg, _, model, optimizer = setup(tmp_path)
    with pytest.raises(ValueError, match="0 iterations per epoch"):
        train_model(model, optimizer, [], model_fn_decorator(), None, cfg.OPTIMIZATION, 0, 1, 0, rank=0,
                    tb_log=None, ckpt_save_dir=tmp_path / "ckpt", logger=LOGGER)


def test_use_amp_on_cpu_trains_in_float32(tmp_path):
    from pcdet_trail.utils.cpu_features import bf16_support  # bf16 only where the CPU has it (tests/engine/test_amp.py)
    assert AmpContext(torch.device("cpu"), use_amp=True, force_bf16=False).enabled is bf16_support().supported
    cfg, loader, model, optimizer = setup(tmp_path, epochs=1)
    assert run(cfg, loader, model, optimizer, tmp_path / "ckpt", use_amp=True) == 2
    assert all(p.dtype == torch.float32 for p in model.parameters())


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_amp_training_on_cuda(tmp_path):
    cfg, loader, model, _ = setup(tmp_path, epochs=2)
    model.cuda()
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    assert AmpContext(torch.device("cuda"), use_amp=True).enabled is True
    assert run(cfg, loader, model, optimizer, tmp_path / "ckpt", use_amp=True) == 4
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert load_checkpoint(tmp_path / "ckpt" / "checkpoint_epoch_2.pth")["it"] == 4
