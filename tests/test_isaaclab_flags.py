"""Flags Isaac Lab users paste: ``--headless`` (accepted, ignored) and ``--load_run RUN --checkpoint NAME`` (a
run folder name under ``<log_root>/<task>/`` and a checkpoint file name in it), beside ``--checkpoint PATH``."""

from __future__ import annotations

import os

import pytest
from conftest import assert_one_line_error, run_script

from loco_warp.checkpoints import run_checkpoint
from loco_warp.cli import make_parser
from loco_warp.errors import UserError


@pytest.fixture
def runs(tmp_path):
    """``<tmp>/logs/thin_obstacle/`` with two runs; the newer holds model_0, model_9 and model_10."""
    root = tmp_path / "logs"
    old, new = root / "thin_obstacle" / "2026-01-01_10-00-00_a", root / "thin_obstacle" / "2026-01-02_10-00-00_b"
    for run, its in ((old, (0, 5)), (new, (0, 9, 10))):
        run.mkdir(parents=True)
        for it in its:
            (run / f"model_{it}.pt").write_bytes(b"")
    return str(root), str(old), str(new)


def test_headless_is_accepted_by_every_script_parser():
    args = make_parser("x").parse_args(["--headless"])
    assert args.headless is True
    assert make_parser("x").parse_args([]).headless is False


def test_load_run_resolves_the_run_folder_and_the_named_checkpoint(runs):
    root, old, new = runs
    assert run_checkpoint(None, "some/path.pt", root, "thin_obstacle") == "some/path.pt"  # today's form
    assert run_checkpoint(None, None, root, "thin_obstacle") is None
    name = os.path.basename(old)
    assert run_checkpoint(name, None, root, "thin_obstacle") == old
    assert run_checkpoint(name, "model_5.pt", root, "thin_obstacle") == os.path.join(old, "model_5.pt")
    # Isaac Lab's reading: a regular expression matched at the start, the last run in sorted order, the highest
    # iteration of the matching checkpoints
    assert run_checkpoint("2026-01", None, root, "thin_obstacle") == new
    assert run_checkpoint(".*", "model_.*.pt", root, "thin_obstacle") == os.path.join(new, "model_10.pt")
    assert run_checkpoint(".*_b", "model_9", root, "thin_obstacle") == os.path.join(new, "model_9.pt")


@pytest.mark.parametrize(("load_run", "checkpoint", "needles"), [
    ("2025-nope", None, ["--load_run '2025-nope'", "no run folder", "thin_obstacle"]),
    ("2026-01-01_10-00-00_a", "model_7.pt", ["--checkpoint 'model_7.pt'", "model_5.pt, model_0.pt"]),
    ("../thin_obstacle", None, ["not a path"]),
    ("2026-01-01_10-00-00_a", "sub/model_5.pt", ["file name", "sub/model_5.pt"]),
    ("[", None, ["no run folder"]),  # no regular expression: matches nothing
])
def test_load_run_refuses_what_it_cannot_find(runs, load_run, checkpoint, needles):
    root, _, _ = runs
    with pytest.raises(UserError) as e:
        run_checkpoint(load_run, checkpoint, root, "thin_obstacle")
    assert "\n" not in str(e.value)
    for n in needles:
        assert n in str(e.value), str(e.value)


@pytest.mark.parametrize("script", ["train.py", "play.py"])
def test_missing_run_or_checkpoint_is_a_one_line_error_before_anything_is_built(runs, script):
    root, old, _ = runs
    base = [script, "--headless", "--log_root", root, "--device", "cpu"]
    assert_one_line_error(run_script(*base, "--load_run", "nope"), "--load_run 'nope'", "no run folder")
    assert_one_line_error(run_script(*base, "--load_run", os.path.basename(old), "--checkpoint", "model_1.pt"),
                          "--checkpoint 'model_1.pt'", "no such checkpoint")


def test_evaluate_accepts_headless(tmp_path):
    assert_one_line_error(run_script("evaluate.py", "--headless", "--checkpoint", str(tmp_path / "none.pt"),
                                     "--device", "cpu"), "does not exist")
