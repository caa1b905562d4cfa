"""The scans of a request handed to a worker process in shared memory instead of its pipe.

Through the pipe, the two scans of a KITTI request (6 MB) are pickled, written, read and
unpickled: 6-10 ms of the service's own time per request. Instead each worker slot of the
service keeps one ``multiprocessing.shared_memory`` block (:class:`Block`), as large as the
largest request so far: the scans are copied into it (its pages are mapped once, not per
request) and the worker is sent only its name and layout. The worker maps the block for the
request and reads the scans in place, read-only (:func:`attached`); the service writes the
block again only for the slot's next request, after the worker has answered or died.

Should anything in the worker still hold a view of the block when the request is done (its
mapping must not be closed then), the worker says so (``kept``) and the service gives the block
up to it: unlinked, so that it lives on only in that mapping, and a new block is made for the
next request. Should the worker find the block gone (a cleaner of /dev/shm, systemd's
RemoveIPC), it says so (``gone``) and the service makes a new one, and sends that request's
scans through the pipe. Scans smaller than :data:`MIN_SHARED_BYTES`, or a block that cannot be had
(no shared memory, or too little of it free), go through the pipe as before.

The worker uses the service's resource tracker (a spawned process inherits it), which unlinks
any block the service leaves behind if the service itself dies.
"""

from __future__ import annotations

import gc
import logging
import os
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import resource_tracker, shared_memory
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["MIN_SHARED_BYTES", "Block", "Lease", "attached"]

log = logging.getLogger(__name__)

MIN_SHARED_BYTES = 1 << 20
"""Arrays smaller than this together go through the pipe (a block costs more than it saves)."""

_ALIGN = 64
_SHM_DIR = "/dev/shm"  # where Linux keeps the blocks (a tmpfs: 64 MB in a default Docker container)
_KEPT: list[shared_memory.SharedMemory] = []  # a worker's mappings that a view outlived


def _room(nbytes: int) -> bool:
    """Whether the shared-memory filesystem has room for ``nbytes`` more, twice over (a tmpfs
    that runs full kills the writer with SIGBUS instead of failing the allocation); True where
    there is no such filesystem to ask."""
    try:
        st = os.statvfs(_SHM_DIR)
    except OSError:
        return True
    return st.f_bavail * st.f_frsize >= 2 * nbytes


class Block:
    """One worker slot's shared block, made on first use and grown as requests need."""

    def __init__(self, min_bytes: int | None = MIN_SHARED_BYTES) -> None:
        self.min_bytes = min_bytes  # None: never used
        self._shm: shared_memory.SharedMemory | None = None
        self._warned = False

    @property
    def name(self) -> str | None:
        return self._shm.name if self._shm is not None else None

    def put(self, arrays: Mapping[str, NDArray[Any] | None]) -> dict[str, Any] | None:
        """The non-None ``arrays`` written into the block: the reference the worker gets, or
        None when they are smaller than ``min_bytes`` together (or ``min_bytes`` is None) or no
        block could be had."""
        given = {k: np.ascontiguousarray(v) for k, v in arrays.items() if v is not None}
        layout: dict[str, tuple[int, list[int], str]] = {}
        size = 0
        for name, arr in given.items():
            layout[name] = (size, list(arr.shape), arr.dtype.str)
            size += -(-arr.nbytes // _ALIGN) * _ALIGN
        if self.min_bytes is None or size < max(self.min_bytes, 1):
            return None
        if self._shm is None or self._shm.size < size:
            self.drop()
            want = size + size // 4  # room for a somewhat larger scan next time
            why = None if _room(want) else f"less than {2 * want} bytes free in {_SHM_DIR}"
            if why is None:
                try:
                    self._shm = _backed(want)
                except (OSError, MemoryError) as exc:
                    why = f"{type(exc).__name__}: {exc}"
            if why is not None:
                if not self._warned:  # once per slot, not once a request
                    log.warning("no shared block of %d bytes (%s): scans go through the pipe", want, why)
                    self._warned = True
                return None
        shm = self._shm
        assert shm is not None  # made above, or the pipe was chosen
        for name, arr in given.items():
            off, shape, dtype = layout[name]
            np.ndarray(tuple(shape), dtype=np.dtype(dtype), buffer=shm.buf, offset=off)[...] = arr
        return {"name": shm.name, "arrays": layout}

    def drop(self) -> None:
        """Unlink the block (a worker's mapping of it stays valid until closed)."""
        shm, self._shm = self._shm, None
        if shm is not None:
            _release(shm)


def _release(shm: shared_memory.SharedMemory) -> None:
    try:
        shm.unlink()
    except FileNotFoundError:  # removed by someone else: the resource tracker still counts it
        resource_tracker.unregister(getattr(shm, "_name", shm.name), "shared_memory")
    except OSError as exc:
        log.debug("shared block %s: %s", shm.name, exc)
    try:
        shm.close()
    except (OSError, BufferError) as exc:
        log.debug("shared block %s: %s", shm.name, exc)


def _backed(size: int) -> shared_memory.SharedMemory:
    """A new block of ``size`` bytes whose every page is backed now. A tmpfs page first written
    when the filesystem is full raises SIGBUS, not an error; posix_fallocate fails cleanly
    instead (ENOSPC), and so does the service when several slots make blocks at once."""
    shm = shared_memory.SharedMemory(create=True, size=size)
    try:
        fd = getattr(shm, "_fd", -1)  # (POSIX; the module keeps the descriptor open)
        if hasattr(os, "posix_fallocate") and fd >= 0:
            os.posix_fallocate(fd, 0, size)
        else:
            np.frombuffer(shm.buf, dtype=np.uint8)[:] = 0  # type: ignore[arg-type]  # buf is set while open
    except BaseException:
        _release(shm)
        raise
    return shm


@dataclass
class Lease:
    """A worker's mapping of a block for one request: ``arrays`` read-only views into it;
    ``kept`` True when a view outlived the request and the mapping could not be closed."""

    arrays: dict[str, NDArray[Any]] = field(default_factory=dict)
    kept: bool = False


@contextmanager
def attached(ref: Mapping[str, Any]) -> Iterator[Lease]:
    """The worker's side: the arrays of the block ``ref`` names, for the ``with`` block only.
    Raises OSError when the block is gone."""
    shm = shared_memory.SharedMemory(name=ref["name"])
    # Every view is made from ``root``, and numpy makes ``root`` the base of each of them and of
    # every view taken from those: a reference to ``root`` beyond this frame's is a live view.
    # (numpy does not keep the block's buffer exported: close() would unmap the memory under
    # such a view instead of refusing.)
    root: NDArray[np.uint8] = np.ndarray((shm.size,), dtype=np.uint8, buffer=shm.buf)
    lease = Lease({name: _view(root, *where) for name, where in ref["arrays"].items()})
    try:
        yield lease
    finally:
        lease.arrays.clear()
        if sys.getrefcount(root) > 2:  # (the name ``root`` and getrefcount's argument)
            gc.collect()  # a view in a reference cycle (a traceback kept with a log record) is garbage
        if sys.getrefcount(root) > 2:
            lease.kept = True
            _KEPT.append(shm)  # its mapping stays, for the views; the block must never be written again
            log.error("a view of shared block %s outlived its request; the service gives the block up", ref["name"])
        else:
            del root
            shm.close()


def _view(root: NDArray[np.uint8], offset: int, shape: list[int], dtype: str) -> NDArray[Any]:
    dt = np.dtype(dtype)
    view: NDArray[Any] = root[offset:offset + int(np.prod(shape, dtype=np.int64)) * dt.itemsize].view(dt)
    view = view.reshape(tuple(shape))
    view.flags.writeable = False
    return view

