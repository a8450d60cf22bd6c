"""Crash-safe checkpoints (kill -9 mid-write and mid-iteration), resume of iteration/optimizer/curriculum,
weights-only loading and its refusals, determinism per seed, GPU out-of-memory and non-finite-policy stops."""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import sys
import time

import pytest
import torch
from conftest import make_env
from conftest import run_script_in_process as script

from loco_warp.checkpoints import CheckpointError, list_checkpoints, read_checkpoint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 8  # env steps per iteration
SMALL = ["--task", "thin_walls", "--num_envs", "4", "--device", "cpu", "--policy", "proprio_mlp",
         "--set", "env.episode_length=40", f"train.num_steps_per_env={STEPS}", "train.save_interval=1"]


def train(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "train.py"), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env)


def start_train(tmp, *args, env=None):
    out = open(tmp / "stdout.txt", "w")  # noqa: SIM115 (closed by the caller through proc.out)
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "scripts", "train.py"), *args], cwd=ROOT, env=env,
                            stdout=out, stderr=subprocess.STDOUT, text=True)
    proc.out = out
    return proc


def wait_for(proc, predicate, timeout=240.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        found = predicate()
        if found:
            return found
        if proc.poll() is not None:
            proc.out.close()
            with open(proc.out.name) as f:
                raise AssertionError(f"training ended (rc {proc.returncode}) early:\n{f.read()[-3000:]}")
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("timed out waiting for the training")


def kill9(proc):
    proc.kill()  # SIGKILL: no handler, no cleanup
    proc.wait()
    proc.out.close()


def one_line(result, expected=2):
    code, _, err = result
    assert code == expected, (code, err[-2000:])
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and err.strip().splitlines()[-1] == lines[0], err[-2000:]
    return lines[0]


def one_run(root):
    runs = glob.glob(os.path.join(root, "thin_walls", "*"))
    assert len(runs) == 1, runs
    return runs[0]


def files_of(folder):
    out = {}
    for p in glob.glob(os.path.join(folder, "*")):
        if os.path.isfile(p):
            with open(p, "rb") as f:
                out[os.path.basename(p)] = f.read()
    return out


def adam_step(ckpt) -> int:
    return int(next(iter(ckpt["optimizer_state_dict"]["state"].values()))["step"])


# ---------------------------------------------------------------------------------------------------------------
# kill -9 during a checkpoint write, then --resume


@pytest.fixture(scope="module")
def killed_mid_write(tmp_path_factory):
    """A run killed while the checkpoint of iteration 3 was half written (test hook), keeping 2 checkpoints."""
    tmp = tmp_path_factory.mktemp("midwrite")
    root = tmp / "logs"
    env = {**os.environ, "LOCO_WARP_TEST_SLOW_SAVE": "3:300"}
    proc = start_train(tmp, *SMALL, "--max_iterations", "6", "--keep_checkpoints", "2", "--log_root", str(root),
                       env=env)

    def partial_tmp():
        hits = glob.glob(os.path.join(root, "thin_walls", "*", ".model_3.pt.*.tmp"))
        return hits if hits and os.path.getsize(hits[0]) > 0 else None

    tmp_file = wait_for(proc, partial_tmp)[0]
    kill9(proc)
    return root, os.path.dirname(tmp_file), tmp_file


def test_kill_during_checkpoint_write_leaves_only_complete_checkpoints(killed_mid_write):
    root, run, tmp_file = killed_mid_write
    assert [os.path.basename(p) for p in list_checkpoints(run)] == ["model_2.pt", "model_1.pt"]  # K=2 pruned 0
    with pytest.raises(CheckpointError) as e:  # the half-written bytes never became a checkpoint
        read_checkpoint(tmp_file)
    assert e.value.kind == "corrupt"
    ckpt = read_checkpoint(os.path.join(run, "model_2.pt"))
    assert ckpt["iter"] == 2
    assert ckpt["infos"]["curriculum"]["common_step_counter"] == 3 * STEPS
    assert ckpt["infos"]["curriculum"]["tile_row"].shape == (4,)


def test_resume_skips_a_truncated_newest_checkpoint_and_restores_state_in_a_new_run(killed_mid_write):
    root, run, _ = killed_mid_write
    with open(os.path.join(run, "model_2.pt"), "rb") as f:
        data = f.read()
    with open(os.path.join(run, "model_3.pt"), "wb") as f:  # e.g. an interrupted copy by another tool
        f.write(data[: len(data) // 3])
    before = files_of(run)
    r = train(*SMALL, "--max_iterations", "2", "--log_root", str(root), "--resume", "--run_name", "resumed")
    assert r.returncode == 0, r.stderr[-3000:]
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "model_3.pt" in warnings[0] and "truncated" in warnings[0], warnings
    assert f"resumed from {os.path.join(run, 'model_2.pt')} (iteration 2, env step counter {3 * STEPS}" in r.stdout
    new = glob.glob(os.path.join(root, "thin_walls", "*_resumed"))
    assert len(new) == 1 and new[0] != run
    assert [os.path.basename(p) for p in list_checkpoints(new[0])] == ["model_4.pt", "model_3.pt"]
    a1, a2 = (read_checkpoint(os.path.join(run, f"model_{i}.pt")) for i in (1, 2))
    b3 = read_checkpoint(os.path.join(new[0], "model_3.pt"))
    assert b3["iter"] == 3
    per_iteration = adam_step(a2) - adam_step(a1)
    assert per_iteration > 0 and adam_step(b3) == adam_step(a2) + per_iteration  # Adam state continued
    assert b3["infos"]["curriculum"]["common_step_counter"] == 4 * STEPS  # the obstacle ramp continued
    assert b3["infos"]["wall_clock_s"] > a2["infos"]["wall_clock_s"] > a1["infos"]["wall_clock_s"] > 0  # clock too
    with open(os.path.join(new[0], "config.json")) as f:
        resumed = json.load(f)["resumed_from"]
    assert resumed == {"checkpoint": os.path.join(run, "model_2.pt"), "run": os.path.basename(run), "iteration": 2,
                       "wall_clock_s": a2["infos"]["wall_clock_s"]}
    assert files_of(run) == before  # the old run is left exactly as it was


# ---------------------------------------------------------------------------------------------------------------
# kill -9 at an arbitrary moment of training


def test_kill_at_any_moment_leaves_only_complete_checkpoints(tmp_path):
    root = tmp_path / "logs"
    proc = start_train(tmp_path, *SMALL, "--max_iterations", "1000", "--keep_checkpoints", "3", "--log_root",
                       str(root))
    wait_for(proc, lambda: glob.glob(os.path.join(root, "thin_walls", "*", "model_3.pt")))
    time.sleep(0.15)  # somewhere in a later iteration: rollout, update or checkpoint write
    kill9(proc)
    ckpts = list_checkpoints(one_run(root))
    assert len(ckpts) in (1, 2, 3)
    for p in ckpts:
        assert read_checkpoint(p)["iter"] == int(os.path.basename(p)[6:-3])


# ---------------------------------------------------------------------------------------------------------------
# refusals: pickled code, corrupt files, wrong architecture; nothing written


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickled_code_checkpoint_is_refused_and_never_runs(killed_mid_write, tmp_path, capsys):
    marker = tmp_path / "pwned"
    evil = tmp_path / "model_7.pt"
    torch.save({"actor_state_dict": {}, "critic_state_dict": {}, "iter": 7, "infos": _Exploit(marker)}, evil)
    logs = tmp_path / "logs"
    line = one_line(script("train.py", *SMALL, "--checkpoint", str(evil), "--log_root", str(logs), capsys=capsys))
    assert "model_7.pt" in line and "refused" in line and "system" in line, line
    assert "refused" in one_line(script("play.py", "--checkpoint", str(evil), "--device", "cpu", capsys=capsys))
    # Inside a run folder it is refused too, not skipped in favour of the older checkpoint beside it.
    run = logs / "thin_walls" / "old_run"
    run.mkdir(parents=True)
    shutil.copy(os.path.join(killed_mid_write[1], "model_2.pt"), run / "model_2.pt")
    shutil.copy(evil, run / "model_7.pt")
    line = one_line(script("train.py", *SMALL, "--resume", "--log_root", str(logs), capsys=capsys))
    assert "model_7.pt" in line and "refused" in line
    assert not marker.exists()
    assert os.listdir(logs / "thin_walls") == ["old_run"]  # no new run folder was left behind


def test_corrupt_checkpoint_files_are_refused(tmp_path, capsys):
    logs = tmp_path / "logs"
    junk = tmp_path / "model_1.pt"
    junk.write_bytes(b"\x80\x02}q\x00this is not a checkpoint")
    line = one_line(script("train.py", *SMALL, "--checkpoint", str(junk), "--log_root", str(logs), capsys=capsys))
    assert "model_1.pt" in line and "corrupt or truncated" in line
    torch.save({"weights": torch.ones(2)}, tmp_path / "model_2.pt")
    line = one_line(script("train.py", *SMALL, "--checkpoint", str(tmp_path / "model_2.pt"), "--log_root",
                            str(logs), capsys=capsys))
    assert "model_2.pt" in line and "not an rsl-rl checkpoint" in line
    assert not logs.exists()


def test_wrong_architecture_is_refused_before_anything_is_written(killed_mid_write, tmp_path, capsys):
    root, run, _ = killed_mid_write
    logs = tmp_path / "logs"
    # With the run's config.json: refused before the env is built.
    line = one_line(script("train.py", *SMALL, "--policy", "concat", "--checkpoint", run, "--log_root", str(logs),
                            capsys=capsys))
    assert "model_2.pt" in line and "--policy proprio_mlp" in line and "--policy concat" in line, line
    # A bare file: the state dicts are compared with the model built for this run.
    bare = tmp_path / "model_2.pt"
    shutil.copy(os.path.join(run, "model_2.pt"), bare)
    line = one_line(script("train.py", *SMALL, "--policy", "concat", "--checkpoint", str(bare), "--log_root",
                            str(logs), capsys=capsys))
    assert "model_2.pt" in line and "incompatible with this actor" in line, line
    assert not glob.glob(str(logs / "thin_walls" / "*"))


# ---------------------------------------------------------------------------------------------------------------
# in-process: curriculum restore, determinism, policy NaN, out of memory


def _runner(env, log_dir=None, **cfg):
    from loco_warp.runner import make_runner
    from loco_warp.train_cfg import TrainCfg

    runner, _ = make_runner(env, TrainCfg(policy="proprio_mlp", num_steps_per_env=STEPS, **cfg), log_dir=log_dir)
    return runner


def test_curriculum_and_optimizer_state_are_restored_into_a_fresh_env(tmp_path):
    from loco_warp.runner import load_into_runner

    env_a = make_env("rugged", 4, episode_length=20)
    runner_a = _runner(env_a, str(tmp_path), save_interval=1)
    runner_a.learn(2, init_at_random_ep_len=True)
    env_a.tile_row = torch.tensor([5, 7, 2, 9])  # a curriculum far from any fresh start
    env_a.common_step_counter = 4321
    runner_a.save(str(tmp_path / "model_1.pt"))

    env_b = make_env("rugged", 4, episode_length=20, seed=11)
    runner_b = _runner(env_b)
    path, ckpt = str(tmp_path / "model_1.pt"), read_checkpoint(str(tmp_path / "model_1.pt"))
    load_into_runner(runner_b, path, ckpt, load_optimizer=True)
    assert runner_b.current_learning_iteration == 1
    assert env_b.tile_row.tolist() == [5, 7, 2, 9] and env_b.common_step_counter == 4321
    assert env_b.learning_iteration == 4321 // env_b.cfg.steps_per_iteration
    # Every env was restarted on its restored row.
    assert torch.allclose(env_b.origin[:, :2], env_b.terrain.tile_origin(env_b.tile_row, env_b.tile_col))
    sa, sb = runner_a.alg.optimizer.state_dict()["state"], runner_b.alg.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k]["exp_avg_sq"], sb[k]["exp_avg_sq"]) for k in sa)
    # Playing (load_optimizer=False) leaves the env's own curriculum alone.
    env_c = make_env("rugged", 4, episode_length=20, seed=11)
    rows = env_c.tile_row.clone()
    load_into_runner(_runner(env_c), path, ckpt, load_optimizer=False)
    assert torch.equal(env_c.tile_row, rows) and env_c.common_step_counter == 0


def _trace(seed, log_dir):
    env = make_env("thin_walls", 4, episode_length=10, seed=seed)
    runner = _runner(env, log_dir)
    out = []

    def grab(r, it, losses, stats):
        episodes = [{k: v.clone() for k, v in d.items() if torch.is_tensor(v)} for d in r.logger.ep_extras]
        out.append({"losses": dict(losses), "rewards": r.alg.storage.rewards.clone(),
                    "actions": r.alg.storage.actions.clone(), "episodes": episodes})

    runner.iteration_callbacks.append(grab)
    runner.learn(2, init_at_random_ep_len=True)
    return out, {k: v.clone() for k, v in runner.alg.get_policy().state_dict().items()}


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if torch.is_tensor(a):
        return torch.equal(a, b)
    return a == b


def test_same_seed_is_bit_identical_and_another_seed_differs(tmp_path):
    a, pa = _trace(3, str(tmp_path / "a"))
    b, pb = _trace(3, str(tmp_path / "b"))
    c, pc = _trace(4, str(tmp_path / "c"))
    assert len(a) == 2 and all(it["episodes"] for it in a), "no episode ended: the comparison would be vacuous"
    assert _same(a, b) and _same(pa, pb)
    assert not torch.equal(a[0]["rewards"], c[0]["rewards"]) and not _same(pa, pc)


@pytest.fixture(scope="module")
def thin_env():
    return make_env("thin_walls", 4, episode_length=40)


def test_non_finite_actions_stop_training_without_saving(thin_env, tmp_path):
    from loco_warp.errors import TrainingError

    runner = _runner(thin_env, str(tmp_path), save_interval=1)
    runner.learn(2)
    before = files_of(tmp_path)
    with torch.no_grad():  # finite weights whose activations overflow: inf - inf = NaN actions
        runner.alg.get_policy().state_dict()["proprio_enc.0.0.weight"].fill_(1e38)
    with pytest.raises(TrainingError) as e:
        runner.learn(2)
    msg = str(e.value)
    assert "iteration 2" in msg and "non-finite actions" in msg and "model_1.pt" in msg, msg
    after = files_of(tmp_path)
    assert {k: v for k, v in after.items() if k.startswith("model_")} == \
        {k: v for k, v in before.items() if k.startswith("model_")}


def test_non_finite_parameters_after_an_update_stop_training_without_saving(thin_env, tmp_path, monkeypatch):
    from loco_warp.errors import TrainingError

    runner = _runner(thin_env, str(tmp_path), save_interval=1)
    runner.learn(1)
    step = runner.alg.optimizer.step

    def poisoned_step(*args, **kwargs):
        out = step(*args, **kwargs)
        with torch.no_grad():
            list(runner.alg._raw_critic.parameters())[-1].fill_(float("inf"))  # actions were finite
        return out

    monkeypatch.setattr(runner.alg.optimizer, "step", poisoned_step)
    with pytest.raises(TrainingError) as e:
        runner.learn(1)
    assert "iteration 1" in str(e.value) and "parameter tensor(s) non-finite" in str(e.value), str(e.value)
    assert [os.path.basename(p) for p in list_checkpoints(str(tmp_path))] == ["model_0.pt"]


def test_checkpoint_with_non_finite_parameters_is_refused(thin_env, tmp_path):
    from loco_warp.errors import UserError
    from loco_warp.runner import load_into_runner

    runner = _runner(thin_env)
    runner.current_learning_iteration = 0
    path = str(tmp_path / "model_0.pt")
    runner.save(path)
    ckpt = read_checkpoint(path)
    ckpt["critic_state_dict"]["head.1.bias"].fill_(float("nan"))
    with pytest.raises(UserError, match="non-finite .* critic_state_dict .*head.1.bias"):
        load_into_runner(_runner(thin_env), path, ckpt, load_optimizer=True)


@pytest.mark.parametrize("error", [
    RuntimeError("Graph launch error: CUDA error 2: out of memory"),  # Warp's captured simulation graph
    RuntimeError("Failed to allocate 1073741824 bytes on device 'cuda:0'"),  # a Warp allocation
    torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 18.00 GiB"),  # PyTorch
])
def test_gpu_out_of_memory_ends_with_one_line_naming_the_settings(thin_env, tmp_path, monkeypatch, capsys, error):
    from loco_warp.cli import run_main
    from loco_warp.errors import TrainingError

    runner = _runner(thin_env, str(tmp_path))
    runner.learn(1)
    before = files_of(tmp_path)

    def boom(*args, **kwargs):
        raise error

    target = runner.alg if isinstance(error, torch.cuda.OutOfMemoryError) else runner.env
    monkeypatch.setattr(target, "update" if target is runner.alg else "step", boom)
    with pytest.raises(TrainingError) as e:
        runner.learn(1)
    msg = str(e.value)
    assert "out of GPU memory in iteration 1" in msg and "--set train.ppo.mini_batch_size=" in msg, msg
    assert "--num_envs 2" in msg and "model_0.pt" in msg, msg
    assert files_of(tmp_path)["model_0.pt"] == before["model_0.pt"]

    def main():
        raise e.value

    with pytest.raises(SystemExit) as exit_:
        run_main(main)
    assert exit_.value.code == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: out of GPU memory"), err


def test_other_runtime_errors_are_not_reported_as_out_of_memory(thin_env, monkeypatch):
    runner = _runner(thin_env)

    def boom(*args, **kwargs):
        raise RuntimeError("Graph launch error: an illegal memory access was encountered")

    monkeypatch.setattr(runner.env, "step", boom)
    with pytest.raises(RuntimeError, match="illegal memory access"):
        runner.learn(1)


def test_noise_ceiling_continues_where_a_resumed_run_stopped(tmp_path):
    """train.ppo.noise_std_final: a run resumed from iteration 1 applies the ceiling of update 3 at its first
    update, as an uninterrupted run would (the ceiling is log-linear in the update count)."""
    root = tmp_path / "logs"
    noise = ["train.ppo.noise_std_final=0.1", "train.ppo.noise_std_iterations=4", "train.init_noise_std=0.8",
             "train.ppo.entropy_coef=0.1"]  # the entropy bonus pushes the std up onto the ceiling
    r = train(*SMALL, *noise, "--max_iterations", "2", "--log_root", str(root))
    assert r.returncode == 0, r.stderr[-3000:]
    run = one_run(root)
    r = train(*SMALL, *noise, "--max_iterations", "1", "--log_root", str(tmp_path / "logs2"), "--checkpoint",
              os.path.join(run, "model_1.pt"))
    assert r.returncode == 0, r.stderr[-3000:]
    ceiling = lambda k: 0.8 * (0.1 / 0.8) ** (k / 4)
    for path, k in ((os.path.join(run, "model_1.pt"), 2), (os.path.join(one_run(tmp_path / "logs2"), "model_2.pt"), 3)):
        std = read_checkpoint(path)["actor_state_dict"]["distribution.log_std_param"].exp()
        assert (std <= ceiling(k) * (1 + 1e-5)).all() and std.max() > ceiling(k + 1), (k, std)


def test_noise_restart_sets_the_std_and_runs_the_ceiling_again(tmp_path):
    """train.ppo.noise_std_restart: a resumed run starts from that std, its ceiling falls from it again (update 1 of
    the new schedule), and the log says so; without the flag the std stays the checkpoint's (test above)."""
    root = tmp_path / "logs"
    noise = ["train.ppo.noise_std_final=0.1", "train.ppo.noise_std_iterations=4", "train.init_noise_std=0.8",
             "train.ppo.entropy_coef=0.1"]
    r = train(*SMALL, *noise, "--max_iterations", "5", "--log_root", str(root))
    assert r.returncode == 0, r.stderr[-3000:]
    run = one_run(root)
    state = read_checkpoint(os.path.join(run, "model_4.pt"))["actor_state_dict"]
    std_before = state["distribution.log_std_param"].exp()
    assert (std_before <= 0.1 * (1 + 1e-5)).all(), std_before  # at the final ceiling
    r = train(*SMALL, *noise, "train.ppo.noise_std_restart=0.5", "--max_iterations", "1", "--log_root",
              str(tmp_path / "logs2"), "--checkpoint", os.path.join(run, "model_4.pt"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "action noise restarted at std 0.5" in r.stdout
    ceiling = lambda k: 0.5 * (0.1 / 0.5) ** (k / 4)
    std = read_checkpoint(os.path.join(one_run(tmp_path / "logs2"), "model_5.pt"))["actor_state_dict"][
        "distribution.log_std_param"].exp()
    assert (std <= ceiling(1) * (1 + 1e-5)).all() and std.min() > ceiling(2), std
