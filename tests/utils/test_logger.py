"""The project logger's console threshold (env PCDET_TRAIL_CONSOLE_LEVEL): the console shows only what the
variable lets through, the log file keeps INFO; unset, the console is OpenPCDet's (INFO)."""
import logging

import pytest

from pcdet_trail.utils.common_utils import CONSOLE_LEVEL_ENV, console_level, create_logger
from pcdet_trail.utils.errors import UsageError


@pytest.fixture(autouse=True)
def fresh_project_logger(monkeypatch):
    """create_logger() rebuilds the project logger: it gets an empty handler list here, so the handlers other
    tests installed stay open and come back afterwards; the ones made here are closed."""
    logger, handlers = logging.getLogger("pcdet_trail"), []
    monkeypatch.setattr(logger, "handlers", handlers)
    monkeypatch.setattr(logger, "propagate", logger.propagate)
    level = logger.level
    yield
    for handler in handlers:
        handler.close()
    logger.setLevel(level)  # setLevel, not setattr: it clears logging's isEnabledFor cache


def _log_both(tmp_path, capsys):
    """Log one INFO and one WARNING line; returns (console text, log-file text)."""
    capsys.readouterr()
    logger = create_logger(tmp_path / "log_train.txt")
    logger.info("cfg.DATA_CONFIG.POINT_CLOUD_RANGE: [0, -40, -3, 70.4, 40, 1]")
    logger.warning("the loss is not finite")
    for handler in logger.handlers:
        handler.flush()
    return capsys.readouterr().err, (tmp_path / "log_train.txt").read_text()


def test_console_level_warning_keeps_info_in_the_file_only(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv(CONSOLE_LEVEL_ENV, "WARNING")
    console, log_file = _log_both(tmp_path, capsys)
    assert "POINT_CLOUD_RANGE" not in console and "the loss is not finite" in console
    assert "POINT_CLOUD_RANGE" in log_file and "the loss is not finite" in log_file


def test_console_level_unset_shows_info_as_openpcdet(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(CONSOLE_LEVEL_ENV, raising=False)
    console, log_file = _log_both(tmp_path, capsys)
    assert "POINT_CLOUD_RANGE" in console and "the loss is not finite" in console
    assert "POINT_CLOUD_RANGE" in log_file


@pytest.mark.parametrize("value, expected", [("", logging.INFO), ("warning", logging.WARNING),
                                             (" ERROR ", logging.ERROR), ("30", 30)])
def test_console_level_values(monkeypatch, value, expected):
    monkeypatch.setenv(CONSOLE_LEVEL_ENV, value)
    assert console_level() == expected


def test_console_level_only_raises_the_threshold(tmp_path, monkeypatch):
    monkeypatch.setenv(CONSOLE_LEVEL_ENV, "DEBUG")
    console = create_logger(tmp_path / "a.txt").handlers[0]
    assert console.level == logging.INFO  # DEBUG would not reach the handler anyway: the logger is at INFO
    monkeypatch.setenv(CONSOLE_LEVEL_ENV, "WARNING")
    assert create_logger(tmp_path / "b.txt", rank=1).handlers[0].level == logging.ERROR  # other ranks: errors


def test_console_level_bad_value_is_a_clear_error(monkeypatch):
    monkeypatch.setenv(CONSOLE_LEVEL_ENV, "quiet")
    with pytest.raises(UsageError, match="PCDET_TRAIL_CONSOLE_LEVEL=quiet: expected DEBUG, INFO, WARNING"):
        console_level()
