"""Keep the node's resident memory at its working set (glibc malloc tuning, Linux only).

A registration allocates and frees a few hundred MB of numpy/torch temporaries (voxelized
patches, similarity and consistency matrices). glibc keeps freed heap memory for reuse, spread
over one arena per thread that ever allocated concurrently, so without help the RSS climbs to
the high-water mark of every arena and stays there:

- `limit_arenas` caps the number of malloc arenas (``M_ARENA_MAX``); call it before threads
  start allocating (the node's ``main`` does);
- `trim_heap` hands free heap pages back to the OS (``malloc_trim(0)``); the node calls it after
  each registration, which costs milliseconds;
- `keep_large_blocks` serves blocks up to a size from the heap instead of a fresh ``mmap``
  (``M_MMAP_THRESHOLD``, with ``M_TRIM_THRESHOLD`` raised alike). Every incoming cloud (3-5 MB,
  copied a few times between DDS, rmw and Python) otherwise gets new zeroed pages and page
  faults: a subscriber receiving 5 MB clouds at 15 Hz spent 13.7 ms of CPU per message with
  glibc's defaults and 7.4 ms with the buffers reused from the heap. The memory stays in the
  heap until `trim_heap`, which the node runs after each registration, or until more than
  ``trim_above`` bytes are free at the heap's top (the node: 16 MB; with 64 MB the node's RSS
  peaked about 25 MB higher in `benchmarks/bench_node.py run --duration 60`, 571-582 against
  548-562 MB, for about 0.1-0.2 s more latency at p95, in two runs each).

Both are no-ops returning False where glibc is not the allocator (musl, macOS, Windows).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging

_LOG = logging.getLogger(__name__)
_M_ARENA_MAX = -8  # from glibc's malloc.h
_M_MMAP_THRESHOLD = -3
_M_TRIM_THRESHOLD = -1
_UNSET = object()
_libc: object = _UNSET


def _glibc() -> ctypes.CDLL | None:
    global _libc
    if _libc is _UNSET:
        _libc = None
        try:
            libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
            if hasattr(libc, 'malloc_trim') and hasattr(libc, 'mallopt'):
                _libc = libc
        except OSError:
            _LOG.debug('no C library with malloc_trim: heap tuning off')
    return _libc  # type: ignore[return-value]


def available() -> bool:
    """True when the allocator is glibc's (the functions here do something)."""
    return _glibc() is not None


def limit_arenas(count: int) -> bool:
    """Use at most ``count`` malloc arenas from now on; True when glibc took it."""
    if count < 1:
        raise ValueError(f'count must be >= 1, got {count}')
    libc = _glibc()
    return bool(libc is not None and libc.mallopt(_M_ARENA_MAX, int(count)))


def trim_heap() -> bool:
    """Return free heap memory to the OS; True when some was released."""
    libc = _glibc()
    return bool(libc is not None and libc.malloc_trim(0))


def keep_large_blocks(max_bytes: int, *, trim_above: int | None = None) -> bool:
    """Serve allocations up to ``max_bytes`` from the heap (no ``mmap`` per block) and trim the
    heap's top automatically once more than ``trim_above`` bytes are free there (default twice
    ``max_bytes``); True when glibc took both settings."""
    if max_bytes < 1:
        raise ValueError(f'max_bytes must be >= 1, got {max_bytes}')
    trim_above = 2 * max_bytes if trim_above is None else trim_above
    if trim_above < 0:
        raise ValueError(f'trim_above must be >= 0, got {trim_above}')
    libc = _glibc()
    return bool(libc is not None and libc.mallopt(_M_MMAP_THRESHOLD, int(max_bytes))
                and libc.mallopt(_M_TRIM_THRESHOLD, int(trim_above)))
