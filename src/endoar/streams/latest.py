"""A thread-safe latest-value slot: the queue that joins pipeline stages running at different rates.

A producer `put()`s values; a consumer reads the newest one, never a backlog. Older values are
overwritten (dropped), so a slow consumer sees fresh data instead of an ever-growing delay, and
memory stays bounded (one value per slot, never an unbounded queue).

    slot = LatestValue[TrackingSample]("tracker")
    slot.put(sample)                         # producer thread, O(1), never blocks on the consumer
    value, t_ns, seq = slot.get()            # consumer, non-blocking
    got = slot.wait_newer(seq, timeout=0.1)  # consumer, waits at most 0.1 s for a value newer than seq

`seq` counts puts (1 for the first value, 0 while empty), so `seq_new - seq_old - 1` values were
dropped between two reads of the same consumer.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

from endoar.streams.records import now_ns

__all__ = ["LatestValue"]

T = TypeVar("T")


class LatestValue(Generic[T]):
    """One slot holding the most recent value, its time and a sequence number; thread-safe.

    Args:
        name: label used in `repr` and log messages.

    Any number of producers and consumers may share a slot. `close()` wakes every waiter; a closed
    slot still returns its last value from `get()`, and `wait_newer` no longer waits.
    """

    __slots__ = ("name", "_cond", "_value", "_t_ns", "_seq", "_closed")

    def __init__(self, name: str = "") -> None:
        self.name = name
        self._cond = threading.Condition(threading.Lock())
        self._value: T | None = None
        self._t_ns = 0
        self._seq = 0
        self._closed = False

    def __repr__(self) -> str:
        return f"LatestValue({self.name!r}, seq={self._seq}, closed={self._closed})"

    def put(self, value: T, t_ns: int | None = None) -> int:
        """Replace the value (the previous one is dropped) and wake waiters.

        Args:
            value: the new value.
            t_ns: its time, ns on the host monotonic clock; default now.

        Returns:
            The new sequence number (1 for the first put).
        """
        t = now_ns() if t_ns is None else int(t_ns)
        with self._cond:
            self._value = value
            self._t_ns = t
            self._seq += 1
            seq = self._seq
            self._cond.notify_all()
        return seq

    def get(self) -> tuple[T | None, int, int]:
        """The current value without waiting.

        Returns:
            (value, t_ns, seq); (None, 0, 0) while nothing was put.
        """
        with self._cond:
            return self._value, self._t_ns, self._seq

    def wait_newer(self, seq: int, timeout: float | None) -> tuple[T | None, int, int] | None:
        """Wait until the slot holds a value newer than `seq`, at most `timeout` seconds.

        Args:
            seq: the sequence number the caller already has (0 for none).
            timeout: seconds to wait at most; 0 polls; None waits until a put or `close()`.

        Returns:
            (value, t_ns, seq) of the newest value if its seq > `seq` (intermediate values are
            skipped), else None (timed out, or the slot was closed).
        """
        with self._cond:
            if self._seq <= seq and not self._closed:
                self._cond.wait_for(lambda: self._seq > seq or self._closed, timeout)
            if self._seq > seq:
                return self._value, self._t_ns, self._seq
            return None

    @property
    def seq(self) -> int:
        """Number of puts so far."""
        with self._cond:
            return self._seq

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Wake every waiter; later `wait_newer` calls return at once. `put` keeps working."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
