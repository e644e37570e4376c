"""Merge episode datasets into one without copying: `python -m palm.data.merge --out DIR SRC [SRC ...]`.

The merged directory holds a `dataset.json` whose episodes are those of the sources in the order
given (episode indices renumbered from 0) and an `episodes/` folder of relative symbolic links to
the sources' files, so a merge of gigabytes takes a second and the sources must stay where they
are. The trainer holds out a dataset's last episodes: list the source whose held-out episodes you
want to keep last. The sources must agree on cameras and image size. Each entry names its source
and its index there, so the trainer copies a source's cached frozen features instead of encoding
its frames again.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

from palm.data.format import EPISODE_DIR, INDEX_FILE, EpisodeDataset, episode_filename, write_index
from palm_client.usage import ArgumentParser, UsageError, run_cli

SAME_KEYS = ("cameras", "image_size", "control_hz")  # what every source must agree on


def merge_datasets(out: str | os.PathLike, sources: Sequence[str | os.PathLike]) -> Path:
    """Write the merged dataset `out` (which must not exist yet) from `sources`; returns its index."""
    out = Path(out)
    if (out / INDEX_FILE).exists():
        raise FileExistsError(
            f"{out / INDEX_FILE}: a dataset is already there (datasets are written once); choose another --out"
        )
    if not sources:
        raise ValueError("sources: expected at least one dataset directory, got none")
    datasets = [EpisodeDataset(s) for s in sources]
    first = datasets[0]
    for ds in datasets[1:]:
        for key in SAME_KEYS:
            if ds.meta.get(key) != first.meta.get(key):
                raise ValueError(
                    f"{ds.root}: {key}: expected {first.meta.get(key)!r} like {first.root}, got {ds.meta.get(key)!r}"
                )
    (out / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
    entries: list[dict[str, Any]] = []
    for ds in datasets:
        for position, entry in enumerate(ds.entries):
            index = len(entries)
            link = out / episode_filename(index)
            target = (ds.root / entry["file"]).resolve()
            if not target.is_file():
                raise FileNotFoundError(f"{target}: episode {entry['index']} of {ds.root} is missing")
            link.symlink_to(os.path.relpath(target, link.parent))
            entries.append(
                {
                    **entry,
                    "index": index,
                    "file": episode_filename(index),
                    "source": str(ds.root.resolve()),
                    "source_index": position,
                }
            )
    meta = {key: first.meta.get(key) for key in SAME_KEYS}
    meta["created_by"] = "palm.data.merge"
    meta["merged_from"] = [
        {"root": str(ds.root.resolve()), "episodes": len(ds), "collection": ds.meta.get("collection")}
        for ds in datasets
    ]
    return write_index(out, entries, meta)


def main(argv: list[str] | None = None) -> int:
    return run_cli("palm.data.merge", _main, argv)


def _main(argv: list[str] | None) -> int:
    p = ArgumentParser(
        prog="python -m palm.data.merge",
        description=__doc__.split("\n\n")[0],
        epilog="example:\n  python -m palm.data.merge --out data/fruit-mixed data/fruit-recovery300 data/fruit1000",
    )
    p.add_argument("--out", required=True, help="the merged dataset's directory (must not hold a dataset yet)")
    p.add_argument("sources", nargs="+", help="dataset directories (palm-collect output), in order")
    a = p.parse_args(argv)
    try:
        index = merge_datasets(a.out, a.sources)
    except FileExistsError as exc:
        raise UsageError("--out", str(exc)[:400]) from None
    except (FileNotFoundError, ValueError) as exc:
        raise UsageError("sources", str(exc)[:400]) from None
    doc = json.loads(index.read_text())
    print(
        f"merged into {a.out}: {doc['num_episodes']} episodes, {doc['num_steps']} steps from {len(a.sources)} source(s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
