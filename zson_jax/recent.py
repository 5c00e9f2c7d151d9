"""A bounded per-process memo: what a process builds again and again (the experiments of a sweep, the tests)
is built once, and a process that builds many keeps only the last few."""

from __future__ import annotations

import os
from collections import OrderedDict


class Recent:
    """The last `keep` values by key; the least recently used is dropped first."""

    def __init__(self, keep: int):
        self.keep = keep
        self._items: OrderedDict = OrderedDict()

    def get(self, key):
        if key not in self._items:
            return None
        self._items.move_to_end(key)
        return self._items[key]

    def put(self, key, value):
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.keep:
            self._items.popitem(last=False)
        return value


def file_key(path):
    """A memo's key for a file's contents: its path with its mtime and size (None stays None: a packaged file)."""
    if path is None:
        return None
    try:
        st = os.stat(path)
    except OSError:
        return str(path)
    return str(path), st.st_mtime_ns, st.st_size
