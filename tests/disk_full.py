"""A full disk for the dataset writers: the next write puts half its bytes down, then fails."""

from __future__ import annotations

import contextlib
import errno

from cellcal import dataset


@contextlib.contextmanager
def disk_full_halfway(monkeypatch):
    """Inside the block, every line the writers of cellcal.dataset and cellcal.sweep append
    writes half its bytes and raises OSError(ENOSPC), as a disk that fills up mid-line does."""
    real = dataset._write_all

    def write(fh, data):
        real(fh, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(dataset, "_write_all", write)
    try:
        yield
    finally:
        monkeypatch.setattr(dataset, "_write_all", real)
