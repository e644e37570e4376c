"""palm-sim --record writes videos, a frame and the progress plot."""

import json

import cv2
import numpy as np

from palm.eval import sim_cli


def test_record_writes_mp4_plot_frame_and_summary(tmp_path):
    sim_cli.run(
        [
            "--policy",
            "expert",
            "--episodes",
            "1",
            "--seed",
            "2",
            "--max-steps",
            "12",
            "--image-size",
            "64",
            "--record",
            str(tmp_path),
            "--quiet",
            "--perturb",
            "lighting@5",
        ]
    )
    video = tmp_path / "episode000_seed2.mp4"
    cap = cv2.VideoCapture(str(video))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and frames == 12
    import av

    with av.open(str(video)) as box:  # H.264, the codec browsers play
        assert box.streams.video[0].codec_context.name == "h264"
    assert frame.shape[:2] == (34 + 256, 2 * 256)  # a text band over two cameras side by side
    plot = cv2.imread(str(tmp_path / "episode000_seed2_progress.png"))
    assert plot is not None and plot.shape[0] > 100
    assert cv2.imread(str(tmp_path / "episode000_seed2_frame.png")) is not None
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == 1 and summary["episodes_detail"][0]["events"][0]["kind"] == "lighting"


def test_record_gif(tmp_path):
    sim_cli.run(
        [
            "--policy",
            "expert",
            "--episodes",
            "1",
            "--max-steps",
            "4",
            "--image-size",
            "32",
            "--record",
            str(tmp_path),
            "--video-format",
            "gif",
            "--quiet",
        ]
    )
    gif = tmp_path / "episode000_seed0.gif"
    assert gif.exists() and gif.read_bytes()[:3] == b"GIF"


def test_without_h264_the_video_falls_back_to_mpeg4(tmp_path, monkeypatch):
    from palm.sim import record

    monkeypatch.setattr(record, "write_h264", lambda path, frames, fps: False)
    rec = record.EpisodeRecorder()
    for t in range(3):
        rec.add({"base": np.full((32, 32, 3), 40 * t, np.uint8)}, 0, 1, "x", 0.5)
    path = rec.write_video(tmp_path / "v.mp4")
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    assert int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") == b"FMP4"  # MPEG-4 Part 2
    cap.release()
