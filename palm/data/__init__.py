"""Episode data: the on-disk format, the window sampler, label makers, annotators, importers.

Nothing here imports torch except `palm.data.torch_dataset` (a DataLoader wrapper, imported on
demand). The format is documented in palm/data/README.md.
"""

from palm.data.format import Episode, EpisodeDataset, EpisodeFile, write_dataset, write_episode, write_index
from palm.data.sampler import WindowSampler

__all__ = ["Episode", "EpisodeDataset", "EpisodeFile", "WindowSampler", "write_dataset", "write_episode", "write_index"]
