"""Evaluation (episode accounting, metrics, scripts/evaluate.py) and learning curves (scripts/plot.py)."""

from __future__ import annotations

import glob
import json
import math
import os

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error as _one_line_error
from conftest import run_script as run

from loco_warp.cli import unique_paths
from loco_warp.evaluation import EpisodeRecorder, aggregate, episode_quotas, run_episodes, summarize
from loco_warp.plotting import curve_x, mean_band
from loco_warp.runs import chain_runs, find_runs, group_runs, read_run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = ["--set", "env.episode_length=40"]
TABLE2_HEADER = "| policy | paper's row | seeds | distance [m] | paper | collisions | paper |"


# ---------------------------------------------------------------------------------------------------------------
# Accounting on synthetic streams (no env)
def test_quotas_sum_to_the_episodes_and_differ_by_at_most_one():
    for e, n in [(7, 3), (6, 4), (4, 4), (3, 5), (256, 256), (1000, 16)]:
        q = episode_quotas(e, n)
        assert q.shape == (n,) and int(q.sum()) == e and int(q.max() - q.min()) <= 1


def _synthetic_stream(num_envs, steps, seed):
    """Random episode ends; each episode's value is a unique id env * 1000 + its number within the env."""
    g = np.random.default_rng(seed)
    done = g.random((steps, num_envs)) < 0.3
    number = np.cumsum(done, axis=0) - done  # episode number at each step, per env
    return done, number


def test_recorder_counts_each_envs_first_episodes_exactly_once():
    n, e = 3, 7
    done, number = _synthetic_stream(n, 200, seed=0)
    rec = EpisodeRecorder(episode_quotas(e, n))
    quota = episode_quotas(e, n).numpy()
    for t in range(done.shape[0]):
        ids = torch.tensor(np.arange(n) * 1000 + number[t], dtype=torch.float32)
        # Noise on the steps where an env is not done must never be recorded.
        ids = torch.where(torch.tensor(done[t]), ids, torch.full_like(ids, -1.0))
        rec.add({"done": torch.tensor(done[t]), "id": ids})
        ended = np.cumsum(done[: t + 1], axis=0)[-1]
        assert rec.complete == bool((ended >= quota).all())
        if rec.complete:
            break
    assert rec.complete
    out = rec.result()
    assert len(out["id"]) == e
    expected = [i * 1000 + k for i in range(n) for k in range(quota[i])]  # the first quota[i] episodes of env i
    assert out["id"].tolist() == expected
    assert out["env"].tolist() == [i for i in range(n) for _ in range(quota[i])]
    assert out["index"].tolist() == [k for i in range(n) for k in range(quota[i])]


def test_recorder_ignores_episodes_past_the_quota_and_refuses_early_results():
    rec = EpisodeRecorder(episode_quotas(2, 2))
    with pytest.raises(RuntimeError):
        rec.result()
    rec.add({"done": torch.tensor([True, False]), "x": torch.tensor([1.0, 9.0])})
    rec.add({"done": torch.tensor([True, False]), "x": torch.tensor([2.0, 9.0])})  # env 0 past its quota
    assert not rec.complete
    rec.add({"done": torch.tensor([True, True]), "x": torch.tensor([3.0, 4.0])})
    assert rec.complete and rec.result()["x"].tolist() == [1.0, 4.0]


class _FakeEnv:
    """Episodes of random lengths per env (no physics); it keeps the true length of every episode it ended, so the
    test sees whether run_episodes reports whole episodes, each once."""

    def __init__(self, num_envs, max_len=12, seed=0):
        self.num_envs, self.device, self.max_episode_length = num_envs, "cpu", max_len
        self.g = torch.Generator().manual_seed(seed)
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long)
        self.target = self._draw()
        self.number = torch.zeros(num_envs, dtype=torch.long)
        self.ended: dict[tuple[int, int], int] = {}  # (env, episode number) -> length
        self.steps = 0

    def _draw(self):
        return torch.randint(1, self.max_episode_length + 1, (self.num_envs,), generator=self.g)

    def get_observations(self):
        return torch.zeros(self.num_envs, 1)

    def step(self, actions):
        self.steps += 1
        self.episode_length_buf += 1
        dones = self.episode_length_buf >= self.target
        extras = {"time_outs": dones & (self.target == self.max_episode_length)}
        if dones.any():
            for i in dones.nonzero().view(-1).tolist():
                self.ended[(i, int(self.number[i]))] = int(self.episode_length_buf[i])
            extras["episodes"] = {"done": dones, "length": self.episode_length_buf.clone(), "number": self.number}
            self.number = self.number + dones.long()
            self.episode_length_buf = torch.where(dones, 0, self.episode_length_buf)
            self.target = torch.where(dones, self._draw(), self.target)
        return self.get_observations(), torch.zeros(self.num_envs), dones, extras


class _Policy:
    def __init__(self):
        self.resets = 0

    def __call__(self, obs):
        return obs

    def reset(self, dones):
        self.resets += 1


def test_run_episodes_reports_whole_episodes_exactly_once():
    env, policy = _FakeEnv(4, seed=3), _Policy()
    out = run_episodes(env, policy, 10)
    assert policy.resets == env.steps  # the policy's state is reset after every step
    quota = episode_quotas(10, 4).tolist()
    got = {(int(i), int(k)): int(n) for i, k, n in zip(out["env"], out["index"], out["length"], strict=True)}
    assert len(got) == 10 and out["number"].tolist() == out["index"].tolist()
    assert got == {(i, k): env.ended[(i, k)] for i in range(4) for k in range(quota[i])}  # whole lengths
    assert all(bool(t) == (n == 12) for t, n in zip(out["time_out"], out["length"], strict=True))
    # It stopped at the step where the last env reached its quota.
    assert env.steps == max(sum(env.ended[(i, k)] for k in range(quota[i])) for i in range(4))


def test_run_episodes_reports_progress_every_n_steps_and_at_the_end():
    env, calls = _FakeEnv(4, seed=3), []
    run_episodes(env, _Policy(), 10, progress=lambda done, wanted, steps: calls.append((done, wanted, steps)),
                 progress_every=5)
    assert [c[2] for c in calls] == [*range(5, env.steps, 5), env.steps]  # every 5 steps, and once at the end
    assert calls[-1] == (10, 10, env.steps)
    assert all(wanted == 10 for _, wanted, _ in calls)
    assert [c[0] for c in calls] == sorted(c[0] for c in calls)


def test_run_episodes_needs_fresh_episodes():
    env = _FakeEnv(2)
    env.step(None)
    env.episode_length_buf[:] = 1
    with pytest.raises(ValueError, match="freshly built"):
        run_episodes(env, _Policy(), 2)


def test_summary_counts_collisions_over_episodes_that_met_an_obstacle():
    per = {
        "return": np.array([1.0, 2.0, 3.0, 6.0]),
        "distance": np.array([1.0, 2.0, 0.5, 4.0]),
        "length": np.array([50.0, 100.0, 25.0, 200.0]),
        "collisions": np.array([0.0, 4.0, 0.0, 8.0]),
        "met_obstacle": np.array([0.0, 1.0, 1.0, 1.0]),
        "fall": np.array([1.0, 0.0, 0.0, 0.0]),
        "time_out": np.array([0.0, 0.0, 0.0, 1.0]),
    }
    s = summarize(per, control_dt=0.02)
    assert s["collisions"]["mean"] == pytest.approx(4.0) and s["collisions"]["n"] == 3  # (4 + 0 + 8) / 3
    assert s["collisions"]["std"] == pytest.approx(np.std([4.0, 0.0, 8.0]))
    assert s["fall"]["mean"] == 0.25 and s["met_obstacle"]["mean"] == 0.75 and s["time_out"]["mean"] == 0.25
    assert s["speed"]["mean"] == pytest.approx(1.0)  # every episode walked 1 m/s
    assert s["return"]["mean"] == 3.0 and s["return"]["std"] == pytest.approx(np.std([1, 2, 3, 6]))
    none = summarize({**per, "met_obstacle": np.zeros(4), "collisions": np.zeros(4)}, 0.02)
    assert none["collisions"]["mean"] is None and none["collisions"]["n"] == 0


def test_aggregate_is_mean_and_std_of_run_means():
    a = {"return": {"mean": 1.0, "std": 5.0, "n": 4}, "collisions": {"mean": None, "std": None, "n": 0}}
    b = {"return": {"mean": 3.0, "std": 5.0, "n": 4}, "collisions": {"mean": 2.0, "std": 1.0, "n": 2}}
    agg = aggregate([a, b])
    assert agg["return"] == {"mean": 2.0, "std": 1.0, "n": 2}
    assert agg["collisions"] == {"mean": 2.0, "std": 0.0, "n": 1}


def test_unique_paths_never_reuse_a_name(tmp_path):
    assert unique_paths(str(tmp_path), "eval", [".json", ".md"]) == [str(tmp_path / "eval.json"),
                                                                      str(tmp_path / "eval.md")]
    (tmp_path / "eval.md").write_text("x")
    assert unique_paths(str(tmp_path), "eval", [".json", ".md"])[0] == str(tmp_path / "eval_1.json")


def test_find_runs_follows_symlinked_run_folders(tmp_path):
    for name in ("a", "b"):
        (tmp_path / "runs" / name).mkdir(parents=True)
        (tmp_path / "runs" / name / "events.out.tfevents.1").write_text("")
    (tmp_path / "cmp").mkdir()
    os.symlink(tmp_path / "runs" / "b", tmp_path / "cmp" / "seed_b")
    (tmp_path / "cmp" / "empty").mkdir()
    assert find_runs([str(tmp_path / "cmp")]) == [str(tmp_path / "cmp" / "seed_b")]
    assert find_runs([str(tmp_path / "runs"), str(tmp_path / "runs" / "a")]) == [
        str(tmp_path / "runs" / n) for n in ("a", "b")]  # each run once, in order
    with pytest.raises(ValueError, match="no tensorboard run"):
        find_runs([str(tmp_path / "cmp" / "empty")])


def _fake_run(path, iterations, value, resumed_from=None, num_envs=4):
    """A run folder with config.json and an event file logging ``Episode/return = value + it`` per iteration."""
    from torch.utils.tensorboard import SummaryWriter

    os.makedirs(path)
    cfg = {"task": "thin_walls", "policy": "mamba", "env": {"num_envs": num_envs},
           "rsl_rl": {"num_steps_per_env": 24}}
    if resumed_from:
        cfg["resumed_from"] = resumed_from
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(cfg, f)
    w = SummaryWriter(log_dir=str(path))
    for it in iterations:
        w.add_scalar("Episode/return", value + it, it)
    w.close()


def test_a_resumed_run_continues_its_parents_curve(tmp_path):
    _fake_run(tmp_path / "a", range(0, 6), 0.0)  # iterations 0..5, checkpoint at 3, machine lost after 5
    # (a's points after the checkpoint were not carried into b, so the chain drops them)
    _fake_run(tmp_path / "b", range(4, 8), 100.0,  # resumed from model_3.pt: goes on at iteration 4
              {"run": "a", "iteration": 3, "wall_clock_s": 500.0, "checkpoint": "a/model_3.pt"})
    _fake_run(tmp_path / "c", range(0, 2), 7.0)  # unrelated
    b = read_run(str(tmp_path / "b"))
    assert b["curves"]["Episode/return"][1].min() >= 500.0  # its clock goes on from the checkpoint's
    runs = chain_runs([read_run(str(tmp_path / n)) for n in ("a", "b", "c")])
    assert [r["name"] for r in runs] == ["a", "c"] and runs[0]["chained"] == ["a", "b"]
    x, t, v = runs[0]["curves"]["Episode/return"]
    assert (x / 96).tolist() == [1, 2, 3, 4, 5, 6, 7, 8]  # (iteration + 1) x 4 envs x 24 steps, each once
    assert v.tolist() == [0, 1, 2, 3, 104, 105, 106, 107]  # a's points to iteration 3, then b's
    assert t[4] >= 500.0 and np.all(np.diff(t) >= 0)
    assert chain_runs([b])[0]["curves"]["Episode/return"][2].tolist() == [104, 105, 106, 107]  # alone


def test_the_iteration_axis_lines_up_runs_of_different_env_counts(tmp_path):
    _fake_run(tmp_path / "a", range(0, 4), 0.0)  # 4 envs x 24 steps an iteration
    _fake_run(tmp_path / "b", range(0, 4), 0.0, num_envs=16)
    a, b = (read_run(str(tmp_path / n)) for n in ("a", "b"))
    tag = "Episode/return"
    assert curve_x(a, tag, "env_steps").tolist() == [96, 192, 288, 384]
    assert curve_x(b, tag, "env_steps").tolist() == [384, 768, 1152, 1536]
    assert curve_x(a, tag, "iterations").tolist() == curve_x(b, tag, "iterations").tolist() == [1, 2, 3, 4]
    assert np.all(np.diff(curve_x(b, tag, "wall_clock")) >= 0)
    with pytest.raises(ValueError, match="not one of"):
        curve_x(a, tag, "minutes")


def test_a_run_resumed_several_times_is_one_curve(tmp_path):
    """Each segment resumed from the one before (a -> b -> c -> d): every segment joins, in order."""
    _fake_run(tmp_path / "a", range(0, 3), 0.0)
    for parent, name, first, value in (("a", "b", 3, 100.0), ("b", "c", 5, 200.0), ("c", "d", 7, 300.0)):
        _fake_run(tmp_path / name, range(first, first + 2), value,
                  {"run": parent, "iteration": first - 1, "wall_clock_s": 10.0 * first, "checkpoint": "x.pt"})
    runs = chain_runs([read_run(str(tmp_path / n)) for n in ("d", "c", "b", "a")])  # any order
    assert len(runs) == 1 and runs[0]["chained"] == ["a", "b", "c", "d"]
    x, _, v = runs[0]["curves"]["Episode/return"]
    assert (x / 96).tolist() == list(range(1, 10))
    assert v.tolist() == [0, 1, 2, 103, 104, 205, 206, 307, 308]


def test_mean_band_over_curves_with_different_x():
    x, m, s = mean_band([(np.array([0.0, 2.0, 4.0]), np.array([0.0, 2.0, 4.0])),
                         (np.array([1.0, 3.0]), np.array([3.0, 5.0]))])
    assert x.tolist() == [1.0, 2.0, 3.0]  # the common range, on the union of the x values
    assert m.tolist() == [2.0, 3.0, 4.0] and s.tolist() == [1.0, 1.0, 1.0]


def test_met_obstacle_flags_episodes_that_reached_the_nearest_obstacle():
    from conftest import make_env

    from loco_warp.math_utils import quat_rotate

    env = make_env("thin_walls", 3, play=True, domain_rand__enabled=False, camera__enabled=False)
    n = env.num_envs
    xform, half = env.sim.obstacle_state()  # [N, K, 7], [N, K, 3]
    k = xform.shape[1]
    # Front face = the smallest x over the 8 corners of each (rotated) box, nearest active one per env.
    signs = torch.tensor([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=torch.float32)
    offsets = quat_rotate(xform[:, :, None, 3:].expand(n, k, 8, 4).reshape(-1, 4),
                          (signs * half[:, :, None, :]).reshape(-1, 3)).view(n, k, 8, 3)
    front = (xform[:, :, None, 0] + offsets[..., 0]).min(-1).values - env.origin[:, None, 0]
    nearest = torch.where(env.obstacle_active, front, torch.full_like(front, 1e9)).min(1).values
    assert env.obstacle_active.any(1).all() and (nearest > 0.5).all()
    env.collisions.zero_()
    env.collisions_force.zero_()
    env.sim.joint_q[:, 0] = env.origin[:, 0] + nearest + torch.tensor([-0.4, -0.2, 2.0])  # short / within 0.3 / past
    assert env._met_obstacle().tolist() == [False, True, True]
    env.collisions[0] = 1.0  # a body on the ground is no obstacle met
    assert env._met_obstacle().tolist() == [False, True, True]
    env.collisions_force[0] = 1.0  # an obstacle touched always counts
    assert env._met_obstacle().tolist() == [True, True, True]


# ---------------------------------------------------------------------------------------------------------------
# Scripts end to end (two tiny seeds of one policy)
def _train_two_seeds(root, task: str, iterations: int) -> tuple:
    """Two tiny proprio_mlp runs (seeds 1, 2, 4 envs) of ``task`` under ``root``; ``(root, [run folders])``."""
    for seed in (1, 2):
        r = run("train.py", "--task", task, "--num_envs", "4", "--max_iterations", str(iterations), "--device",
                "cpu", "--policy", "proprio_mlp", "--seed", str(seed), "--run_name", f"s{seed}", "--log_root",
                str(root), *FAST)
        assert r.returncode == 0, r.stderr[-3000:]
    runs = sorted(glob.glob(str(root / task / "*")))
    assert len(runs) == 2
    return root, runs


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return _train_two_seeds(tmp_path_factory.mktemp("logs"), "thin_walls", 2)


def _check_run(run, episodes, num_envs):
    per = run["per_episode"]
    assert len(per["length"]) == episodes == run["episodes"]
    pairs = list(zip(per["env"], per["index"], strict=True))
    assert len(set(pairs)) == episodes  # no episode counted twice
    quota = episode_quotas(episodes, num_envs).tolist()
    assert [sum(1 for e, _ in pairs if e == i) for i in range(num_envs)] == quota
    for i in range(num_envs):  # consecutive episodes from the env's start
        assert sorted(k for e, k in pairs if e == i) == list(range(quota[i]))
    for length, fall, stuck, nan, time_out in zip(per["length"], per["fall"], per["stuck"], per["nan"],
                                                   per["time_out"], strict=True):
        # Each episode ran to its end: one termination cause, or the time-out at exactly the episode length.
        assert length >= 1 and length <= 40 and fall + stuck + nan + time_out == 1
        assert (length == 40) if time_out else True
    s = run["summary"]
    assert s["return"]["mean"] == pytest.approx(np.mean(per["return"]))
    assert s["fall"]["mean"] == pytest.approx(np.mean(per["fall"]))
    met = np.array(per["met_obstacle"]) > 0.5
    assert s["collisions"]["n"] == int(met.sum())
    if met.any():
        assert s["collisions"]["mean"] == pytest.approx(np.array(per["collisions"])[met].mean())
    speed = np.array(per["distance"]) / (np.array(per["length"]) * run["control_dt"])
    assert s["speed"]["mean"] == pytest.approx(speed.mean())


def test_evaluate_names_the_reward_its_returns_are_under(seeds, tmp_path):
    _, runs = seeds
    r = run("evaluate.py", "--checkpoint", runs[0], "--episodes", "2", "--num_envs", "2", "--device", "cpu",
            "--out", str(tmp_path), "--trace", *FAST, "--set", "env.reward_preset=locotransformer")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "trained with reward preset 'learnable'" in r.stderr
    (rr,) = json.loads((tmp_path / "eval.json").read_text())["runs"]
    assert (rr["reward_preset"], rr["train_reward_preset"]) == ("locotransformer", "learnable")
    md = (tmp_path / "eval.md").read_text()
    assert "| return under |" in md and "heading error [deg]" in md
    # --trace: the time course (an episode's last step is not seen: the env has reset it by then)
    assert 0.5 < rr["trace"][0]["running"] <= 1.0 and rr["trace"][0]["heading"] is not None
    assert abs(rr["trace"][0]["yaw"]) <= rr["trace"][0]["heading"] + 1e-6 and "yaw [deg], + left" in md
    assert all(0.0 <= row["running"] <= 1.0 for row in rr["trace"]) and "Time course of thin_walls" in md


def test_evaluate_two_seeds_exact_episodes_and_aggregate(seeds, tmp_path):
    _, runs = seeds
    r = run("evaluate.py", "--checkpoint", *runs, "--episodes", "6", "--num_envs", "4", "--device", "cpu",
            "--out", str(tmp_path), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((tmp_path / "eval.json").read_text())
    md = (tmp_path / "eval.md").read_text()
    assert len(report["runs"]) == 2
    for rr in report["runs"]:
        assert rr["task"] == "thin_walls" and rr["policy"] == "proprio_mlp"  # the training task by default
        _check_run(rr, 6, 4)
        assert rr["reward_preset"] == rr["train_reward_preset"] == "learnable"
        assert f"{rr['summary']['return']['mean']:.2f} ± {rr['summary']['return']['std']:.2f}" in md
    (agg,) = report["aggregate"]
    assert agg["num_runs"] == 2
    means = [rr["summary"]["distance"]["mean"] for rr in report["runs"]]
    assert agg["summary"]["distance"]["mean"] == pytest.approx(np.mean(means))
    assert agg["summary"]["distance"]["std"] == pytest.approx(np.std(means))
    assert "Over runs" in md and f"{agg['summary']['distance']['mean']:.2f} ±" in md
    assert "| thin_walls | proprio_mlp |" in r.stdout  # the printed table


def test_evaluate_zero_shot_on_rugged_and_refused_when_spaces_differ(seeds, tmp_path):
    _, runs = seeds
    (tmp_path / "eval.json").write_text("{}")  # an earlier result must be kept
    r = run("evaluate.py", "--checkpoint", runs[0], "--task", "rugged", "--episodes", "2", "--num_envs", "2",
            "--device", "cpu", "--out", str(tmp_path), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "eval.json").read_text() == "{}"
    (rr,) = json.loads((tmp_path / "eval_1.json").read_text())["runs"]
    assert rr["task"] == "rugged" and rr["train_task"] == "thin_walls"
    _check_run(rr, 2, 2)
    assert rr["summary"]["met_obstacle"]["mean"] == 0.0 and rr["summary"]["collisions"]["mean"] is None
    # Other depth stack: refused while checking every task up front, before evaluating the first one.
    r = run("evaluate.py", "--checkpoint", runs[0], "--task", "thin_walls", "rugged", "--episodes", "2",
            "--num_envs", "1", "--device", "cpu", "--out", str(tmp_path), "--set", "env.camera.stack=2")
    _one_line_error(r, "trained with observations", "rugged")
    assert sorted(os.listdir(tmp_path)) == ["eval.json", "eval_1.json", "eval_1.md"]


@pytest.fixture(scope="module")
def paper_seeds(tmp_path_factory):
    """Two tiny proprio_mlp runs (seeds 1, 2) trained on thin_obstacle, the task the paper's tables are about."""
    return _train_two_seeds(tmp_path_factory.mktemp("paper_logs"), "thin_obstacle", 1)


def test_table_paper_from_two_tiny_banks_and_again_from_their_eval_json(paper_seeds, tmp_path):
    """evaluate.py --table paper on a bank folder and a run folder (two seeds of proprio_mlp), 1 run of 3 of 4
    episodes each: eval.json's protocol section beside the per-episode statistics, and Table 2's row."""
    _, runs = paper_seeds
    bank = tmp_path / "pretrained" / "thin_obstacle" / "proprio_mlp"
    r = run("bank.py", runs[0], "--into", str(bank), "--where", "CPU")
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "out"
    r = run("evaluate.py", "--table", "paper", str(bank), runs[1], "--task", "thin_obstacle", "--runs", "1",
            "--episodes", "4", "--num_envs", "4", "--device", "cpu", "--out", str(out), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((out / "eval.json").read_text())
    assert report["meta"]["protocol"] == "paper" and len(report["runs"]) == 2
    for rr in report["runs"]:
        _check_run(rr, 4, 4)  # today's per-episode statistics are all still there
    assert [rr["train_seed"] for rr in report["runs"]] == [1, 2]
    proto = report["protocol"]
    assert proto["runs"] == 1 and proto["episodes_per_run"] == 3
    for c, rr in zip(proto["checkpoints"], report["runs"], strict=True):
        per = rr["per_episode"]
        assert c["checkpoint"] == rr["checkpoint"]
        assert c["values"]["distance"] == [pytest.approx(np.mean(per["distance"][:3]))]  # the first 3 episodes
        assert c["values"]["fall"] == [pytest.approx(np.mean(per["fall"][:3]))]
    (group,) = proto["over_seeds"]
    seed_means = [c["stats"]["distance"]["mean"] for c in proto["checkpoints"]]
    assert group["num_seeds"] == 2
    assert group["summary"]["distance"]["mean"] == pytest.approx(np.mean(seed_means))
    assert group["summary"]["distance"]["std"] == pytest.approx(np.std(seed_means))
    md = (out / "eval.md").read_text()
    assert "Per run (± = std over episodes" in md and "The paper's protocol (R = 1:" in md
    d = group["summary"]["distance"]
    table = (out / "table.md").read_text().splitlines()
    assert TABLE2_HEADER in table  # the committed format
    assert any(ln.startswith(f"| proprio_mlp | Proprio-only | 2 | {d['mean']:.2f} ± {d['std']:.2f} | 6.1 | ")
               for ln in table), table
    assert "(no checkpoint trained on thin_obstacle was evaluated on dynamic_obstacle, thin_obstacle_rugged)" in table
    # the same tables from the eval.json, no episode run
    r = run("evaluate.py", "--table", "paper", "--from_json", str(out / "eval.json"), "--runs", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    first, second = (json.loads((out / f).read_text()) for f in ("table.json", "table_1.json"))
    assert first["tables"] == second["tables"]


def test_plot_writes_curves_for_one_and_for_two_runs(seeds, tmp_path):
    from PIL import Image

    root, runs = seeds
    r = run("plot.py", runs[0], "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "proprio_mlp on thin_walls: 1 run(s)" in r.stdout
    r = run("plot.py", str(root), "--out", str(tmp_path))  # a folder holding both runs; the first PNGs are kept
    assert r.returncode == 0, r.stderr[-3000:]
    assert "proprio_mlp on thin_walls: 2 run(s)" in r.stdout
    for suffix in ("", "_1"):
        for axis in ("env_steps", "wall_clock", "iterations"):
            im = np.asarray(Image.open(tmp_path / f"curves_{axis}{suffix}.png").convert("L"))
            assert im.shape[1] > 500 and np.unique(im).size > 10, (axis, suffix)  # not blank
    _one_line_error(run("plot.py", str(tmp_path)), "no tensorboard run")


def test_stochastic_evaluation_samples_and_says_so(seeds, tmp_path):
    from loco_warp.evaluation import StochasticPolicy

    class Mean:  # a stand-in rsl-rl policy: mean 0, or a sample when asked for one
        resets = 0

        def __call__(self, obs, stochastic_output=False):
            return torch.randn(3) if stochastic_output else torch.zeros(3)

        def reset(self, dones=None):
            Mean.resets += 1

    sp = StochasticPolicy(Mean())
    assert not torch.equal(sp(None), sp(None))
    sp.reset(None)
    assert Mean.resets == 1
    _, runs = seeds
    r = run("evaluate.py", "--checkpoint", runs[0], "--episodes", "2", "--num_envs", "2", "--device", "cpu",
            "--out", str(tmp_path), "--stochastic", *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((tmp_path / "eval.json").read_text())
    assert report["meta"]["policy_output"] == "stochastic"
    assert "stochastic policy" in (tmp_path / "eval.md").read_text()
    _check_run(report["runs"][0], 2, 2)


def test_noise_scale_scales_the_policys_action_std_and_refuses_bad_values():
    from loco_warp.evaluation import StochasticPolicy
    from loco_warp.models.distributions import TanhGaussianDistribution

    class Policy:  # an rsl-rl policy with the tanh-Gaussian head: samples from its distribution
        def __init__(self):
            self.distribution = TanhGaussianDistribution(12, init_std=0.2)

        def __call__(self, obs, stochastic_output=False):
            self.distribution.update(torch.zeros(4096, 12))
            return self.distribution.sample() if stochastic_output else torch.zeros(4096, 12)

        def reset(self, dones=None):
            pass

    torch.manual_seed(0)
    full = StochasticPolicy(Policy())(None)
    torch.manual_seed(0)
    half = StochasticPolicy(Policy(), noise_scale=0.5)(None)
    # tanh(u) with u ~ N(0, s): at s = 0.2 and 0.1 the spread of atanh(a) is the std itself
    assert torch.atanh(full).std().item() == pytest.approx(0.2, rel=0.03)
    assert torch.atanh(half).std().item() == pytest.approx(0.1, rel=0.03)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="noise_scale"):
            StochasticPolicy(Policy(), noise_scale=bad)

    class NoHead:
        def __call__(self, obs, stochastic_output=False):
            return torch.zeros(1)

    with pytest.raises(ValueError, match="log-std"):
        StochasticPolicy(NoHead(), noise_scale=0.5)
    _one_line_error(run("evaluate.py", "--noise_scale", "0", "--device", "cpu"), "--noise_scale")
    _one_line_error(run("play.py", "--noise_scale", "-2", "--device", "cpu"), "--noise_scale")


def test_bank_keeps_the_newest_checkpoint_and_the_whole_curve_of_a_resumed_run(seeds, tmp_path):
    _, runs = seeds
    bank = tmp_path / "pretrained" / "thin_walls" / "proprio_mlp"
    r = run("bank.py", runs[0], "--into", str(bank), "--where", "CPU")
    assert r.returncode == 0, r.stderr[-3000:]
    assert [os.path.basename(p) for p in glob.glob(str(bank / "model_*.pt"))] == ["model_1.pt"]
    # resume from the bank folder, then bank the continuation: one checkpoint, two segments, one curve
    child = tmp_path / "logs" / "child"
    r = run("train.py", "--task", "thin_walls", "--num_envs", "4", "--max_iterations", "2", "--device", "cpu",
            "--policy", "proprio_mlp", "--checkpoint", str(bank), "--log_dir", str(child), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    r = run("bank.py", str(child), "--into", str(bank), "--where", "CPU, resumed")
    assert r.returncode == 0, r.stderr[-3000:]
    assert [os.path.basename(p) for p in glob.glob(str(bank / "model_*.pt"))] == ["model_3.pt"]
    record = json.loads((bank / "record.json").read_text())
    assert [(e["iteration_from"], e["iteration_to"], e["where"]) for e in record] == [(0, 1, "CPU"),
                                                                                      (1, 3, "CPU, resumed")]
    # model_1 of the fresh run holds iterations 0 and 1, the resumed run ran 2 and 3: 4 updates of 4 envs
    steps_per_env = json.loads((child / "config.json").read_text())["rsl_rl"]["num_steps_per_env"]
    assert [e["updates"] for e in record] == [2, 2]
    assert f"In all: 4 PPO iterations, {4 * 4 * steps_per_env:,} env-steps." in (bank / "RECORD.md").read_text()
    chained = chain_runs([read_run(d) for d in find_runs([str(bank)])])
    assert len(chained) == 1 and chained[0]["chained"] == [os.path.basename(runs[0]), "child"]
    assert chained[0]["bank"] == "proprio_mlp" and read_run(runs[0])["bank"] is None  # a run outside a bank
    (label,) = group_runs(chained, by="run")
    assert label.startswith(f"proprio_mlp: {os.path.basename(runs[0])} (proprio_mlp on thin_walls)")
    steps = chained[0]["curves"]["Episode/return"][0] if "Episode/return" in chained[0]["curves"] else None
    assert steps is None or (np.diff(steps) > 0).all()
    # a corrupt source is refused in one line and the bank is left as it was
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model_9.pt").write_bytes(b"not a checkpoint")
    (bad / "config.json").write_text((child / "config.json").read_text())
    _one_line_error(run("bank.py", str(bad), "--into", str(bank), "--where", "CPU"), "model_9.pt")
    assert [os.path.basename(p) for p in glob.glob(str(bank / "model_*.pt"))] == ["model_3.pt"]


def test_release_bank_keeps_the_weights_only_and_resumes_with_a_fresh_optimizer(seeds, tmp_path):
    import torch

    _, runs = seeds
    full, release = tmp_path / "full", tmp_path / "release"
    for bank, extra in ((full, []), (release, ["--release"])):
        r = run("bank.py", runs[1], "--into", str(bank), "--where", "CPU", *extra)
        assert r.returncode == 0, r.stderr[-3000:]
    (f,), (g,) = glob.glob(str(full / "model_*.pt")), glob.glob(str(release / "model_*.pt"))
    a, b = (torch.load(p, weights_only=False, map_location="cpu") for p in (f, g))
    assert "optimizer_state_dict" in a and "optimizer_state_dict" not in b
    assert set(b) == set(a) - {"optimizer_state_dict"} and b["iter"] == a["iter"]
    for part in ("actor_state_dict", "critic_state_dict"):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part])
    assert os.path.getsize(g) < os.path.getsize(f)
    assert json.loads((release / "record.json").read_text())[-1]["release"] is True
    assert "weights only" in (release / "RECORD.md").read_text()
    r = run("train.py", "--task", "thin_walls", "--num_envs", "4", "--max_iterations", "1", "--device", "cpu",
            "--policy", "proprio_mlp", "--checkpoint", str(release), "--log_dir", str(tmp_path / "cont"), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "holds the weights only (no optimizer state): the optimizer starts fresh" in r.stderr
    assert glob.glob(str(tmp_path / "cont" / "model_*.pt"))


def test_the_trace_averages_each_episode_step_over_the_counted_episodes_running_there():
    from types import SimpleNamespace

    from loco_warp.evaluation import StepTrace, trace_markdown

    n = 3
    env = SimpleNamespace(episode_length_buf=torch.zeros(n, dtype=torch.long), heading=torch.zeros(n),
                          base_lin_vel_world=torch.zeros(n, 3), progress=torch.zeros(n), obstacle_force=torch.zeros(n),
                          cfg=SimpleNamespace(terminations=SimpleNamespace(collision_force=1.0)))
    trace = StepTrace(max_episode_length=4, device="cpu")
    counting = torch.tensor([True, True, False])  # env 2 reached its quota: never traced
    for t in (1, 2):
        env.episode_length_buf = torch.tensor([t, t if t == 1 else 0, t])  # env 1 ended at step 2 (reset: 0)
        env.heading = torch.tensor([math.pi / 2, -math.pi / 2, 1.0]) * t
        env.base_lin_vel_world[:, 0] = torch.tensor([0.5, 1.5, 9.0])
        env.progress = torch.tensor([1.0, 3.0, 9.0]) * t
        env.obstacle_force = torch.tensor([0.0, 5.0, 5.0])
        trace.add(env, counting)
    step1, step2 = trace.rows(episodes=2, bin_steps=1)[:2]
    assert step1 == {"steps": "1-1", "running": 1.0, "heading": 90.0, "yaw": 0.0, "forward_speed": 1.0,
                     "distance": 2.0, "obstacle_contact": 0.5}  # one turned left, one right: no net side
    assert step2 == {"steps": "2-2", "running": 0.5, "heading": 180.0, "yaw": 180.0, "forward_speed": 0.5,
                     "distance": 2.0, "obstacle_contact": 0.0}
    assert trace.rows(episodes=2, bin_steps=1)[3]["heading"] is None  # nobody ran step 4
    assert trace.rows(episodes=2, bin_steps=2)[0]["heading"] == pytest.approx((90 + 90 + 180) / 3, abs=1e-3)
    assert "| 1-1 | 1.00 | 90.00 | 0.00 |" in trace_markdown([step1])


def test_bank_links_a_segment_resumed_from_a_run_banked_under_another_name(tmp_path):
    """A run resumed from its parent's own run folder (``resumed_from.run`` = "first") whose parent was banked
    under another segment name ("first_seg") names that segment in the bank, so the bank's curve is one."""
    import torch

    from loco_warp.commands.bank import bank_run

    def segment(name, it, resumed=None):
        d = tmp_path / name
        d.mkdir()
        cfg = {"env": {"num_envs": 4}, "rsl_rl": {"num_steps_per_env": 8}, "train": {"model": {}}}
        if resumed:
            cfg["resumed_from"] = resumed
        (d / "config.json").write_text(json.dumps(cfg))
        torch.save({"iter": it, "actor_state_dict": {}, "critic_state_dict": {}, "infos": {}}, d / f"model_{it}.pt")
        return str(d)

    bank = tmp_path / "bank"
    bank_run(segment("first_seg", 5), str(bank), "CPU")
    bank_run(segment("second", 9, {"run": "first", "iteration": 5, "checkpoint": "/m/model_5.pt"}), str(bank), "CPU")
    saved = json.loads((bank / "runs" / "second" / "config.json").read_text())["resumed_from"]
    assert saved == {"run": "first_seg", "iteration": 5, "checkpoint": "model_5.pt"}
    bank_run(segment("third", 12, {"run": "elsewhere", "iteration": 7}), str(bank), "CPU")  # no segment ends at 7
    assert json.loads((bank / "runs" / "third" / "config.json").read_text())["resumed_from"]["run"] == "elsewhere"


def test_state_resets_drop_every_envs_state_every_k_steps_and_refuse_a_stateless_policy(seeds, tmp_path):
    from loco_warp.evaluation import StateResets

    class Recurrent:  # a stand-in rsl-rl policy that records its resets
        def __init__(self):
            self.resets = []

        def __call__(self, obs):
            return torch.zeros(3)

        def reset(self, dones=None):
            self.resets.append(None if dones is None else dones.clone())

    inner = Recurrent()
    policy = StateResets(inner, 3, num_envs=2, device="cpu")
    for step in range(1, 8):
        policy(None)
        policy.reset(torch.tensor([step == 5, False]))  # run_episodes' reset after every step
    every_env = [d for d in inner.resets if bool(d.all())]
    assert len(every_env) == 2 and len(inner.resets) == 7 + 2  # after steps 3 and 6, besides the episode ends
    with pytest.raises(ValueError, match="every must be an integer >= 1"):
        StateResets(inner, 0, num_envs=2, device="cpu")
    _, runs = seeds  # proprio_mlp: nothing to reset
    r = run("evaluate.py", "--checkpoint", runs[0], "--episodes", "2", "--num_envs", "2", "--device", "cpu",
            "--out", str(tmp_path), "--state_reset_every", "24", *FAST)
    assert r.returncode != 0 and "--state_reset_every" in r.stderr and "carries no state" in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error:")
    assert not (tmp_path / "eval.json").exists()


def test_reports_and_tables_name_a_dropped_state():
    from loco_warp.evaluation import policy_output_label

    assert policy_output_label({"policy_output": "deterministic"}) == "deterministic policy"
    assert policy_output_label({}) == "deterministic policy"
    assert (policy_output_label({"policy_output": "stochastic", "state_reset_every": 24})
            == "stochastic policy, its state dropped every 24 steps")
