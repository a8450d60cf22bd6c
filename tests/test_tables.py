"""The paper's protocol (R runs of 3 episodes) on hand-made episodes, and evaluate.py --table paper --from_json on
hand-made eval.json files (no env is built here; the table from real checkpoints: tests/test_eval_plot.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_script_in_process

from loco_warp.evaluation import (
    evaluation_markdown,
    markdown_table,
    protocol_over_seeds,
    protocol_report,
    protocol_run_values,
    protocol_summary,
    summarize,
)
from loco_warp.tables import PAPER_RESULTS, paper_tables, table_header

TABLE2_HEADER = "| policy | paper's row | seeds | distance [m] | paper | collisions | paper |"
TABLE3_HEADER = ("| policy | paper's row | seeds | dynamic_obstacle distance [m] | paper | dynamic_obstacle collisions "
                 "| paper | thin_obstacle_rugged distance [m] | paper | thin_obstacle_rugged collisions | paper |")


def _episodes(distance, collisions, met, fall, **extra):
    n = len(distance)
    return {"distance": np.asarray(distance, float), "collisions": np.asarray(collisions, float),
            "met_obstacle": np.asarray(met, float), "fall": np.asarray(fall, float),
            "return": np.zeros(n), "length": np.full(n, 100.0), **{k: np.asarray(v, float) for k, v in extra.items()}}


# 2 runs of 3, then an episode past the 3 R the protocol takes (it must not count)
PER = _episodes(distance=[1, 2, 3, 4, 5, 6, 100], collisions=[4, 99, 8, 7, 7, 7, 1000], met=[1, 0, 1, 0, 0, 0, 1],
                fall=[1, 0, 0, 1, 1, 0, 1])


def test_protocol_runs_are_consecutive_triples_with_met_obstacle_masking():
    v = protocol_run_values(PER, runs=2)
    assert set(v) == {"distance", "collisions", "fall"}  # collisions_force is optional: absent here
    assert v["distance"].tolist() == [2.0, 5.0]
    assert v["fall"].tolist() == pytest.approx([1 / 3, 2 / 3])
    assert v["collisions"][0] == 6.0  # (4 + 8) / 2: the unmet episode's 99 does not count
    assert np.isnan(v["collisions"][1])  # no episode of run 1 met an obstacle
    s = protocol_summary(PER, runs=2)
    assert s["runs"] == 2 and s["episodes_per_run"] == 3
    assert s["values"]["collisions"] == [6.0, None]
    assert s["stats"]["distance"] == {"mean": 3.5, "std": 1.5, "n": 2}
    assert s["stats"]["collisions"] == {"mean": 6.0, "std": 0.0, "n": 1}  # over the run that has a value
    assert s["stats"]["fall"]["mean"] == pytest.approx(0.5) and s["stats"]["fall"]["std"] == pytest.approx(1 / 6)
    one = protocol_summary(PER, runs=1)
    assert one["stats"]["distance"] == {"mean": 2.0, "std": 0.0, "n": 1}
    with pytest.raises(ValueError, match="needs 9 episodes, got 7"):
        protocol_run_values(PER, runs=3)


def test_protocol_carries_collisions_force_where_the_env_reports_it():
    per = {**PER, "collisions_force": np.array([1.0, 50.0, 3.0, 0.0, 0.0, 0.0, 0.0])}
    s = protocol_summary(per, runs=2)
    assert s["values"]["collisions_force"] == [2.0, None]
    assert summarize(per, 0.02)["collisions_force"]["mean"] == pytest.approx((1 + 3 + 0) / 3)  # met episodes
    assert "collisions_force" not in summarize(PER, 0.02)
    rows = [{"name": "a", "summary": summarize(PER, 0.02)}]
    assert "F>1N" not in markdown_table(rows, {"name": "run"}, rate_pm=False)  # no column where nobody has it
    rows.append({"name": "b", "summary": summarize(per, 0.02)})
    table = markdown_table(rows, {"name": "run"}, rate_pm=False)
    assert "collisions F>1N / ep (met)" in table.splitlines()[0] and "| a |" in table


def test_protocol_over_seeds_is_mean_and_std_of_the_seeds_run_means():
    a = protocol_summary(PER, runs=2)  # distance 3.5, collisions 6 (one run), fall 0.5
    b = protocol_summary(_episodes([7, 7, 7, 9, 9, 9], [2, 2, 2, 0, 0, 0], [1, 1, 1, 1, 1, 1], [0] * 6), runs=2)
    c = protocol_summary(_episodes([0.5] * 6, [0] * 6, [0] * 6, [1] * 6), runs=2)  # never met an obstacle
    seeds = protocol_over_seeds([a, b, c])
    assert seeds["distance"]["mean"] == pytest.approx(np.mean([3.5, 8.0, 0.5]))
    assert seeds["distance"]["std"] == pytest.approx(np.std([3.5, 8.0, 0.5]))
    assert seeds["distance"]["n"] == 3
    assert seeds["collisions"] == {"mean": 3.5, "std": 2.5, "n": 2}  # (6 + 1) / 2; seed c has no value
    assert seeds["fall"]["mean"] == pytest.approx(0.5)
    # the eval.json section groups checkpoints by (task, policy, training task)
    runs = [{"task": "thin_obstacle", "policy": "mamba", "train_task": "thin_obstacle", "run": f"r{i}/model_1.pt",
             "checkpoint": f"/x/r{i}/model_1.pt", "per_episode": {k: v.tolist() for k, v in p.items()}}
            for i, p in enumerate([PER, _episodes([7, 7, 7, 9, 9, 9], [2] * 6, [1] * 6, [0] * 6)])]
    section = protocol_report(runs, num_runs=2)
    assert [c["stats"]["distance"]["mean"] for c in section["checkpoints"]] == [3.5, 8.0]
    (group,) = section["over_seeds"]
    assert group["num_seeds"] == 2 and group["summary"]["distance"] == {"mean": 5.75, "std": 2.25, "n": 2}
    assert "collisions_force" not in section["metrics"]
    md = evaluation_markdown({"meta": {"episodes": 7, "seed": 0}, "runs": [], "aggregate": [],
                              "protocol": section})
    assert "The paper's protocol (R = 2:" in md and "| 5.75 ± 2.25 |" in md and "| 3.50 ± 1.50 |" in md


# ---------------------------------------------------------------------------------------------------------------
# --table paper --from_json
def _run(task, policy, ckpt, per, train_task="thin_obstacle", seed=None):
    return {"task": task, "policy": policy, "train_task": train_task, "run": ckpt, "checkpoint": f"/banks/{ckpt}",
            "train_seed": seed, "per_episode": {k: v.tolist() for k, v in per.items()}}


def _report(path, runs, policy_output="deterministic"):
    path.write_text(json.dumps({"meta": {"policy_output": policy_output}, "runs": runs}))
    return str(path)


def _flat(d, n=6):
    return _episodes([d] * n, [10.0] * n, [1] * n, [0] * n)


def test_table_from_json_rows_columns_and_the_papers_numbers(tmp_path, capsys):
    a = _report(tmp_path / "a.json", [_run("thin_obstacle", "mamba", "m1", _flat(10.0), seed=3),
                                      _run("dynamic_obstacle", "mamba", "m1", _flat(2.0), seed=3),
                                      _run("thin_obstacle_corridor", "mamba", "m1", _flat(1.0), seed=3)])
    b = _report(tmp_path / "b.json", [_run("thin_obstacle", "mamba", "m2", _flat(20.0), seed=4),
                                      _run("thin_obstacle_rugged", "mamba", "m2", _flat(4.0), seed=4),
                                      _run("thin_obstacle", "proprio_mlp", "p1", PER),
                                      _run("thin_obstacle", "concat", "c1", _flat(5.0), train_task="rugged")])
    out = tmp_path / "out"
    code, stdout, err = run_script_in_process("evaluate.py", "--table", "paper", "--from_json", a, b, "--runs", "2",
                                              "--out", str(out), capsys=capsys)
    assert code == 0, err
    assert "left out of the tables" in err and "thin_obstacle_corridor | mamba" in err and "concat" in err
    assert "trained with seed" not in err  # m1 and m2: seeds 3 and 4
    md = (out / "table.md").read_text()
    lines = md.splitlines()
    assert TABLE2_HEADER in lines and TABLE3_HEADER in lines
    assert table_header(["thin_obstacle"]) == TABLE2_HEADER
    # mamba: seeds 10 m and 20 m -> 15 ± 5 over the seeds; the paper's 32.4 ± 5.2 beside it
    assert "| mamba | LocoMamba | 2 | 15.00 ± 5.00 | 32.4 ± 5.2 | 10.00 ± 0.00 | — |" in lines
    # one seed: ± over its runs (distance 3.5 ± 1.5, collisions from the one run with a met episode)
    assert "| proprio_mlp | Proprio-only | 1 | 3.50 ± 1.50 | 6.1 | 6.00 ± 0.00 | — |" in lines
    # Table 3: m1 ran on dynamic_obstacle, m2 on thin_obstacle_rugged: one seed per cell of a 2-seed row
    assert ("| mamba | LocoMamba | 2 | 2.00 ± 0.00 (1 seed) | — | 10.00 ± 0.00 (1 seed) | — | 4.00 ± 0.00 (1 seed) "
            "| — | 10.00 ± 0.00 (1 seed) | — |") in lines
    assert stdout.count(TABLE2_HEADER) == 1
    result = json.loads((out / "table.json").read_text())
    t2, t3 = result["tables"]
    assert [r["policy"] for r in t2["rows"]] == ["mamba", "proprio_mlp"] and [r["policy"] for r in t3["rows"]] == [
        "mamba"]
    m = t2["rows"][0]
    assert m["checkpoints"] == ["/banks/m1", "/banks/m2"] and m["train_seeds"] == [3, 4]
    assert m["cells"]["thin_obstacle"]["distance"] == {"mean": 15.0, "std": 5.0, "n": 2, "seeds": 2,
                                                       "std_over": "seeds"}
    assert m["paper"]["thin_obstacle"]["distance"] == [32.4, 5.2]
    assert t3["rows"][0]["cells"]["thin_obstacle_rugged"]["distance"] == {"mean": 4.0, "std": 0.0, "n": 2,
                                                                           "seeds": 1, "std_over": "runs"}
    assert result["meta"]["runs"] == 2 and len(result["meta"]["sources"]) == 2
    # never overwritten: a second table goes to table_1.*
    code, _, err = run_script_in_process("evaluate.py", "--table", "paper", "--from_json", a, "--runs", "2",
                                         "--out", str(out), capsys=capsys)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["table.json", "table.md", "table_1.json", "table_1.md"]
    assert (out / "table.md").read_text() == md


def test_the_papers_numbers_are_only_the_known_ones():
    known = {(p, t, m): v for p, row in PAPER_RESULTS.items() for t, cells in row.items() if t != "row"
             for m, v in cells.items() if v is not None}
    assert known == {("mamba", "thin_obstacle", "distance"): (32.4, 5.2),
                     ("transformer", "thin_obstacle", "distance"): (24.9, None),
                     ("proprio_mlp", "thin_obstacle", "distance"): (6.1, None)}
    same = paper_tables([_run("thin_obstacle", "mamba", "a", _flat(1.0), seed=3),
                         _run("thin_obstacle", "mamba", "b", _flat(2.0), seed=3)], num_runs=2)
    assert same["notes"] == ["mamba: 2 checkpoints were trained with seed 3, yet count as seeds: /banks/a, /banks/b"]
    with pytest.raises(ValueError, match="no evaluation of a checkpoint trained on thin_obstacle"):
        paper_tables([_run("rugged", "mamba", "m1", _flat(1.0))])


def _error(capsys, *args):
    code, _, err = run_script_in_process("evaluate.py", *args, capsys=capsys)
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert code == 2 and len(lines) == 1, err
    return lines[0]


def test_table_and_protocol_refuse_bad_input_in_one_line(tmp_path, capsys):
    one = _report(tmp_path / "one.json", [_run("thin_obstacle", "mamba", "m1", _flat(10.0))])
    again = _report(tmp_path / "again.json", [_run("thin_obstacle", "mamba", "m1", _flat(11.0))])
    stoch = _report(tmp_path / "stoch.json", [_run("thin_obstacle", "mamba", "m9", _flat(1.0))], "stochastic")
    (tmp_path / "bad.json").write_text("{")
    assert "twice" in _error(capsys, "--table", "paper", "--from_json", one, again, "--runs", "2")
    assert "needs 30 episodes, got 6" in _error(capsys, "--table", "paper", "--from_json", one)
    assert "mix policy outputs" in _error(capsys, "--table", "paper", "--from_json", one, stoch, "--runs", "2")
    assert "not a JSON file" in _error(capsys, "--table", "paper", "--from_json", str(tmp_path / "bad.json"))
    assert "does not exist" in _error(capsys, "--table", "paper", "--from_json", str(tmp_path / "nope.json"))
    assert "--episodes" in _error(capsys, "--table", "paper", "--from_json", one, "--episodes", "4")
    assert "--table only" in _error(capsys, one)
    assert "pass --table paper" in _error(capsys, "--from_json", "--checkpoint", one)
    assert "needs checkpoints" in _error(capsys, "--table", "paper")
    assert "not --protocol episodes" in _error(capsys, "--table", "paper", one, "--protocol", "episodes")
    assert "pass --protocol paper" in _error(capsys, "--runs", "3", "--device", "cpu")
    assert "--episodes >= 30" in _error(capsys, "--protocol", "paper", "--episodes", "20", "--device", "cpu")
    assert not list(tmp_path.glob("table*"))
