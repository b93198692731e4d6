"""The project's one way to Dask (acldt_opt/cluster.py): tasks handed back as they finish, through a
bounded submission window (docs/scaling.md SCALE-9)."""

from __future__ import annotations

import threading
import time

import pytest

from acldt_opt.cluster import completed

_lock = threading.Lock()
_state = {"now": 0, "most": 0}


def _task(shared: int, item: int) -> int:
    with _lock:
        _state["now"] += 1
        _state["most"] = max(_state["most"], _state["now"])
    time.sleep(0.01 * (item % 3))
    with _lock:
        _state["now"] -= 1
    return shared * item


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=4, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c


@pytest.mark.parametrize("window", [None, 1, 3, lambda: 2])
def test_every_task_comes_back_once_with_no_more_in_flight_than_the_window(client, window) -> None:
    _state.update(now=0, most=0)
    items = list(range(20))
    got = list(completed(client, _task, 10, items, window=window))
    assert sorted(i for i, _ in got) == items and all(r == 10 * items[i] for i, r in got)
    bound = {None: 4, 1: 1, 3: 3}.get(window, 2) if not callable(window) else 2  # None: the 4 threads
    assert 1 <= _state["most"] <= bound


def test_stopping_early_cancels_what_is_in_flight_and_submits_nothing_more(client) -> None:
    submitted = []
    real = client.submit

    def counting(*a, **k):
        submitted.append(1)
        return real(*a, **k)

    client.submit = counting
    try:
        stream = completed(client, _task, 1, list(range(50)), window=3)
        next(stream)
        stream.close()
    finally:
        del client.submit
    assert len(submitted) <= 4  # the window, and the one refill after the first result
