"""cabbie: learn to route like an experienced taxi driver from GPS trajectories."""

import os

# PyTorch's CPU allocator backs large tensors with transparent huge pages when this is set (read
# at its first large allocation, so before torch is used). Training is memory-bound on this
# hardware, and without it a fresh gradient buffer costs a page fault per 4 KiB: the paper's
# LSTM trains 1.9-2.3x faster with it (bench/forecast.py prints the ratio). A value the user
# set is kept.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

__version__ = "0.1.0"
