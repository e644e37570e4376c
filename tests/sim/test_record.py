"""palm-sim --record writes videos, a frame and the progress plot."""

import json

import cv2

from palm.eval import sim_cli


def test_record_writes_mp4_plot_frame_and_summary(tmp_path):
    sim_cli.run(["--policy", "expert", "--episodes", "1", "--seed", "2", "--max-steps", "12",
                  "--image-size", "64", "--record", str(tmp_path), "--quiet", "--perturb", "lighting@5"])
    video = tmp_path / "episode000_seed2.mp4"
    cap = cv2.VideoCapture(str(video))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and frames == 12
    assert frame.shape[:2] == (34 + 256, 2 * 256)  # a text band over two cameras side by side
    plot = cv2.imread(str(tmp_path / "episode000_seed2_progress.png"))
    assert plot is not None and plot.shape[0] > 100
    assert cv2.imread(str(tmp_path / "episode000_seed2_frame.png")) is not None
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == 1 and summary["episodes_detail"][0]["events"][0]["kind"] == "lighting"


def test_record_gif(tmp_path):
    sim_cli.run(["--policy", "expert", "--episodes", "1", "--max-steps", "4", "--image-size", "32",
                  "--record", str(tmp_path), "--video-format", "gif", "--quiet"])
    gif = tmp_path / "episode000_seed0.gif"
    assert gif.exists() and gif.read_bytes()[:3] == b"GIF"
