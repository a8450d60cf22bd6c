"""Shared fixtures. Envs are expensive to build on CPU (Warp JIT on a cold cache), so share them."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
# The scripts and workers the tests start import this checkout, whatever copy of loco_warp is installed.
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, os.environ.get("PYTHONPATH")) if p)


def make_env(task: str = "thin_walls", num_envs: int = 4, play: bool = False, **overrides):
    import robots
    from loco_warp.env import LocoEnv
    from loco_warp.registry import get_task

    cfg = get_task(task).make_env_cfg(play=play)
    cfg.num_envs = num_envs
    cfg.device = "cpu"
    for path, value in overrides.items():
        obj = cfg
        parts = path.split("__")
        for p in parts[:-1]:
            obj = getattr(obj, p)
        setattr(obj, parts[-1], value)
    return LocoEnv(cfg, robots.get_robot(cfg.robot))


@pytest.fixture(scope="session")
def env():
    """A 4-env thin_walls env (domain randomization on). Tests must not rely on its step count."""
    return make_env("thin_walls", 4)


def run_script(script: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``scripts/<script>`` in a subprocess from the repository root; stdout/stderr captured as text."""
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", script), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def assert_one_line_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    """The script failed with exit code 2 and exactly one ``error:`` line containing every needle."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, r.stderr[-2000:]
    for n in needles:
        assert n in lines[0], lines[0]


def run_script_in_process(name: str, *args: str, capsys) -> tuple[int, str, str]:
    """Run scripts/<name>'s main() in this process (no interpreter start-up); returns (exit code, stdout, stderr)."""
    import runpy

    from loco_warp.cli import run_main

    main = runpy.run_path(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts", name),
                          run_name="in_test")["main"]
    argv, sys.argv = sys.argv, [name, *args]
    try:
        run_main(main)
        code = 0
    except SystemExit as e:
        code = e.code
    finally:
        sys.argv = argv
    out = capsys.readouterr()
    return code, out.out, out.err
