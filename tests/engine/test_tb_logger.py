"""Training scalars: a JSON-lines log without tensorboard, torch's SummaryWriter with it, one reader for both."""
import json

import pytest

from pcdet_trail.engine.tb_logger import (JSONL_NAME, JsonlScalarWriter, create_summary_writer, read_scalars,
                                          tensorboard_available)
from pcdet_trail.utils.errors import DatasetError, MissingFileError


def test_written_scalars_read_back(tmp_path):
    with JsonlScalarWriter(tmp_path) as writer:
        for step in range(5):
            writer.add_scalar("train/loss", 1.0 / (step + 1), step)
        writer.add_scalar("meta_data/learning_rate", 3e-4, 2 ** 40)
        writer.add_scalar("train/loss_rpn", float("nan"), 5)
    scalars = read_scalars(tmp_path)
    assert [s for s, _ in scalars["train/loss"]] == [0, 1, 2, 3, 4]
    assert [v for _, v in scalars["train/loss"]] == [1.0, 0.5, 1 / 3, 0.25, 0.2]  # full double precision
    assert scalars["meta_data/learning_rate"] == [(2 ** 40, 3e-4)]
    assert scalars["train/loss_rpn"][0][1] != scalars["train/loss_rpn"][0][1]  # NaN survives
    first = json.loads((tmp_path / JSONL_NAME).read_text().splitlines()[0])
    assert set(first) == {"tag", "step", "value", "wall_time"}


def test_a_resumed_run_appends_to_the_same_log(tmp_path):
    with JsonlScalarWriter(tmp_path) as writer:
        writer.add_scalar("train/loss", 2.0, 1)
    with JsonlScalarWriter(tmp_path) as writer:
        writer.add_scalar("train/loss", 1.0, 2)
    assert read_scalars(tmp_path / JSONL_NAME)["train/loss"] == [(1, 2.0), (2, 1.0)]


def test_torn_last_line_is_ignored_and_corruption_is_reported(tmp_path):
    with JsonlScalarWriter(tmp_path) as writer:
        writer.add_scalar("a", 1.0, 1)
        writer.add_scalar("a", 2.0, 2)
    path = tmp_path / JSONL_NAME
    data = path.read_text()
    path.write_text(data[:-5])  # killed mid-write
    assert read_scalars(tmp_path)["a"] == [(1, 1.0)]
    path.write_text("garbage\n" + data)
    with pytest.raises(DatasetError, match=r"scalars.jsonl:1: not a \{tag, step, value\} JSON line"):
        read_scalars(tmp_path)


def test_missing_scalar_log_is_a_clear_error(tmp_path):
    with pytest.raises(MissingFileError, match="no scalar log"):
        read_scalars(tmp_path)


def test_closed_writer_refuses_scalars(tmp_path):
    writer = JsonlScalarWriter(tmp_path)
    writer.close()
    with pytest.raises(ValueError, match="closed writer"):
        writer.add_scalar("x", 1.0, 1)


def test_create_summary_writer_round_trips(tmp_path):
    writer = create_summary_writer(tmp_path)
    writer.add_scalar("x", 1.5, 3)
    writer.close()
    if not tensorboard_available():
        assert isinstance(writer, JsonlScalarWriter)
    assert read_scalars(tmp_path)["x"] == [(3, 1.5)]


def test_event_files_need_tensorboard_to_be_read(tmp_path):
    if tensorboard_available():
        pytest.skip("tensorboard is installed: event files are read (test_create_summary_writer_round_trips)")
    (tmp_path / "events.out.tfevents.1.host.1.0").write_bytes(b"")
    with pytest.raises(MissingFileError, match="needs the tensorboard package"):
        read_scalars(tmp_path)


def test_summary_writer_files_read_back_with_tensorboard(tmp_path):
    pytest.importorskip("tensorboard")
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(log_dir=str(tmp_path)) as writer:
        writer.add_scalar("train/loss", 0.75, 12)
    assert read_scalars(tmp_path)["train/loss"] == [(12, pytest.approx(0.75))]
