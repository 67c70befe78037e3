"""A bounded, least-recently-used store for the host-side caches of compiled programs and
results (kept across calls, dropped oldest first beyond a limit)."""

from __future__ import annotations

import collections

__all__ = ["kept"]


def kept(store: collections.OrderedDict, key, make, limit: int):
    """``store[key]``, made by ``make()`` when missing; beyond ``limit`` entries the least
    recently used ones are dropped (their programs or results freed with them)."""
    if key not in store:
        store[key] = make()
        while len(store) > limit:
            store.popitem(last=False)
    store.move_to_end(key)
    return store[key]
