"""One cache of factorisations for every solver: byte bound, LRU order, fast path, LU thread.

A factorisation is found again by the exact matrix values it was made from (a blake2b
digest, and before it an exact comparison with the owner's latest values: the dynamics pass
the same K_BB every step, and the comparison runs at memory speed where the hash does not).
The latest values are copied for that comparison only up to ``FAST_PATH_MAX_BYTES``: a large
static matrix is factorised for seconds per lookup, against which hashing its values costs
little (about 1 GB/s), and a copy of them would add to the solve's peak memory.
Factors are counted against one byte bound over all owners, least recently used first: a
sweep over sizes keeps each discretisation's solver alive through jitted closures, so a bound
per solver would let a sweep's factors add up without limit.

Factors are made and freed on one long-lived thread of the cache. scipy's SuperLU tracks its
allocations per thread and leaks a factor freed on another thread than the one that made it
(scipy issue 15921); under jit the solves run on XLA's threads, so a factor freed there would
leak one factor per call of a jitted gradient. Every reference the cache hands out is dropped
by the caller before it returns, so the last reference dies in the cache, on its thread.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import functools
import hashlib
import itertools
import threading
import weakref

import numpy as np

__all__ = ["FactorCache", "CACHE_BYTES"]

# Factors kept beyond the newest, by their memory, over all owners together.
CACHE_BYTES = 2 * 1024**3
# Largest values copied for the exact-comparison fast path (module docstring).
FAST_PATH_MAX_BYTES = 64 * 2**20


class _Owner:
    __slots__ = ("entries", "last", "limit", "made", "hashed", "__weakref__")

    def __init__(self, limit):
        self.entries: dict = {}  # key -> factor
        self.last = None  # (values, key) of the latest lookup: the fast path
        self.limit = limit
        self.made = 0
        self.hashed = 0  # lookups that missed the fast path and hashed the values


class FactorCache:
    """Factorisations by owner and matrix values, under one byte bound.

    Args:
        max_bytes: bytes of the factors kept beyond the newest one (all owners together).

    The cache owns a thread; ``close()`` frees every factor on it and stops it (also when the
    cache is used as a context manager). ``thread_ident`` names that thread.
    """

    def __init__(self, max_bytes: int = CACHE_BYTES):
        self.max_bytes = int(max_bytes)
        self._owners: dict[int, _Owner] = {}
        self._use: dict = {}  # (owner id, key) -> use tick
        self._tick = itertools.count()
        self._lock = threading.RLock()
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mfpm-lu")
        self.thread_ident = self._pool.submit(threading.get_ident).result()
        self._closed = False

    # -- owners -------------------------------------------------------------------------
    def register(self, owner, count_limit: int = 4) -> None:
        """Give ``owner`` (any weak-referenceable object) a slot: at most ``count_limit`` of
        its factors are kept, and they are freed when the owner is garbage-collected."""
        oid = id(owner)
        with self._lock:
            self._owners[oid] = _Owner(int(count_limit))
        weakref.finalize(owner, self._forget, oid).atexit = False

    def _forget(self, oid):
        try:  # free on the LU thread, without waiting for it
            self._pool.submit(self._drop_owner, oid)
        except RuntimeError:  # the pool is shut down (close(), or interpreter exit)
            pass

    def _drop_owner(self, oid):
        with self._lock:
            o = self._owners.pop(oid, None)
            for key in list(self._use):
                if key[0] == oid:
                    del self._use[key]
        if o is not None:
            self._close_all(o.entries.values())
            o.entries.clear()
            o.last = None

    # -- lookups ------------------------------------------------------------------------
    def get(self, owner, data, make):
        """The factor of ``owner``'s matrix with values ``data``, made by ``make(data)`` on
        the cache's thread if it is not kept. ``make`` returns an object with ``.nbytes``
        (and optionally ``.close()``, called on the cache's thread when it is dropped)."""
        data = np.ascontiguousarray(np.asarray(data, np.float64))
        oid = id(owner)
        o = self._owners[oid]
        last = o.last
        if last is not None and last[0].shape == data.shape and np.array_equal(last[0], data):
            with self._lock:
                fac = o.entries.get(last[1])
                if fac is not None:
                    self._use[(oid, last[1])] = next(self._tick)
                    return fac
        del last
        o.hashed += 1
        key = hashlib.blake2b(data.view(np.uint8), digest_size=16).digest()
        with self._lock:
            fac = o.entries.get(key)
            if fac is not None:
                self._use[(oid, key)] = next(self._tick)
                o.last = _latest(data, key)
                return fac
        if self._closed:
            raise RuntimeError("FactorCache.get after close()")
        return self._pool.submit(self._make, oid, o, data, key, make).result()

    def _make(self, oid, o, data, key, make):
        with self._lock:
            o.last = None
            # Make room *before* factorising: the peak is the kept factors plus the new one.
            while len(o.entries) >= max(o.limit, 1):
                self._drop(oid, o, self._oldest(oid))
        self.evict(self.max_bytes)
        fac = make(data)
        with self._lock:
            o.made += 1
            o.entries[key] = fac
            self._use[(oid, key)] = next(self._tick)
            o.last = _latest(data, key)
        self.evict(self.max_bytes + fac.nbytes, keep=(oid, key))
        return fac

    def _oldest(self, oid):
        return min((k for k in self._use if k[0] == oid), key=self._use.__getitem__)[1]

    def _drop(self, oid, o, key):
        fac = o.entries.pop(key)
        self._use.pop((oid, key), None)
        if o.last is not None and o.last[1] == key:
            o.last = None
        self._close_all([fac])

    @staticmethod
    def _close_all(facs):
        for f in facs:
            close = getattr(f, "close", None)
            if close is not None:
                close()

    def evict(self, limit: int, keep=None) -> None:
        """Drop least recently used factors until their bytes are <= ``limit`` (never
        ``keep = (owner id, key)``). Runs on the cache's thread (submitted if called from
        another)."""
        if threading.get_ident() != self.thread_ident:
            return self._pool.submit(self.evict, limit, keep).result()
        with self._lock:
            while self.nbytes() > limit:
                cands = [k for k in self._use if k != keep]
                if not cands:
                    return
                oid, key = min(cands, key=self._use.__getitem__)
                self._drop(oid, self._owners[oid], key)

    def release_oversize(self, owner) -> None:
        """Drop ``owner``'s most recently used factor if it alone exceeds the byte bound.

        The next factorisation would drop it first anyway. A caller that knows its next
        values differ from that factor's calls this before computing them, so that the factor
        does not stay alive beside them and their temporaries (benchmarks/README.md, "Lamé
        1e5 with GCROT"). The factor's arrays go back to the system at once (glibc's
        ``malloc_trim``): its heap would keep them, and the new values' temporaries, mapped
        afresh, would come on top. Runs on the cache's thread (submitted if called from
        another)."""
        if threading.get_ident() != self.thread_ident:
            return self._pool.submit(self.release_oversize, owner).result()
        oid = id(owner)
        with self._lock:
            mine = [k for k in self._use if k[0] == oid]
            if not mine:
                return
            key = max(mine, key=self._use.__getitem__)[1]
            o = self._owners[oid]
            if o.entries[key].nbytes > self.max_bytes:
                self._drop(oid, o, key)
                _trim_heap()

    # -- inspection and release ---------------------------------------------------------
    def keys(self, owner) -> list:
        """``owner``'s kept keys, least recently used first."""
        oid = id(owner)
        with self._lock:
            return sorted(self._owners[oid].entries, key=lambda k: self._use[(oid, k)])

    def nbytes(self, owner=None) -> int:
        with self._lock:
            owners = self._owners.values() if owner is None else [self._owners[id(owner)]]
            return sum(f.nbytes for o in owners for f in o.entries.values())

    def made(self, owner) -> int:
        """Factorisations made for ``owner`` so far."""
        return self._owners[id(owner)].made

    def hashed(self, owner) -> int:
        """Lookups for ``owner`` that missed the fast path (no exact match with its latest
        values) and so hashed the values."""
        return self._owners[id(owner)].hashed

    def has_fast_path(self, owner) -> bool:
        return self._owners[id(owner)].last is not None

    def clear(self, owner=None) -> None:
        """Free ``owner``'s factors (all owners' if None) now, on the cache's thread."""

        def run():
            with self._lock:
                owners = (
                    list(self._owners.items())
                    if owner is None
                    else [(id(owner), self._owners[id(owner)])]
                )
                for oid, o in owners:
                    for key in list(o.entries):
                        self._drop(oid, o, key)
                    o.last = None

        if not self._closed:
            self._pool.submit(run).result()

    def close(self) -> None:
        """Free every factor on the cache's thread and stop the thread; idempotent."""
        if not self._closed:
            self.clear()
            self._closed = True
            self._pool.shutdown(wait=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _trim_heap() -> None:
    """Return the C heap's free memory to the system (glibc); a no-op where it is missing."""
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is not None:
        trim(0)


@functools.lru_cache(maxsize=1)
def _libc():
    try:
        return ctypes.CDLL(None)  # the process's own symbols, the C library's among them
    except OSError:
        return None


def _latest(data, key):
    """``(values, key)`` for the fast path, or None for values too large to keep a copy of."""
    return (data.copy(), key) if data.nbytes <= FAST_PATH_MAX_BYTES else None
