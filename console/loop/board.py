"""The loop process's notice board: the latest state, in shared memory, for the UI process.

The loop process pickles its :class:`~console.runtime.Snapshot` onto a
``multiprocessing.shared_memory`` block several dozen times a second (and after every
request that changed something); the UI process reads the newest whenever it likes,
without asking: a UI that is busy, stopped (SIGSTOP) or reading a thousand times a
second costs the loop nothing, and the loop never waits for it.

Layout: a 16-byte header, ``seq`` (uint64) and ``length`` (uint64), then the pickle.
One writer, any number of readers, a *seqlock*: the writer makes ``seq`` odd, writes the
payload and its length, makes ``seq`` even again; a reader copies the payload between
two reads of an even, unchanged ``seq`` and retries otherwise. (x86 keeps stores in
order, which this relies on; the Python interpreter writes the header and the payload
with plain memory copies.)
"""

from __future__ import annotations

import pickle
import struct
import time
from multiprocessing import shared_memory
from typing import Any

__all__ = ["BoardError", "BoardWriter", "BoardReader", "DEFAULT_BOARD_BYTES"]

DEFAULT_BOARD_BYTES = 4 * 1024 * 1024
"""The block's size: a snapshot pickles to some 35 kB, a Baxter one with histograms to more."""
_HEADER = struct.Struct("<QQ")


class BoardError(RuntimeError):
    """A state that does not fit the board, or a board that could not be read."""


class BoardWriter:
    """The loop process's side: creates the block (its ``name`` goes to the UI process) and writes.

    Args:
        size: the block's size in bytes.
    """

    def __init__(self, size: int = DEFAULT_BOARD_BYTES) -> None:
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._buf = self._shm.buf
        _HEADER.pack_into(self._buf, 0, 0, 0)
        self._seq = 0

    @property
    def name(self) -> str:
        """The block's name, for :class:`BoardReader`."""
        return self._shm.name

    @property
    def seq(self) -> int:
        """How many states were written (even: none is being written now)."""
        return self._seq

    def write(self, state: Any) -> int:
        """Publish ``state`` (anything picklable); returns its sequence number.

        Raises:
            BoardError: it pickles to more than the block holds (nothing is changed then).
        """
        data = pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL)
        end = _HEADER.size + len(data)
        if end > len(self._buf):
            raise BoardError(f"the state pickles to {len(data)} bytes; the board holds {len(self._buf) - _HEADER.size}")
        self._seq += 1  # odd: being written
        _HEADER.pack_into(self._buf, 0, self._seq, 0)
        self._buf[_HEADER.size:end] = data
        self._seq += 1  # even: complete
        _HEADER.pack_into(self._buf, 0, self._seq, len(data))
        return self._seq

    def close(self) -> None:
        """Remove the block (the readers' copies of it stay readable until they close)."""
        self._buf = None  # type: ignore[assignment]
        self._shm.close()
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass


def _attach(name: str) -> shared_memory.SharedMemory:
    """Attach to the block ``name`` without taking it over: the loop process owns it. (Python
    3.11's ``SharedMemory`` registers an attached block with this process's resource tracker,
    which would unlink it when this process exits; ``track=False`` only came in 3.13.)"""
    try:
        return shared_memory.SharedMemory(name=name, track=False)  # type: ignore[call-arg]
    except TypeError:
        from multiprocessing import resource_tracker

        shm = shared_memory.SharedMemory(name=name)
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
        return shm


class BoardReader:
    """The UI process's side: reads the newest state, unpickled once per sequence number.

    Args:
        name: the writer's :attr:`BoardWriter.name`.
    """

    def __init__(self, name: str) -> None:
        self._shm = _attach(name)
        self._buf = self._shm.buf
        self._seq = -1
        self._state: Any = None

    def seq(self) -> int:
        """The sequence number of the newest complete state (0: none yet)."""
        seq, _length = _HEADER.unpack_from(self._buf, 0)
        return seq & ~1

    def read(self, timeout_s: float = 1.0) -> tuple[int, Any]:
        """``(seq, state)`` of the newest complete state (the cached one when nothing is new).

        Raises:
            BoardError: nothing was written yet, or no consistent copy within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            seq, length = _HEADER.unpack_from(self._buf, 0)
            if seq == self._seq:
                return seq, self._state
            if seq and not seq & 1:
                data = bytes(self._buf[_HEADER.size:_HEADER.size + length])
                again, _ = _HEADER.unpack_from(self._buf, 0)
                if again == seq:
                    self._seq, self._state = seq, pickle.loads(data)
                    return seq, self._state
            if time.monotonic() > deadline:
                raise BoardError("no state on the loop process's board" if not seq else
                                 "the loop process's board changed under every read")
            time.sleep(0.0002)

    def close(self) -> None:
        self._buf = None  # type: ignore[assignment]
        self._shm.close()
