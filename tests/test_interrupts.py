"""Training that has to stop on the outside's word: a checkpoint that cannot be written (disk full), Ctrl-C
(SIGINT) and SIGTERM. Each ends with one line; the checkpoints on disk are complete and load."""

from __future__ import annotations

import errno
import glob
import os
import re
import signal
import subprocess
import sys
import time
from argparse import Namespace

import pytest
from conftest import make_env
from conftest import run_script_in_process as _script

import loco_warp.checkpoints as checkpoints
from loco_warp.checkpoints import list_checkpoints, read_checkpoint
from loco_warp.runner import build_configs, make_runner
from loco_warp.stops import TrainingInterrupted
from loco_warp.train_cfg import ModelCfg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["--task", "thin_walls", "--num_envs", "4", "--device", "cpu", "--policy", "proprio_mlp",
         "--set", "env.episode_length=40", "env.camera.enabled=False", "train.num_steps_per_env=4",
         "train.save_interval=1", "train.ppo.num_learning_epochs=1", "train.ppo.min_mini_batches=2"]


class _FullDisk:
    """``os`` for loco_warp.checkpoints whose checkpoint file of save number ``fail_at`` (1-based) takes half the
    bytes and then raises ENOSPC, as a full disk does."""

    def __init__(self, fail_at: int):
        self.fail_at, self.saves = fail_at, 0

    def __getattr__(self, name):
        return getattr(os, name)

    def fdopen(self, fd, *args, **kwargs):
        f = os.fdopen(fd, *args, **kwargs)
        self.saves += 1
        if self.saves != self.fail_at:
            return f
        real_write = f.write

        def write(data):
            real_write(bytes(data[: len(data) // 2]))
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        f.write = write
        return f


def test_checkpoint_write_failure_stops_training_in_one_line_and_keeps_the_previous_checkpoint(
        tmp_path, monkeypatch, capsys):
    disk = _FullDisk(fail_at=2)
    monkeypatch.setattr(checkpoints, "os", disk)
    root = tmp_path / "logs"
    code, out, err = _script("train.py", *SMALL, "--max_iterations", "5", "--log_root", str(root), capsys=capsys)
    assert code == 3, (code, err[-2000:])
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and err.strip().splitlines()[-1] == lines[0], err[-2000:]
    msg = lines[0]
    assert "ENOSPC" in msg and "No space left on device" in msg and "model_1.pt" in msg, msg
    assert "iteration 1" in msg and "model_0.pt" in msg, msg
    (run,) = glob.glob(str(root / "thin_walls" / "*"))
    assert [os.path.basename(p) for p in list_checkpoints(run)] == ["model_0.pt"]
    assert not glob.glob(os.path.join(run, ".*.tmp"))  # the half-written file was removed
    assert disk.saves == 2  # training stopped at the failed write: no further iteration, no retry
    ckpt = read_checkpoint(os.path.join(run, "model_0.pt"))
    assert ckpt["iter"] == 0 and ckpt["actor_state_dict"]


def _signal_after_first_checkpoint(tmp_path, sig: int) -> tuple[int, str, str]:
    """Run scripts/train.py, send it ``sig`` once its first checkpoint exists; (exit code, stdout, stderr)."""
    root = tmp_path / "logs"
    with open(tmp_path / "out.txt", "w") as out, open(tmp_path / "err.txt", "w") as err:
        proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "scripts", "train.py"), *SMALL,
                                 "--max_iterations", "100000", "--log_root", str(root)],
                                cwd=ROOT, stdout=out, stderr=err, text=True)
        try:
            t0 = time.time()
            while not glob.glob(str(root / "thin_walls" / "*" / "model_0.pt")):
                assert proc.poll() is None, (tmp_path / "err.txt").read_text()[-3000:]
                assert time.time() - t0 < 300, "no checkpoint after 300 s"
                time.sleep(0.05)
            proc.send_signal(sig)
            rc = proc.wait(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return rc, (tmp_path / "out.txt").read_text(), (tmp_path / "err.txt").read_text()


def _assert_final_checkpoint(stderr: str, name: str) -> None:
    """stderr ends in the one ``interrupted:`` line naming signal ``name`` and the final checkpoint, which is
    the run's newest, complete, and loads (with its optimizer state)."""
    lines = [ln for ln in stderr.strip().splitlines() if ln.startswith("interrupted:")]
    assert len(lines) == 1 and stderr.strip().splitlines()[-1] == lines[0], stderr[-3000:]
    assert not [ln for ln in stderr.splitlines() if ln.startswith(("Traceback", "error:"))], stderr[-3000:]
    m = re.fullmatch(rf"interrupted: stopped after iteration (\d+) \({name}\); final checkpoint (\S+model_(\d+)\.pt)",
                     lines[0])
    assert m and m.group(1) == m.group(3), lines[0]
    it, path = int(m.group(1)), m.group(2)
    run = os.path.dirname(path)
    assert list_checkpoints(run)[0] == path and not glob.glob(os.path.join(run, ".*.tmp"))
    ckpt = read_checkpoint(path)
    assert ckpt["iter"] == it >= 1 and ckpt["optimizer_state_dict"]["state"]


def test_sigint_finishes_the_iteration_writes_a_final_checkpoint_and_exits_in_one_line(tmp_path):
    """scripts/train.py gets SIGINT after its first checkpoint: it ends the iteration in progress, saves it
    atomically, exits with 130 and one line on stderr naming the final checkpoint, which loads."""
    rc, stdout, stderr = _signal_after_first_checkpoint(tmp_path, signal.SIGINT)
    assert rc == 130, (rc, stderr[-3000:])
    _assert_final_checkpoint(stderr, "SIGINT")
    assert "interrupt: finishing iteration" in stdout


def test_sigterm_is_handled_like_sigint_and_exits_with_143(tmp_path):
    """SIGTERM (what a scheduler or ``kill`` sends) takes the SIGINT path: the iteration in progress ends, its
    checkpoint is written atomically and loads; the exit code is 143 (128 + SIGTERM)."""
    rc, stdout, stderr = _signal_after_first_checkpoint(tmp_path, signal.SIGTERM)
    assert rc == 143, (rc, stderr[-3000:])
    _assert_final_checkpoint(stderr, "SIGTERM")
    assert "terminate (SIGTERM): finishing iteration" in stdout


@pytest.fixture(scope="module")
def bare_env():
    return make_env("thin_walls", 4, episode_length=40, camera__enabled=False)


def _runner(env, log_dir):
    _, env_cfg, train_cfg = build_configs(Namespace(task="thin_walls", num_envs=4, device="cpu",
                                                    policy="proprio_mlp", set=SMALL[SMALL.index("--set") + 1:]))
    train_cfg.model = ModelCfg(proprio_hidden=(32,), head_hidden=(32,))
    env.cfg.steps_per_iteration = env_cfg.steps_per_iteration
    runner, _ = make_runner(env, train_cfg, log_dir=log_dir)
    return runner


@pytest.fixture
def default_sigint():
    """Python's own SIGINT handler for the test, whatever this process inherited: a pytest started in the
    background (``cmd &`` in a script) has SIGINT ignored, and the runner restores what it found."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _sigint_in_update(runner, iteration: int, times: int, sig: int = signal.SIGINT):
    """Send ``times`` signals ``sig`` to this process in the middle of iteration ``iteration``'s PPO update."""
    update, calls = runner.alg.update, []

    def interrupted_update():
        calls.append(1)
        if len(calls) == iteration + 1:
            for _ in range(times):
                os.kill(os.getpid(), sig)
                time.sleep(0.05)  # the handler runs before the next signal
        return update()

    runner.alg.update = interrupted_update


def test_sigint_in_process_saves_the_iteration_in_progress_and_restores_the_handler(bare_env, tmp_path, default_sigint):
    runner = _runner(bare_env, str(tmp_path))
    runner.cfg["save_interval"] = 1000  # only iteration 0 and the final one are saved
    _sigint_in_update(runner, iteration=2, times=1)
    with pytest.raises(TrainingInterrupted) as e:
        runner.learn(50)
    assert e.value.checkpoint == str(tmp_path / "model_2.pt")
    assert str(e.value) == f"stopped after iteration 2 (SIGINT); final checkpoint {tmp_path / 'model_2.pt'}"
    assert [os.path.basename(p) for p in list_checkpoints(str(tmp_path))] == ["model_2.pt", "model_0.pt"]
    assert read_checkpoint(e.value.checkpoint)["iter"] == 2 == runner.current_learning_iteration
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_second_sigint_abandons_the_iteration_without_a_checkpoint(bare_env, tmp_path, default_sigint):
    runner = _runner(bare_env, str(tmp_path))
    _sigint_in_update(runner, iteration=1, times=2)
    with pytest.raises(TrainingInterrupted) as e:
        runner.learn(50)
    assert e.value.checkpoint is None
    assert str(e.value).startswith("second SIGINT: abandoned iteration 1 without a final checkpoint")
    assert str(tmp_path / "model_0.pt") in str(e.value)
    assert [os.path.basename(p) for p in list_checkpoints(str(tmp_path))] == ["model_0.pt"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    # a later learn() starts afresh: no leftover interrupt
    runner.learn(1)
    assert runner.current_learning_iteration == 1


def test_sigterm_in_process_saves_the_iteration_in_progress_and_restores_the_handler(bare_env, tmp_path,
                                                                                     default_sigint):
    previous = signal.getsignal(signal.SIGTERM)
    runner = _runner(bare_env, str(tmp_path))
    runner.cfg["save_interval"] = 1000
    _sigint_in_update(runner, iteration=1, times=1, sig=signal.SIGTERM)
    with pytest.raises(TrainingInterrupted) as e:
        runner.learn(50)
    assert str(e.value) == f"stopped after iteration 1 (SIGTERM); final checkpoint {tmp_path / 'model_1.pt'}"
    assert e.value.signum == signal.SIGTERM and e.value.exit_code == 143
    assert read_checkpoint(e.value.checkpoint)["iter"] == 1
    assert signal.getsignal(signal.SIGTERM) is previous


def test_time_budget_ends_training_after_the_iteration_that_spends_it(bare_env, tmp_path, monkeypatch, capsys):
    """``max_minutes``: the iteration during which the budget runs out is logged and saved, then learn() returns
    as at its last iteration (no exception, the log writer stopped, not aborted); a later learn() counts anew."""
    import loco_warp.loco_runner as loco_runner

    offset = [0.0]  # a clock that jumps an hour during iteration 2's update

    class Clock:
        @staticmethod
        def time():
            return time.time() + offset[0]

    monkeypatch.setattr(loco_runner, "time", Clock)
    runner = _runner(bare_env, str(tmp_path))
    runner.cfg["save_interval"] = 1000
    runner.cfg["max_minutes"] = 30.0
    update, calls = runner.alg.update, []

    def update_that_takes_an_hour():
        calls.append(1)
        if len(calls) == 3:
            offset[0] += 3600.0
        return update()

    runner.alg.update = update_that_takes_an_hour
    runner.learn(50)
    assert runner.current_learning_iteration == 2 and len(calls) == 3
    assert [os.path.basename(p) for p in list_checkpoints(str(tmp_path))] == ["model_2.pt", "model_0.pt"]
    assert read_checkpoint(str(tmp_path / "model_2.pt"))["iter"] == 2
    out = capsys.readouterr().out
    assert "Learning iteration 2/50" in out  # the last iteration is logged before training ends
    assert re.search(r"time budget of 30 min spent after iteration 2 \(6\d\.\d\d min of training\); "
                     r"final checkpoint .*model_2\.pt", out), out[-2000:]
    assert "abort_logging_writer" not in runner.logger.__dict__  # the writer's own abort is back
    runner.learn(2)  # the budget counts from each learn(): two more iterations
    assert runner.current_learning_iteration == 4


@pytest.mark.parametrize("flag, needle", [
    (["--max_minutes", "0"], "--max_minutes: expected a positive number, got 0"),
    (["--max_minutes", "soon"], "--max_minutes: expected a positive number, got 'soon'"),
    (["--set", "train.max_minutes=-1"], "train.max_minutes must be"),
])
def test_a_bad_time_budget_is_a_one_line_error(flag, needle, tmp_path, capsys):
    code, _, err = _script("train.py", *SMALL, "--max_iterations", "2", "--log_root", str(tmp_path), *flag,
                           capsys=capsys)
    lines = err.strip().splitlines()
    assert code != 0 and lines and lines[-1].startswith("error:") and needle in lines[-1], err[-2000:]
    assert not glob.glob(str(tmp_path / "thin_walls" / "*" / "model_*.pt"))
