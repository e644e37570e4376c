"""Recording an episode: both cameras side by side with the subtask and progress overlaid, written
as an H.264 mp4 (PyAV; OpenCV's MPEG-4 Part 2 when PyAV is missing) or a GIF, and a PNG plot of
progress and subtask over time (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from palm_client.contract import CONTROL_HZ

BAND = 34  # pixels of text band above the images
DISPLAY_SIZE = 256  # each camera is shown at this size in videos


def compose_frame(
    images: dict[str, np.ndarray],
    text_lines: list[str] | None = None,
    progress: float | None = None,
    display: int = DISPLAY_SIZE,
) -> np.ndarray:
    """Cameras side by side (upscaled to `display`), a text band on top, a progress bar under it.
    Returns (BAND + display, display * n_cameras, 3) uint8 RGB."""
    tiles = [
        cv2.resize(np.ascontiguousarray(img), (display, display), interpolation=cv2.INTER_NEAREST)
        for img in images.values()
    ]
    body = np.concatenate(tiles, axis=1)
    band = np.full((BAND, body.shape[1], 3), 24, dtype=np.uint8)
    for i, line in enumerate((text_lines or [])[:2]):
        cv2.putText(band, line[:90], (6, 13 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (235, 235, 235), 1, cv2.LINE_AA)
    if progress is not None:
        width = int(np.clip(progress, 0.0, 1.0) * body.shape[1])
        band[-4:, :width] = (80, 200, 90)
    return np.concatenate([band, body], axis=0)


def subtask_axis(ax, count: int) -> None:
    """Subtasks numbered from 1 as in the video's overlay (plot index + 1), whole ticks, "done" past the last."""
    n = max(int(count), 1)
    ax.set_ylim(0.5, n + 1.5)
    ax.set_yticks(range(1, n + 2), [str(k) for k in range(1, n + 1)] + ["done"])
    ax.set_ylabel("subtask")


def write_h264(path: Path, frames: list[np.ndarray], fps: float) -> bool:
    """H.264 (yuv420p, plays in browsers) with PyAV's bundled libx264; False if that is not available."""
    try:
        import av
    except ImportError:
        return False
    h, w = frames[0].shape[:2]
    try:
        with av.open(str(path), "w") as box:
            stream = box.add_stream("libx264", rate=int(round(fps)))
            stream.width, stream.height, stream.pix_fmt = w - w % 2, h - h % 2, "yuv420p"  # 4:2:0 needs even sizes
            stream.options = {"crf": "20", "preset": "veryfast"}
            for f in frames:
                frame = av.VideoFrame.from_ndarray(
                    np.ascontiguousarray(f[: stream.height, : stream.width]), format="rgb24"
                )
                box.mux(stream.encode(frame))
            box.mux(stream.encode())
    except (av.FFmpegError, ValueError):  # no libx264 in this build of FFmpeg
        path.unlink(missing_ok=True)
        return False
    return True


def write_mp4v(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """MPEG-4 Part 2 with OpenCV (no browser plays it; desktop players do)."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open an mp4v writer for {path}")
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


class EpisodeRecorder:
    """Collects the camera images and per-step curves of one episode; frames are composed when
    written, so curves known only at the end (the expert's progress labels) still get overlaid."""

    def __init__(self, fps: float = CONTROL_HZ):
        self.fps = fps
        self.images: list[dict[str, np.ndarray] | None] = []
        self.progress: list[float] = []  # predicted (or label) progress per step, NaN if unknown
        self.subtask_pred: list[float] = []  # the policy's subtask index, NaN if unknown
        self.subtask_true: list[int] = []  # the simulator's subtask index (detectors)
        self.captions: list[str] = []
        self.subtask_count = 0
        self.events: list[tuple[int, str]] = []

    def add(
        self,
        images: dict[str, np.ndarray] | None,
        subtask_true: int,
        subtask_count: int,
        instruction: str,
        progress: float | None = None,
        subtask_pred: int | None = None,
    ) -> None:
        self.images.append(None if images is None else {k: np.array(v) for k, v in images.items()})
        self.progress.append(np.nan if progress is None else float(progress))
        self.subtask_pred.append(np.nan if subtask_pred is None else float(subtask_pred))
        self.subtask_true.append(int(subtask_true))
        self.captions.append(instruction)
        self.subtask_count = subtask_count

    def mark(self, step: int, kind: str) -> None:
        self.events.append((step, kind))

    @property
    def frames(self) -> list[np.ndarray]:
        out = []
        for t, images in enumerate(self.images):
            if images is None:
                continue
            sub, progress, pred = self.subtask_true[t], self.progress[t], self.subtask_pred[t]
            n = self.subtask_count
            head = (
                f"t={t:3d}  subtask {sub + 1} of {n}: {self.captions[t]}"
                if sub < n
                else f"t={t:3d}  all {n} subtasks done"
            )
            extra = []
            if not np.isnan(progress):
                extra.append(f"progress {progress:.2f}")
            if not np.isnan(pred):
                extra.append(f"policy: subtask {int(pred) + 1}" if pred < self.subtask_count else "policy: done")
            extra += [kind for step, kind in self.events if step == t]
            out.append(compose_frame(images, [head, "  ".join(extra)], None if np.isnan(progress) else progress))
        return out

    def write_video(self, path: str | Path) -> Path:
        """mp4 (H.264, or mp4v without PyAV) or GIF by the suffix; returns the path written."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        frames = self.frames
        if not frames:
            raise ValueError("write_video: no frames recorded (was the episode rendered?)")
        if path.suffix.lower() == ".gif":
            anim = cv2.Animation()
            anim.frames = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in frames]
            anim.durations = [int(1000 / self.fps)] * len(frames)
            ok = cv2.imwriteanimation(str(path), anim)
            if not ok:
                raise RuntimeError(f"OpenCV could not write the GIF {path}")
            return path
        if not write_h264(path, frames, self.fps):  # browsers play H.264; MPEG-4 Part 2 only as a fallback
            write_mp4v(path, frames, self.fps)
        return path

    def write_frame(self, path: str | Path, index: int | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        frames = self.frames
        frame = frames[len(frames) // 2 if index is None else index]
        cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        return path

    def write_plot(self, path: str | Path, title: str = "", progress_label: str = "predicted progress") -> Path:
        """Progress (left axis) and subtask index (right axis) over control steps, events dashed."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        steps = np.arange(len(self.subtask_true))
        fig, ax = plt.subplots(figsize=(8, 3.2), dpi=100)
        ax.plot(steps, self.progress, color="tab:green", label=progress_label)
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("control step (10 Hz)")
        ax.set_ylabel("progress")
        ax2 = ax.twinx()
        ax2.step(steps, np.asarray(self.subtask_true) + 1, where="post", color="tab:blue", label="subtask (simulator)")
        if not np.all(np.isnan(self.subtask_pred)):
            ax2.step(
                steps,
                np.asarray(self.subtask_pred) + 1,
                where="post",
                color="tab:orange",
                linestyle="--",
                label="subtask (policy)",
            )
        subtask_axis(ax2, self.subtask_count)
        for step, kind in self.events:
            ax.axvline(step, color="gray", linestyle=":", linewidth=1)
            ax.text(step, 1.0, kind, fontsize=7, rotation=90, va="top", color="gray")
        lines = ax.get_legend_handles_labels()
        lines2 = ax2.get_legend_handles_labels()
        ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="upper left", fontsize=7)
        ax.set_title(title, fontsize=9)
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)
        return path
