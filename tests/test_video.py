"""play.py --video (GIF / MP4 of one env with the depth inset and text), --viewer usd, --max_steps, progress."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import assert_one_line_error, run_script

FAST = ["--device", "cpu", "--num_envs", "2", "--set", "env.episode_length=40"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A 1-iteration proprio_mlp run (untrained is fine: only the recording is tested)."""
    root = tmp_path_factory.mktemp("logs")
    r = run_script("train.py", "--task", "thin_walls", "--max_iterations", "1", "--policy", "proprio_mlp",
                   "--log_root", str(root), *FAST, "train.num_steps_per_env=2")
    assert r.returncode == 0, r.stderr[-3000:]
    return str(next((root / "thin_walls").iterdir()))


@pytest.fixture(scope="module")
def gif_and_usd(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    r = run_script("play.py", "--checkpoint", checkpoint, "--episodes", "1", "--max_steps", "30",
                   "--video", str(out / "a.gif"), "--video_steps", "4", "--video_every", "3", "--video_size", "160x120",
                   "--viewer", "usd", str(out / "a.usda"), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r.stdout


def _gif_frames(path) -> list[np.ndarray]:
    from PIL import Image, ImageSequence

    with Image.open(path) as im:
        return [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]


def test_gif_has_the_frames_size_inset_and_text(gif_and_usd):
    out, stdout = gif_and_usd
    frames = _gif_frames(out / "a.gif")
    assert len(frames) == 4 and frames[0].shape == (120, 160, 3)
    assert "wrote" in stdout and "(4 frames, 160x120, 16.6667 fps" in stdout
    assert any(not np.array_equal(frames[0], f) for f in frames[1:]), "frames do not change over time"
    f = frames[0].astype(int)
    s = 40  # inset side: a third of the shorter side
    inset = f[3 : 3 + s, 160 - s - 3 : 160 - 3]
    assert np.abs(inset - inset.mean(-1, keepdims=True)).max() <= 6, "depth inset is not gray"
    assert inset.std() > 5, "depth inset is blank"
    assert (f[2, 160 - s - 4 : 160 - 3] > 240).all(), "no inset border"
    text = f[3:40, 3:70]
    assert (text.min(-1) > 200).sum() > 50 and (text.max(-1) < 30).sum() > 200, "no text box"


def test_usd_is_time_sampled(gif_and_usd):
    from pxr import Usd, UsdGeom

    out, stdout = gif_and_usd
    samples = int(re.search(r"a\.usda \((\d+) time samples\)", stdout).group(1))
    assert samples > 10
    stage = Usd.Stage.Open(str(out / "a.usda"))
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == samples - 1
    assert stage.GetTimeCodesPerSecond() == 50
    sampled = [p for p in stage.Traverse() if p.IsA(UsdGeom.Xformable)
               and any(op.GetNumTimeSamples() == samples for op in UsdGeom.Xformable(p).GetOrderedXformOps())]
    paths = [str(p.GetPath()) for p in sampled]
    assert any("/model/" in p for p in paths), "robot bodies are not time sampled"
    assert sum("/obstacles/boxes/instance_" in p for p in paths) >= 2, "obstacles are not time sampled"


def test_mp4_default_length_progress_and_max_steps(checkpoint, tmp_path):
    import imageio.v2 as iio

    r = run_script("play.py", "--checkpoint", checkpoint, "--episodes", "10", "--max_steps", "100",
                   "--video", str(tmp_path / "b.mp4"), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    assert re.search(r"^step 100: \d+/10 episodes, \d+ s$", r.stdout, re.M), r.stdout[-2000:]
    assert re.search(r"stopped at --max_steps 100: \d+ of 10 episodes finished", r.stdout), r.stdout[-2000:]
    wrote = int(re.search(r"b\.mp4 \((\d+) frames, 320x240, 25 fps", r.stdout).group(1))
    with iio.get_reader(str(tmp_path / "b.mp4")) as reader:
        frames = [f for f in reader]  # not list(reader): its len() is inf for a video stream
        assert reader.get_meta_data()["fps"] == 25
    # Default length: env 0's first episode (at most 40 steps here), one frame every 2nd step plus the first.
    assert len(frames) == wrote and 2 <= wrote <= 21
    assert frames[0].shape == (240, 320, 3)
    assert not np.array_equal(frames[0], frames[-1])


@pytest.mark.parametrize(("args", "needles"), [
    (["--video", "out.avi"], ["out.avi", ".mp4 or .gif"]),
    (["--video", "out"], ["unsupported extension"]),
    (["--viewer", "usd", "out.txt"], ["out.txt", ".usd"]),
    (["--viewer", "gl", "out.usd"], ["gl", "not supported"]),
    (["--video", "out.gif", "--video_size", "big"], ["WIDTHxHEIGHT"]),
    (["--video", "out.gif", "--video_env", "5", "--num_envs", "2"], ["--video_env 5", "2 envs"]),
])
def test_bad_recording_options_are_one_line_errors(args, needles, tmp_path):
    r = run_script("play.py", "--checkpoint", str(tmp_path), *args)
    assert_one_line_error(r, *needles)
    assert not list(tmp_path.iterdir())
