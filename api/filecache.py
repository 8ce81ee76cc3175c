"""A small cache of things computed from files, valid while the files are unchanged.

Campaign detail and progress are read far more often (PLC and MES dashboards poll them) than
campaign files change; parsing a 50-scan samples.jsonl takes tens of ms. An entry is keyed by
the size and modification time (ns) of every file it was computed from, so an append to a
running campaign's samples is seen on the next read.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

__all__ = ["StatCache"]


def _stamp(path: Path):
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return (st.st_size, st.st_mtime_ns, st.st_ino)


class StatCache:
    """LRU of ``capacity`` entries: ``get(name, paths, compute)`` returns compute() for the files
    ``paths`` as they are now, computing it again only when one of them changed."""

    def __init__(self, capacity: int = 128):
        self.capacity = capacity
        self._entries: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def peek(self, name: str, paths: tuple[Path, ...]):
        """The cached value if the files are unchanged, else None (nothing is computed)."""
        stamp = tuple(_stamp(Path(p)) for p in paths)
        with self._lock:
            hit = self._entries.get(name)
            if hit is not None and hit[0] == stamp:
                self.hits += 1
                return hit[1]
        return None

    def get(self, name: str, paths: tuple[Path, ...], compute: Callable[[], object]):
        stamp = tuple(_stamp(Path(p)) for p in paths)
        with self._lock:
            hit = self._entries.get(name)
            if hit is not None and hit[0] == stamp:
                self._entries.move_to_end(name)
                self.hits += 1
                return hit[1]
        value = compute()
        with self._lock:
            self.misses += 1
            self._entries[name] = (stamp, value)
            self._entries.move_to_end(name)
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
        return value
