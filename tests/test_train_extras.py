"""train.py's run extras: ``--video`` clips in ``<run>/videos/``, the git state saved with the run, ``--logger``
(W&B and Neptune writers mocked at their package: no network, no package needed), and a resume by
``--load_run RUN --checkpoint NAME``."""

from __future__ import annotations

import glob
import json
import os
import subprocess
import sys
import types

import pytest
from conftest import ROOT, run_script
from conftest import run_script_in_process as _script

import loco_warp.video as video
from loco_warp.runner import git_work_tree, log_git_state
from loco_warp.train_cfg import TrainCfg, to_rsl_rl, writer_cfg

SMALL = ["--task", "thin_walls", "--num_envs", "4", "--device", "cpu", "--policy", "proprio_mlp",
         "--set", "env.episode_length=40", "env.camera.enabled=False", "train.num_steps_per_env=4",
         "train.ppo.num_learning_epochs=1", "train.ppo.min_mini_batches=2", "train.model.proprio_hidden=(32,)",
         "train.model.head_hidden=(32,)"]


@pytest.fixture(scope="module")
def video_run(tmp_path_factory):
    """2 iterations of 4 control steps with a clip of 3 frames every 4 steps: clips at steps 0 and 4."""
    root = tmp_path_factory.mktemp("logs")
    r = run_script("train.py", *SMALL, "--max_iterations", "2", "--log_root", str(root), "--headless",
                   "--video", "--video_interval", "4", "--video_length", "3", "--video_size", "64x48")
    assert r.returncode == 0, r.stderr[-3000:]
    (run,) = glob.glob(str(root / "thin_walls" / "*"))
    return str(root), run, r.stdout


def test_video_writes_clips_of_the_expected_length_into_the_run_folder(video_run):
    import imageio.v2 as iio

    _, run, stdout = video_run
    ext = video.clip_format((64, 48))
    names = sorted(os.listdir(os.path.join(run, "videos")))
    assert names == [f"step_0{ext}", f"step_4{ext}"], names  # no .part file left
    for name in names:
        with iio.get_reader(os.path.join(run, "videos", name)) as reader:
            frames = [f for f in reader]  # not list(reader): its len() is inf for a video stream
        assert len(frames) == 3 and frames[0].shape == (48, 64, 3), (name, len(frames))
        assert f"video: wrote {os.path.join(run, 'videos', name)} (3 frames, 64x48, 50 fps" in stdout


def test_clips_fall_back_to_gif_without_ffmpeg(monkeypatch):
    assert video.clip_format((64, 48)) == ".mp4"  # imageio-ffmpeg is a dependency
    monkeypatch.setattr(video, "mp4_available", lambda: False)
    assert video.clip_format((65, 48)) == ".gif"


def test_git_state_is_saved_with_the_run(video_run):
    _, run, stdout = video_run
    tree = git_work_tree(ROOT)
    if tree is None:
        pytest.skip("this checkout is not a git repository")
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert os.listdir(os.path.join(run, "git")) == [f"{os.path.basename(tree)}.diff"]
    with open(os.path.join(run, "git", f"{os.path.basename(tree)}.diff")) as f:
        text = f.read()
    assert text.startswith(f"--- git commit ---\n{head}\n") and "--- git diff ---" in text
    assert "Could not find git repository" not in stdout


def test_code_outside_a_git_repository_is_left_out_quietly(tmp_path):
    assert git_work_tree(str(tmp_path)) is None
    logger = types.SimpleNamespace(log_dir=str(tmp_path), git_status_repos=[
        str(tmp_path / "code.py"), os.path.join(ROOT, "site-packages", "rsl_rl", "__init__.py")])
    log_git_state(types.SimpleNamespace(logger=logger))
    ours = os.path.join(ROOT, "loco_warp")
    assert logger.git_status_repos == ([ours] if git_work_tree(ours) else [])


def test_load_run_with_a_checkpoint_name_resumes_from_that_file(video_run):
    root, run, _ = video_run
    r = run_script("train.py", *SMALL, "--max_iterations", "1", "--log_root", root, "--load_run",
                   os.path.basename(run), "--checkpoint", "model_0.pt")
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"resumed from {os.path.join(run, 'model_0.pt')} (iteration 0" in r.stdout
    (new,) = set(glob.glob(os.path.join(root, "thin_walls", "*"))) - {run}
    with open(os.path.join(new, "config.json")) as f:
        resumed = json.load(f)["resumed_from"]
    assert resumed["checkpoint"] == os.path.abspath(os.path.join(run, "model_0.pt")) and resumed["iteration"] == 0


# --- --logger ---------------------------------------------------------------------------------------------
def test_logger_config_reaches_rsl_rl_as_its_writer_config():
    cfg = TrainCfg()
    assert writer_cfg(cfg) == "tensorboard"
    cfg.logger, cfg.wandb_project = "wandb", "wb"
    assert writer_cfg(cfg) == {"class_name": "WandbLogWriter", "project_name": "wb"}
    cfg.logger, cfg.neptune_project = "neptune", "np"
    assert writer_cfg(cfg) == {"class_name": "NeptuneLogWriter", "project_name": "np"}
    rsl = to_rsl_rl(cfg, 4)
    assert rsl["logger"]["project_name"] == "np" and rsl["wandb_project"] == "wb" and rsl["neptune_project"] == "np"


class _FakeWandb(types.ModuleType):
    """The part of the ``wandb`` module rsl-rl's WandbLogWriter calls, recording the calls."""

    def __init__(self, fail: bool = False):
        super().__init__("wandb")
        self.fail, self.inits, self.logged, self.saved, self.finished = fail, [], [], [], []
        self.config = types.SimpleNamespace(update=lambda d: None)
        self.Image = self.Video = lambda *a, **k: None

    def init(self, **kwargs):
        if self.fail:
            raise RuntimeError("api_key not configured (no-tty).\ncall wandb.login(key=[your_api_key])")
        self.inits.append(kwargs)

    def log(self, data, step=None):
        self.logged.append((step, *data))

    def save(self, path, base_path=None):
        self.saved.append(os.path.basename(path))

    def finish(self, exit_code=0):
        self.finished.append(exit_code)


def _with_wandb(monkeypatch, fake) -> None:
    import rsl_rl.utils.wandb_log_writer as writer

    monkeypatch.setitem(sys.modules, "wandb", fake)
    monkeypatch.setattr(writer, "wandb", fake)  # rsl-rl imported it (or found none) when it was imported


def _error_lines(err: str) -> list[str]:
    return [ln for ln in err.strip().splitlines() if ln.startswith("error:")]


def test_wandb_logger_gets_the_project_name(tmp_path, monkeypatch, capsys):
    fake = _FakeWandb()
    _with_wandb(monkeypatch, fake)
    root = tmp_path / "logs"
    code, out, err = _script("train.py", *SMALL, "--max_iterations", "1", "--log_root", str(root), "--logger",
                             "wandb", "--log_project_name", "quadrupeds", capsys=capsys)
    assert code == 0, err[-3000:]
    (run,) = glob.glob(str(root / "thin_walls" / "*"))
    assert [(i["project"], i["name"]) for i in fake.inits] == [("quadrupeds", os.path.basename(run))]
    assert any("Loss/surrogate" in entry for entry in fake.logged) and fake.finished == [0]
    assert "model_0.pt" in fake.saved
    assert glob.glob(os.path.join(run, "events.out.tfevents.*"))  # the tensorboard files too
    with open(os.path.join(run, "config.json")) as f:
        saved = json.load(f)
    assert saved["rsl_rl"]["logger"] == {"class_name": "WandbLogWriter", "project_name": "quadrupeds"}
    assert saved["train"]["wandb_project"] == "quadrupeds"


def test_a_writer_that_does_not_start_is_one_line(tmp_path, monkeypatch, capsys):
    _with_wandb(monkeypatch, _FakeWandb(fail=True))
    code, _, err = _script("train.py", *SMALL, "--max_iterations", "1", "--log_root", str(tmp_path), "--logger",
                           "wandb", capsys=capsys)
    assert code == 2, err[-3000:]
    (line,) = _error_lines(err)
    assert line == ("error: the WandbLogWriter log writer did not start: RuntimeError: api_key not configured "
                    "(no-tty). call wandb.login(key=[your_api_key])"), line


@pytest.mark.parametrize(("args", "env", "needles"), [
    (["--logger", "wandb"], {}, ["--logger wandb needs the wandb package", "pip install wandb", '".[wandb]"']),
    (["--set", "train.logger=neptune"], {}, ["--logger neptune needs the neptune package"]),
    (["--logger", "neptune"], {"neptune": types.ModuleType("neptune")}, ["NEPTUNE_API_TOKEN and NEPTUNE_USERNAME"]),
    (["--logger", "comet"], {}, ["--logger", "invalid choice: 'comet'"]),
    (["--set", "train.logger=comet"], {}, ["train.logger must be one of tensorboard, wandb, neptune"]),
])
def test_logger_errors_are_one_line_before_anything_is_built(args, env, needles, tmp_path, monkeypatch, capsys):
    for name in ("wandb", "neptune"):
        monkeypatch.setitem(sys.modules, name, env.get(name))  # None: the package is not installed
    monkeypatch.delenv("NEPTUNE_API_TOKEN", raising=False)
    monkeypatch.delenv("NEPTUNE_USERNAME", raising=False)
    code, _, err = _script("train.py", "--device", "cpu", "--log_root", str(tmp_path), *args, capsys=capsys)
    assert code == 2, err[-3000:]
    (line,) = _error_lines(err)
    for n in needles:
        assert n in line, line
    assert not list(tmp_path.iterdir())  # no run folder
