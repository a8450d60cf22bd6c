"""scripts/soak.py: a tiny soak run (4 envs, 3 iterations, proprio_mlp, camera off) writes one soak.csv row per
iteration and ``--report`` summarises it."""

from __future__ import annotations

import csv
import os

import pytest
from conftest import assert_one_line_error
from conftest import run_script as run

COLUMNS = ["iteration", "wall_time", "iteration_s", "rss_mb", "open_fds", "nan_resets", "nan_resets_total",
           "faults_total", "checkpoints_on_disk", "state_faults_total", "depth_faults_total",
           "overflow_faults_total", "checkpoints_written", "checkpoint_failures", "mean_return"]


@pytest.fixture(scope="module")
def soak_run(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("soak") / "run"
    # 20% poisoned joint states per env and step: 4 envs x 24 steps x 3 iterations surely draw some
    r = run("soak.py", "--num_envs", "4", "--max_iterations", "3", "--policy", "proprio_mlp", "--device", "cpu",
            "--seed", "1", "--log_dir", str(log_dir), "--state_fraction", "0.2", "--set", "env.camera.enabled=False",
            "env.episode_length=40", "train.save_interval=1")
    assert r.returncode == 0, r.stderr[-3000:]
    return log_dir


def test_soak_csv_has_one_row_per_iteration(soak_run):
    with open(soak_run / "soak.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == COLUMNS
    data = [dict(zip(COLUMNS, r, strict=True)) for r in rows[1:]]
    assert [int(r["iteration"]) for r in data] == [0, 1, 2]
    for r in data:
        assert float(r["iteration_s"]) > 0 and float(r["rss_mb"]) > 100 and int(r["open_fds"]) >= 3
        assert int(r["checkpoint_failures"]) == 0
    last = data[-1]
    assert int(last["state_faults_total"]) > 0
    assert int(last["nan_resets_total"]) >= int(last["state_faults_total"])  # every poisoned env was reset
    assert sum(int(r["nan_resets"]) for r in data) == int(last["nan_resets_total"])
    assert int(last["faults_total"]) == sum(int(last[k]) for k in ("state_faults_total", "depth_faults_total",
                                                                     "overflow_faults_total"))
    # save_interval=1: the checkpoints of iterations 0 and 1 exist when row 2 is written, iteration 2's after it
    assert [int(r["checkpoints_on_disk"]) for r in data] == [0, 1, 2]
    assert int(last["checkpoints_written"]) == 2
    assert sorted(os.listdir(soak_run)).count("soak_end.json") == 1


def test_soak_report_summarises_the_run(soak_run):
    r = run("soak.py", "--report", str(soak_run))
    assert r.returncode == 0, r.stderr[-3000:]
    text = r.stdout
    assert "3 iterations (0..2)" in text
    assert "RSS:" in text and "open fds:" in text and "per 100 iterations" in text
    assert "faults injected:" in text and "state/overflow faults without a reset: 0" in text
    assert "survived: yes; run finished" in text
    assert "speed drift:" in text
    assert "3 on disk now, 3 load; all load: yes" in text


def test_soak_refuses_a_used_folder_and_a_missing_one(soak_run, tmp_path):
    assert_one_line_error(run("soak.py", "--log_dir", str(soak_run), "--device", "cpu"), "already holds")
    assert_one_line_error(run("soak.py", "--device", "cpu"), "--log_dir is required")
    assert_one_line_error(run("soak.py", "--report", str(tmp_path)), "soak.csv")
