"""scripts/setup_env.sh refuses an unsupported Python with one line, before any pip runs (fake interpreters)."""
import os
import stat
import subprocess

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SETUP_ENV = os.path.join(REPO, "scripts", "setup_env.sh")


def fake_python(tmp_path, version: str):
    """An executable that answers every call with `version` and logs its arguments: (path, log path)."""
    log = tmp_path / "calls.log"
    path = tmp_path / f"python{version}"
    path.write_text(f'#!/bin/sh\necho "$*" >> "{log}"\necho {version}\n')
    path.chmod(path.stat().st_mode | stat.S_IEXEC)
    return str(path), log


def run_setup_env(python: str):
    env = dict(os.environ, PYTHON=python)
    return subprocess.run(["bash", SETUP_ENV], env=env, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("version", ["3.9.18", "3.8.0", "2.7.18"])
def test_old_python_fails_with_one_line_before_pip(tmp_path, version):
    python, log = fake_python(tmp_path, version)
    proc = run_setup_env(python)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        f"[setup_env] error: Python {version} is not supported: pcdet-trail needs Python >= 3.10 (torch==2.13.0 "
        "has no wheels for older Pythons); set PYTHON to a newer interpreter"]
    assert len(log.read_text().splitlines()) == 1  # only the version query ran: no pip, no imports


@pytest.mark.parametrize("version", ["3.10.0", "3.13.1"])
def test_supported_python_passes_the_check(tmp_path, version):
    python, log = fake_python(tmp_path, version)  # answers "installed" to every probe, so nothing is installed
    proc = run_setup_env(python)
    assert proc.returncode == 0, proc.stderr
    calls = log.read_text().splitlines()
    assert len(calls) > 1 and not any("pip" in call for call in calls)


def test_missing_interpreter_is_one_line(tmp_path):
    proc = run_setup_env(str(tmp_path / "no-such-python"))
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        f"[setup_env] error: cannot run '{tmp_path / 'no-such-python'}' (set PYTHON to a Python >= 3.10)"]
