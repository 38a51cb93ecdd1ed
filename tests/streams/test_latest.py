"""LatestValue: latest-value semantics (drop old, never queue), non-blocking get, bounded waits, threads."""

from __future__ import annotations

import threading
import time

import pytest

from endoar.streams.latest import LatestValue


def test_smoke_empty_slot():
    slot = LatestValue[int]("x")
    assert slot.get() == (None, 0, 0)
    assert slot.seq == 0
    assert slot.wait_newer(0, 0) is None


def test_feature_put_returns_seq_and_get_is_latest():
    slot = LatestValue[str]()
    assert slot.put("a", t_ns=10) == 1
    assert slot.put("b", t_ns=20) == 2
    assert slot.put("c", t_ns=30) == 3
    assert slot.get() == ("c", 30, 3)  # "a" and "b" were dropped, not queued


def test_feature_wait_newer_skips_intermediate_values():
    slot = LatestValue[int]()
    for i in range(100):
        slot.put(i)
    value, _t, seq = slot.wait_newer(0, 0.0)
    assert (value, seq) == (99, 100)
    assert slot.wait_newer(seq, 0.0) is None  # nothing newer than what we hold
    slot.put(100)
    assert slot.wait_newer(seq, 0.0)[0] == 100


def test_feature_put_default_time_is_monotonic_now():
    slot = LatestValue[int]()
    t0 = time.monotonic_ns()
    slot.put(1)
    t1 = time.monotonic_ns()
    assert t0 <= slot.get()[1] <= t1


def test_feature_wait_newer_times_out_within_bounds():
    slot = LatestValue[int]()
    t0 = time.perf_counter()
    assert slot.wait_newer(0, 0.05) is None
    dt = time.perf_counter() - t0
    assert 0.045 <= dt < 0.5


def test_feature_wait_newer_wakes_on_put_from_other_thread():
    slot = LatestValue[int]()
    threading.Timer(0.02, slot.put, args=(7,)).start()
    t0 = time.perf_counter()
    got = slot.wait_newer(0, 2.0)
    assert got is not None and got[0] == 7
    assert time.perf_counter() - t0 < 1.0


def test_feature_close_wakes_waiters_and_keeps_value():
    slot = LatestValue[int]()
    slot.put(5)
    results = []
    th = threading.Thread(target=lambda: results.append(slot.wait_newer(1, None)))
    th.start()
    time.sleep(0.02)
    slot.close()
    th.join(1.0)
    assert not th.is_alive()
    assert results == [None]
    assert slot.closed
    assert slot.get()[0] == 5
    t0 = time.perf_counter()
    assert slot.wait_newer(1, 5.0) is None  # closed: returns at once
    assert time.perf_counter() - t0 < 0.1
    assert slot.wait_newer(0, 5.0)[0] == 5  # but a newer value is still handed out


def test_property_threads_many_producers_one_consumer():
    """4 producers x 5,000 puts: seq counts every put, values per producer arrive in order,
    the consumer never sees a value older than one it saw, and memory stays one slot."""
    slot = LatestValue[tuple[int, int]]()
    n_prod, n_put = 4, 5000
    start = threading.Barrier(n_prod + 1)
    seen: list[tuple[int, int]] = []
    done = threading.Event()

    def producer(p):
        start.wait()
        for i in range(n_put):
            slot.put((p, i))

    def consumer():
        start.wait()
        seq = 0
        while not done.is_set() or slot.seq > seq:
            got = slot.wait_newer(seq, 0.01)
            if got is not None:
                seen.append(got[0])
                assert got[2] > seq
                seq = got[2]

    threads = [threading.Thread(target=producer, args=(p,)) for p in range(n_prod)]
    cons = threading.Thread(target=consumer)
    for t in threads + [cons]:
        t.start()
    for t in threads:
        t.join(10)
    done.set()
    cons.join(10)
    assert slot.seq == n_prod * n_put
    last = {}
    for p, i in seen:
        assert i > last.get(p, -1)  # per producer: strictly increasing, never an old value
        last[p] = i
    assert slot.get()[0][1] == n_put - 1  # the final value is some producer's last put
    assert 1 <= len(seen) <= n_prod * n_put


@pytest.mark.parametrize("timeout", [0.0, 0.01])
def test_exception_free_on_repeated_polls(timeout):
    slot = LatestValue[int]()
    for _ in range(10):
        assert slot.wait_newer(0, timeout) is None
