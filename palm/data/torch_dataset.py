"""A thin `torch.utils.data.Dataset` over `WindowSampler` (the only module of palm.data that imports torch).

Samples stay numpy until the DataLoader's default collate turns them into tensors (strings into
lists), so what the trainer sees is exactly the sampler's documented contract.
"""

from __future__ import annotations

from typing import Any

import torch.utils.data

from palm.data.sampler import WindowSampler


class WindowDataset(torch.utils.data.Dataset):
    """Map-style dataset: item i is `sampler[i]`; safe in forked DataLoader workers."""

    def __init__(self, sampler: WindowSampler):
        self.sampler = sampler

    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.sampler[int(i)]
