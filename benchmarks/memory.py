"""Peak live tensor memory of a call, on any device.

CUDA has ``torch.cuda.max_memory_allocated``; the CPU allocator keeps no such statistic and RSS
hides freed-and-reused buffers. :class:`PeakTensorMemory` counts the bytes of every storage an
operator creates while it is active and subtracts them when the storage is freed.
"""

from __future__ import annotations

import weakref

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten


class PeakTensorMemory(TorchDispatchMode):
    """``with PeakTensorMemory() as m: f()`` then ``m.peak_bytes``: the most bytes alive at once."""

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak_bytes = 0
        self._seen: set[int] = set()

    def _release(self, key: int, nbytes: int) -> None:
        self._seen.discard(key)
        self.live -= nbytes

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor):
                storage = t.untyped_storage()
                key = storage.data_ptr()
                if key in self._seen or storage.nbytes() == 0:
                    continue  # a view, or an in-place result
                self._seen.add(key)
                self.live += storage.nbytes()
                self.peak_bytes = max(self.peak_bytes, self.live)
                weakref.finalize(storage, self._release, key, storage.nbytes())
        return out
