"""TensorBoard event files written without tensorboard: framing, crc, protobuf, and an oracle when installed."""
import struct

import pytest

from pcdet_trail.engine.tb_logger import (ScalarEventWriter, crc32c, create_summary_writer, decode_event,
                                          frame_record, iter_records, masked_crc32c, read_scalars,
                                          tensorboard_available)


def test_crc32c_known_vectors():
    assert crc32c(b"123456789") == 0xE3069283  # the Castagnoli check value
    assert crc32c(b"") == 0
    assert masked_crc32c(b"") == 0xA282EAD8


def test_written_scalars_read_back(tmp_path):
    with ScalarEventWriter(tmp_path) as writer:
        for step in range(5):
            writer.add_scalar("train/loss", 1.0 / (step + 1), step)
        writer.add_scalar("meta_data/learning_rate", 3e-4, 2 ** 40)
    scalars = read_scalars(tmp_path)
    assert [s for s, _ in scalars["train/loss"]] == [0, 1, 2, 3, 4]
    assert [v for _, v in scalars["train/loss"]] == pytest.approx([1.0, 0.5, 1 / 3, 0.25, 0.2], rel=1e-6)
    assert scalars["meta_data/learning_rate"] == [(2 ** 40, pytest.approx(3e-4, rel=1e-6))]
    first = next(iter_records(writer.path.read_bytes()))
    assert decode_event(first)["file_version"] == "brain.Event:2"
    assert writer.path.name.startswith("events.out.tfevents.")


def test_truncated_tail_is_ignored_and_corruption_is_reported(tmp_path):
    with ScalarEventWriter(tmp_path) as writer:
        writer.add_scalar("a", 1.0, 1)
        writer.add_scalar("a", 2.0, 2)
    data = writer.path.read_bytes()
    assert len(list(iter_records(data[:-3]))) == 2  # version event + first scalar; the torn record is dropped
    corrupt = bytearray(data)
    corrupt[-6] ^= 0xFF
    with pytest.raises(ValueError, match="corrupt tfrecord payload crc"):
        list(iter_records(bytes(corrupt), source="f"))


def test_record_framing_layout():
    record = frame_record(b"abc")
    (length,) = struct.unpack("<Q", record[:8])
    assert length == 3 and record[12:15] == b"abc" and len(record) == 8 + 4 + 3 + 4


def test_missing_event_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no TensorBoard event file"):
        read_scalars(tmp_path)


def test_create_summary_writer_falls_back_without_tensorboard(tmp_path):
    writer = create_summary_writer(tmp_path)
    writer.add_scalar("x", 1.5, 3)
    writer.close()
    if not tensorboard_available():
        assert isinstance(writer, ScalarEventWriter)
    assert read_scalars(tmp_path)["x"] == [(3, 1.5)]


def test_tensorboard_parses_our_file(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    with ScalarEventWriter(tmp_path) as writer:
        writer.add_scalar("train/loss", 0.75, 12)
    events = list(EventFileLoader(str(writer.path)).Load())
    assert events[0].file_version == "brain.Event:2"
    value = events[1].summary.value[0]
    assert (events[1].step, value.tag) == (12, "train/loss")
    number = value.simple_value if value.HasField("simple_value") else value.tensor.float_val[0]
    assert number == pytest.approx(0.75)
