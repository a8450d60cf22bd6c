"""The GPU host's shell helpers that run on the CPU machine too: snapshot.sh, stop.sh and lib.sh's newest_ckpt."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

GPU_HOST = Path(__file__).resolve().parents[1] / "scripts" / "gpu_host"

pytestmark = pytest.mark.skipif(shutil.which("git") is None or shutil.which("bash") is None,
                                reason="needs git and bash")


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True)


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    """A committed repository with code, two banks and a kernel cache from an earlier snapshot."""
    r = tmp_path / "repo"
    for rel, text in {"loco_warp/a.py": "x = 1\n", "pretrained/t/mamba/model_9.pt": "m",
                      "pretrained/t/transformer/model_5.pt": "t"}.items():
        (r / rel).parent.mkdir(parents=True, exist_ok=True)
        (r / rel).write_text(text)
    _git(r, "init", "-q")
    _git(r, "add", ".")
    _git(r, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "init")
    (r / ".gpusrc" / ".gpucache").mkdir(parents=True)
    (r / ".gpusrc" / ".gpucache" / "wcache.tgz").write_bytes(b"cache")
    (r / ".gpusrc" / "stale.txt").write_text("from an older snapshot")
    return r


def _snapshot(repo: Path, *banks: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(GPU_HOST / "snapshot.sh"), *banks], cwd=repo, capture_output=True, text=True,
                          env=None if env is None else {**os.environ, **env})


def test_snapshot_keeps_named_banks_and_cache_only(repo: Path):
    (repo / "loco_warp" / "a.py").write_text("x = 2  # not committed\n")
    r = _snapshot(repo, "pretrained/t/transformer")
    assert r.returncode == 0, r.stderr
    src = repo / ".gpusrc"
    assert (src / "loco_warp" / "a.py").read_text() == "x = 1\n"  # HEAD, not the working tree
    assert (src / "pretrained" / "t" / "transformer" / "model_5.pt").read_text() == "t"
    assert not (src / "pretrained" / "t" / "mamba").exists()
    assert (src / ".gpucache" / "wcache.tgz").read_bytes() == b"cache"
    assert not (src / "stale.txt").exists()
    assert "banks: pretrained/t/transformer" in r.stdout


def test_snapshot_refuses_a_bank_not_in_head(repo: Path):
    r = _snapshot(repo, "pretrained/t/proprio_mlp")
    assert r.returncode == 2
    assert "no bank 'pretrained/t/proprio_mlp' in HEAD" in r.stderr
    assert (repo / ".gpusrc" / "stale.txt").exists()  # nothing was touched


def _commit_big_bank(repo: Path) -> None:
    """Commit 70 MiB of tracked banks (a sparse file) into ``repo``."""
    big = repo / "pretrained" / "t" / "mamba" / "model_10.pt"
    with open(big, "wb") as f:
        f.truncate(70 * 1024 * 1024)
    _git(repo, "add", ".")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "big")


def test_snapshot_warns_over_the_carry_limit(repo: Path):
    _commit_big_bank(repo)
    r = _snapshot(repo)
    assert r.returncode == 0, r.stderr
    assert "over the 64 MiB carry limit" in r.stdout
    assert not (repo / ".gpusrc" / "pretrained").exists()


def test_snapshot_carry_limit_is_a_parameter(repo: Path):
    _commit_big_bank(repo)
    r = _snapshot(repo, env={"CARRY_LIMIT_MIB": "200"})
    assert r.returncode == 0, r.stderr
    assert "carry limit" not in r.stdout
    r = _snapshot(repo, env={"CARRY_LIMIT_MIB": "32"})
    assert "over the 32 MiB carry limit" in r.stdout
    r = _snapshot(repo, env={"CARRY_LIMIT_MIB": "lots"})
    assert r.returncode == 2
    assert "CARRY_LIMIT_MIB must be a positive number of MiB" in r.stderr


def test_newest_ckpt_orders_by_number(tmp_path: Path):
    run = tmp_path / "run_a_b"
    run.mkdir()
    for i in (9, 10, 100, 99):
        (run / f"model_{i}.pt").write_text("")
    out = subprocess.run(["bash", "-c", f"source {GPU_HOST / 'lib.sh'} && newest_ckpt {run}/"],
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out == f"{run}/model_100.pt"


_RUN = """
import pathlib, signal, sys, time
def stop(*_):
    pathlib.Path(sys.argv[1]).write_text("final checkpoint")
    sys.exit(0)
signal.signal(signal.SIGINT, stop)
pathlib.Path(sys.argv[1] + ".up").write_text("")
while True:
    time.sleep(0.05)
"""


def _fake_run(runs: Path, name: str) -> subprocess.Popen:
    """A stand-in for a training: writes NAME.ckpt when it gets SIGINT, like train.py's final checkpoint."""
    proc = subprocess.Popen([shutil.which("python") or "python3", "-c", _RUN, str(runs / f"{name}.ckpt")])
    (runs / f"{name}.pid").write_text(f"{proc.pid}\n")
    deadline = time.monotonic() + 60
    while not (runs / f"{name}.ckpt.up").exists():
        assert time.monotonic() < deadline, f"the stand-in run {name} did not start"
        time.sleep(0.05)
    return proc


def test_stop_stops_only_the_named_run_and_spares_the_calling_shell(tmp_path: Path):
    runs = tmp_path / "runs"
    runs.mkdir()
    a, b = _fake_run(runs, "mamba_e1024"), _fake_run(runs, "mamba_e4096")
    try:
        # The calling command line names the run, as a device call's does: pkill -f would kill this shell too.
        script = f"bash {GPU_HOST / 'stop.sh'} mamba_e1024 && echo after-stop mamba_e1024"
        out = subprocess.run(["bash", "-c", script], env={"RUNS_DIR": str(runs), "PATH": "/usr/bin:/bin"},
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert "after-stop" in out.stdout
        assert a.wait(timeout=10) == 0
        assert (runs / "mamba_e1024.ckpt").read_text() == "final checkpoint"
        assert b.poll() is None and not (runs / "mamba_e4096.ckpt").exists()
    finally:
        for p in (a, b):
            p.kill()
            p.wait()


def test_stop_refuses_an_unknown_run(tmp_path: Path):
    out = subprocess.run(["bash", str(GPU_HOST / "stop.sh"), "nope"], env={"RUNS_DIR": str(tmp_path),
                         "PATH": "/usr/bin:/bin"}, capture_output=True, text=True)
    assert out.returncode != 0
    assert "no run nope" in out.stderr


def test_rendertime_checks_every_variant_on_the_cpu():
    """rendertime.py renders the same poses under every variant and says PASS for each (they trace the same rays)."""
    import json
    import sys

    from conftest import ROOT

    r = subprocess.run([sys.executable, "scripts/gpu_host/rendertime.py", "--device", "cpu", "--num_envs", "2",
                        "--calls", "1", "--warm_steps", "2", "--variants", "pixel_unbounded,pixel,view,tiled_block128"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads(r.stdout.strip().splitlines()[-1])["variants"]
    assert list(rows) == ["pixel_unbounded", "pixel", "view", "tiled_block128"]
    assert all(v["ok"] for v in rows.values()) and rows["tiled_block128"]["block_dim"] == 128
    assert rows["pixel_unbounded"]["ray_range"] == 1000.0 and rows["view"]["ray_range"] < 15.0


def test_stepcheck_passes_the_graph_step_on_the_cpu():
    """stepcheck.py: the step graph's env against two eager ones (bit for bit on the CPU), then both timed."""
    import json
    import sys

    from conftest import ROOT

    r = subprocess.run([sys.executable, "scripts/gpu_host/stepcheck.py", "--device", "cpu", "--check_envs", "2",
                        "--steps", "8", "--episode_length", "4", "--num_envs", "2", "--time_steps", "1"],
                       capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "PASS (bit for bit)" in r.stdout
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["ok"] and out["bitwise"] and out["graph_max"] == 0.0 and out["ms_graph"] > 0


def test_physprofile_refuses_the_cpu():
    import sys

    from conftest import ROOT

    r = subprocess.run([sys.executable, "scripts/gpu_host/physprofile.py", "--device", "cpu"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "CUDA" in r.stderr
