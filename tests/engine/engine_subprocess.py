"""Helpers for the engine's subprocess tests: run the real scripts with the tiny plugin registered."""
import os
import runpy
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent


def plugin_env(**extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PCDET_TRAIL_PLUGINS"] = "engine_tiny_plugin"
    env.setdefault("OMP_NUM_THREADS", "1")
    env.pop("PCDET_TRAIL_DEBUG", None)
    env.update(extra)
    return env


def run_script(script: str, *args, cwd: Path = REPO, timeout: float = 240, env=None) -> subprocess.CompletedProcess:
    """`python <REPO>/scripts/<script> args...` in `cwd`; stdout/stderr captured as text."""
    cmd = [sys.executable, str(REPO / "scripts" / script), *map(str, args)]
    return subprocess.run(cmd, cwd=cwd, env=env or plugin_env(), capture_output=True, text=True, timeout=timeout)


def run_inprocess(script: str, *args) -> int:
    """Call `scripts/<script>`'s main(argv) under the same top-level guard as `python scripts/<script>`."""
    from pcdet_trail.engine import cli

    namespace = runpy.run_path(str(REPO / "scripts" / script), run_name="engine_test")
    return cli.run_guarded(lambda: namespace["main"]([str(a) for a in args]), script)


def error_lines(stderr: str) -> list:
    """stderr lines that report an error (the scripts' one-line errors, tracebacks, exception names)."""
    return [line for line in stderr.splitlines() if ": error:" in line or "Traceback" in line or "Error:" in line]
