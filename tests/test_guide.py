"""docs/adding_a_task.md: its stairs task, built from the code blocks of the page, registers, steps, has stairs
and ends an episode that leaves the tile sideways (its own termination term)."""

from __future__ import annotations

import os
import re
import sys

import pytest
import torch
from conftest import ROOT, make_env

from loco_warp import registry
from loco_warp.registry import get_task, list_tasks
from loco_warp.train_cfg import TrainCfg

GUIDE = os.path.join(ROOT, "docs", "adding_a_task.md")


def guide_files() -> dict[str, str]:
    """``{path: code}`` of the guide's python blocks that start with a ``# tasks/...`` path comment."""
    with open(GUIDE) as f:
        blocks = re.findall(r"```python\n(.*?)```", f.read(), re.S)
    files = {}
    for block in blocks:
        first, _, body = block.partition("\n")
        m = re.fullmatch(r"# (tasks/[\w/]+\.py)", first.strip())
        if m:
            assert m.group(1) not in files, f"{m.group(1)} appears twice in the guide"
            files[m.group(1)] = block
    return files


@pytest.fixture(scope="module")
def stairs_task(tmp_path_factory):
    """The guide's files written to a fresh folder on the ``tasks`` package path, registered as ``stairs``."""
    import tasks

    files = guide_files()
    assert set(files) == {"tasks/stairs/__init__.py", "tasks/stairs/config.py"}
    root = tmp_path_factory.mktemp("guide")
    for path, code in files.items():
        out = root / path.removeprefix("tasks/")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(code)
    tasks.__path__.append(str(root))
    try:
        assert "stairs" in list_tasks()
        yield get_task("stairs")
    finally:
        tasks.__path__.remove(str(root))
        registry._TASKS.pop("stairs", None)
        for name in ("tasks.stairs", "tasks.stairs.config"):
            sys.modules.pop(name, None)


def test_guide_stairs_task_registers_with_the_default_train_cfg(stairs_task):
    assert stairs_task.make_train_cfg() == TrainCfg()
    train, play = stairs_task.make_env_cfg(), stairs_task.make_env_cfg(play=True)
    assert train.task == play.task == "stairs"
    assert train.terrain.curriculum and not play.terrain.curriculum
    assert "off_tile" in train.terminations.terms


def test_guide_stairs_exist_and_rise_with_the_row(stairs_task):
    env = make_env("stairs", 2, play=True)
    tc, terrain = env.cfg.terrain, env.terrain
    start, tread, n = 2.0, tc.params["tread"], tc.params["num_steps"]
    rows = torch.arange(tc.num_rows)
    spawn = terrain.tile_origin(rows, torch.zeros_like(rows))  # [rows, 2]

    def h(dx: float) -> torch.Tensor:  # ground height dx ahead of every row's spawn point
        return terrain.height_at(spawn + torch.tensor([dx, 0.0]))

    assert torch.equal(h(0.0), torch.zeros(tc.num_rows)) and torch.equal(h(start - 0.1), torch.zeros(tc.num_rows))
    rise = rows / (tc.num_rows - 1) * tc.max_height / n  # per row
    for k in range(n):  # the k-th step of the first flight
        assert torch.allclose(h(start + (k + 0.5) * tread), (k + 1) * rise, atol=1e-6), k
    assert torch.allclose(h(start + (n + 0.5) * tread), n * rise)  # top landing
    assert float(terrain.heights.max()) == pytest.approx(tc.max_height)  # the hardest row reaches max_height
    assert float(h(start + (n - 0.5) * tread)[0]) == 0.0  # row 0 is flat

    # A few steps standing: nothing ends; then env 1 is moved sideways off its tile.
    for _ in range(3):
        _, rew, dones, _ = env.step(torch.zeros(2, 12))
        assert torch.isfinite(rew).all() and not dones.any()
    assert env.term_dones["off_tile"].sum() == 0
    env.sim.joint_q[1, 1] = env.origin[1, 1] + 0.5 * tc.tile_width
    _, _, dones, extras = env.step(torch.zeros(2, 12))
    assert dones.tolist() == [False, True] and not extras["time_outs"].any()
    ep = extras["episodes"]
    assert ep["off_tile"].tolist() == [False, True] and not ep["fall"].any() and not ep["nan"].any()
    assert extras["log"]["term_off_tile"] == 1.0
