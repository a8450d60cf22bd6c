"""benchmark.py --compare: levers parsed from presets and --lever, timed side by side on the CPU."""

from __future__ import annotations

import argparse
import json

import pytest
from conftest import assert_one_line_error, run_script

from loco_warp.benchmarks import LEVERS, Lever, lever_configs, parse_levers
from loco_warp.cli import UserError
from loco_warp.runner import build_configs
from loco_warp.train_cfg import to_rsl_rl


def test_presets_and_adhoc_levers_in_order():
    levers = parse_levers("amp,default", ["short=train.ppo.num_learning_epochs=1; train.num_steps_per_env=4"])
    assert [lv.name for lv in levers] == ["amp", "default", "short"]
    assert levers[0].overrides == LEVERS["amp"]
    assert levers[2].overrides == ("train.ppo.num_learning_epochs=1", "train.num_steps_per_env=4")
    assert [lv.name for lv in parse_levers(None, ["x=train.mixed_precision=True"])] == ["default", "x"]


@pytest.mark.parametrize("compare, adhoc, needle", [
    ("default,warp_speed", [], "unknown lever warp_speed; presets: default, amp"),
    ("default,default", [], "names a lever twice"),
    ("default", ["nothing"], "--lever expects NAME=PATH=VALUE"),
    ("default", ["amp=train.mixed_precision=True"], "defined twice"),
    ("default", ["odd=model.d_model=64"], "under env, train, bench"),
])
def test_bad_levers_are_one_line_errors(compare, adhoc, needle):
    with pytest.raises(UserError) as e:
        parse_levers(compare, adhoc)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_lever_overrides_reach_the_configs():
    args = argparse.Namespace(task="thin_obstacle", num_envs=4, device="cpu", set=["train.num_steps_per_env=6"])
    env_cfg, train_cfg, bench = lever_configs(args, Lever("x", ("train.mixed_precision=True",
                                                                  "bench.torch_compile_mode=default")), build_configs)
    assert train_cfg.mixed_precision and train_cfg.num_steps_per_env == 6 and env_cfg.num_envs == 4
    assert bench.torch_compile_mode == "default"
    assert args.set == ["train.num_steps_per_env=6"]  # the command line's list is left as it was
    assert Lever("f", LEVERS["fast_math"]).cuda_only() and Lever("a", LEVERS["amp"]).cuda_only() is None
    assert Lever("t", LEVERS["tile"]).cuda_only() and Lever("te", LEVERS["tile_ep3"]).cuda_only() is None
    _, graph_cfg, _ = lever_configs(args, Lever("graph_act", LEVERS["graph_act"]), build_configs)
    assert graph_cfg.ppo.cuda_graph_act and not train_cfg.ppo.cuda_graph_act
    assert Lever("g", LEVERS["graph_act"]).cuda_only() is None  # the CPU runs its eager path
    with pytest.raises(UserError, match="lever 'bad': unknown config field 'train.no_such_field'"):
        lever_configs(args, Lever("bad", ("train.no_such_field=1",)), build_configs)


def test_every_preset_lever_resolves_on_the_paper_task():
    """Each preset's overrides name real config fields of thin_obstacle (a typo would fail only on the GPU host)."""
    args = argparse.Namespace(task="thin_obstacle", num_envs=4, device="cpu", set=[])
    for name, overrides in LEVERS.items():
        lever_configs(args, Lever(name, overrides), build_configs)
    env_cfg, _, _ = lever_configs(args, Lever("solver5", LEVERS["solver5"]), build_configs)
    base_cfg, _, _ = lever_configs(args, Lever("default", LEVERS["default"]), build_configs)
    assert (env_cfg.sim.iterations, env_cfg.sim.ls_iterations) == (5, 5)
    assert (base_cfg.sim.iterations, base_cfg.sim.ls_iterations) == (10, 10)
    dt_cfg, _, _ = lever_configs(args, Lever("dt10", LEVERS["dt10"]), build_configs)  # the same 40 ms control step
    assert dt_cfg.sim.dt * dt_cfg.sim.substeps == pytest.approx(base_cfg.sim.dt * base_cfg.sim.substeps) == 0.04
    assert dt_cfg.sim.substeps == base_cfg.sim.substeps // 2 and dt_cfg.obstacles.contact_timeconst >= 2 * dt_cfg.sim.dt


def test_reverse_levers_restore_the_former_update():
    """Default: two epochs and the shuffle reduction, in rsl-rl's config and the model's layers; ``tile_ep3`` gives
    back three epochs and the tile reduction (the update of the former defaults, for same-card ratios)."""
    args = argparse.Namespace(task="thin_obstacle", num_envs=4, device="cpu", set=[])
    for name, epochs, reduce in (("default", 2, "shuffle"), ("tile_ep3", 3, "tile"), ("ep3", 3, "shuffle")):
        _, train_cfg, _ = lever_configs(args, Lever(name, LEVERS[name]), build_configs)
        rsl = to_rsl_rl(train_cfg, num_envs=4)
        assert rsl["algorithm"]["num_learning_epochs"] == epochs, name
        assert rsl["actor"]["scan_reduce"] == rsl["critic"].get("scan_reduce", reduce) == reduce, name


def test_unknown_lever_exits_with_the_presets():
    r = run_script("benchmark.py", "--device", "cpu", "--compare", "default,warp_speed")
    assert_one_line_error(r, "unknown lever warp_speed", ", ".join(LEVERS))


def test_compare_times_every_lever_on_cpu(tmp_path):
    out = tmp_path / "levers.json"
    r = run_script("benchmark.py", "--device", "cpu", "--num_envs", "4", "--iterations", "1", "--policy",
                   "proprio_mlp", "--set", "train.num_steps_per_env=4", "--compare", "default,fast_math",
                   "--lever", "one_epoch=train.ppo.num_learning_epochs=1", "--json", str(out), timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads(out.read_text())
    rows = {row["lever"]: row for row in result["levers"]}
    assert list(rows) == ["default", "one_epoch"] and result["num_envs"] == 4
    assert "needs CUDA" in result["skipped"]["fast_math"] and not result["failed"]
    for row in rows.values():
        assert row["iterations"] == 1 and min(row["iteration_s"], row["collection_s"], row["update_s"]) > 0
        parts = row["collection_s"] + row["returns_s"] + row["update_s"] + row["other_s"]
        assert parts == pytest.approx(row["iteration_s"], rel=1e-3, abs=1e-4)
        assert row["env_steps_per_s"] == pytest.approx(4 * 4 / row["iteration_s"], rel=1e-2)
    assert rows["default"]["speedup"] == 1.0
    assert rows["one_epoch"]["speedup"] == pytest.approx(rows["default"]["iteration_s"]
                                                         / rows["one_epoch"]["iteration_s"], rel=1e-2)
    table = [ln for ln in r.stdout.splitlines() if ln.startswith("| ")]
    assert table[0].startswith("| lever | iteration [s]") and [ln.split(" | ")[0] for ln in table[1:]] == \
        ["| default", "| one_epoch"]
    assert "skipped: fast_math (needs CUDA" in r.stdout


def test_concurrent_runs_time_one_and_two_processes_side_by_side(tmp_path):
    out = tmp_path / "concurrent.json"
    r = run_script("benchmark.py", "--task", "thin_walls", "--device", "cpu", "--num_envs", "4", "--iterations", "1",
                   "--policy", "proprio_mlp", "--set", "env.camera.enabled=False", "train.num_steps_per_env=4",
                   "--concurrent", "2,1", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads(out.read_text())["concurrent"]
    assert [row["processes"] for row in rows] == [1, 2]  # sorted, one process first: the baseline
    assert len(rows[1]["iteration_s_each"]) == 2 and all(t > 0 for t in rows[1]["iteration_s_each"])
    assert rows[0]["vs_one"] == 1.0 and rows[1]["env_steps_per_s"] > 0
    assert "vs one alone" in r.stdout


@pytest.mark.parametrize("value, needle", [("0", "counts must be >= 1"), ("one,two", "comma-separated")])
def test_bad_concurrent_counts_are_one_line_errors(value, needle):
    r = run_script("benchmark.py", "--device", "cpu", "--concurrent", value)
    assert_one_line_error(r, needle)
