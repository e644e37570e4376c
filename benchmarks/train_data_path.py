"""Training data path benchmark: windows per second of `WindowSampler` vs `TrainingArrays`.

    OMP_NUM_THREADS=1 python benchmarks/train_data_path.py --data data/fruit1000 --cache runs/cache

Prints, in one run, the time to gather one batch of training windows (stride 3, with the newest
step's affordance targets and the frozen features the model reads) two ways:
  - `WindowSampler.batch`: one HDF5 read of labels and future frames per window (what the trainer
    did before), plus the feature-cache lookup;
  - `TrainingArrays.batch`: vectorized indexing into the flat memory-mapped arrays, plus the same
    lookup. Builds the arrays in --cache the first time (a few minutes for 1,000 episodes).
The feature cache must exist (the trainer writes it: `features-*.npy` in its cache_dir).
"""

from __future__ import annotations

import argparse
import glob
import time

import numpy as np

from palm.data.arrays import TrainingArrays
from palm.data.format import EpisodeDataset
from palm.data.sampler import WindowSampler


def _features(store: np.ndarray, offsets: np.ndarray, episode: np.ndarray, frame_index: np.ndarray) -> np.ndarray:
    rows = (offsets[episode][:, None] + frame_index).reshape(-1)
    order = np.argsort(rows, kind="stable")
    out = np.empty((len(rows), *store.shape[1:]), np.float32)  # (b*T, C, 1+P, Dv)
    out[order] = store[rows[order]]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="episode dataset directory")
    ap.add_argument("--cache", required=True, help="the trainer's cache_dir (features-*.npy, arrays-*)")
    ap.add_argument("--batch", type=int, default=64, help="windows per batch (default 64)")
    ap.add_argument("--repeats", type=int, default=5, help="timed batches per path (default 5)")
    ap.add_argument("--map-size", type=int, default=32, help="affordance map side (tiny: 32)")
    args = ap.parse_args()

    ds = EpisodeDataset(args.data)
    found = sorted(glob.glob(f"{args.cache}/features-*[0-9a-f].npy"))
    if not found:
        raise SystemExit(
            f"train_data_path: --cache: no features-*.npy in {args.cache}; run palm-train once to build it"
        )
    store = np.load(found[0], mmap_mode="r")
    arrays = TrainingArrays(ds, args.cache, map_size=args.map_size)
    sampler = WindowSampler(ds, history=7, chunk=3, stride=3, map_size=args.map_size, load_images=False)
    rng = np.random.default_rng(0)
    timings = {}
    for name in ("WindowSampler", "TrainingArrays"):
        ts = []
        for _ in range(args.repeats):
            index = rng.integers(0, len(arrays), args.batch)
            t0 = time.perf_counter()
            b = sampler.batch(index) if name == "WindowSampler" else arrays.batch(index, 7, 3, 3)
            _features(store, arrays.offsets, np.asarray(b["episode"]), b["frame_index"])
            ts.append(time.perf_counter() - t0)
        timings[name] = float(np.median(ts))
        rate = args.batch / timings[name]
        print(f"{name:15s} {timings[name] * 1e3:8.0f} ms per {args.batch} windows  ({rate:7.1f} windows/s)")
    print(f"speed-up: {timings['WindowSampler'] / timings['TrainingArrays']:.1f}x")


if __name__ == "__main__":
    main()
