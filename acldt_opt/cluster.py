"""The project's one way to a Dask cluster: a client of a local cluster or of a running scheduler, and
independent tasks run on it with their results handed back as they finish.

Used by the Monte Carlo campaigns (:mod:`acldt_opt.robustness.campaign`) and the ACLDT's every-basis
search (:mod:`acldt_opt.optimize.acldt`, ``starts_map``). It imports nothing of the project but
:mod:`acldt_opt.errors` (an unreachable scheduler is a :class:`~acldt_opt.errors.UsageError`: one
line, exit 2), and Dask only when a client is made.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from .errors import UsageError

#: the ``--scheduler`` values that ask for no cluster (this process) and for a local one; anything else is
#: a running scheduler's address
SERIAL = "serial"
LOCAL = "local"
#: how long a client tries to reach a running scheduler before the address is reported as unreachable
CONNECT_TIMEOUT_S = 10.0


@contextmanager
def dask_client(scheduler: str | None, workers: int = 2) -> Iterator[Any]:
    """A ``distributed.Client``: of a new local cluster of ``workers`` processes, one thread each
    (``scheduler`` None or :data:`LOCAL`), closed with the client; or of the running scheduler at
    ``scheduler`` (``tcp://HOST:PORT``), whose workers must be able to import this project. A scheduler
    that cannot be reached within :data:`CONNECT_TIMEOUT_S` (or an address that is not one) is a
    :class:`UsageError` naming it."""
    from distributed import Client, LocalCluster

    cluster = None
    if scheduler is None or scheduler == LOCAL:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, ValueError, TypeError) as exc:
            raise UsageError(f"--scheduler {scheduler}: cannot connect ({exc})") from exc
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def completed(client: Any, fn: Callable[[Any, Any], Any], shared: Any, items: Sequence[Any], retries: int = 0,
              window: int | Callable[[], int] | None = None) -> Iterable[tuple[int, Any]]:
    """Run ``fn(shared, item)`` for every item as one task each on ``client`` (``shared`` sent to every
    worker once) and yield ``(index, result)`` in the order the tasks finish; a task that fails or whose
    worker dies runs again up to ``retries`` times, then its exception is raised here; the tasks not yet
    collected are cancelled when the caller stops early. With ``window`` (a number, or a function
    asked at every refill: a cluster that grows gets more), at most that many tasks are in flight, the
    next submitted as each finishes: a million draws are never a million futures in the client and the
    scheduler, and a lost scheduler loses at most a window of tasks (docs/scaling.md, "Projection")."""
    from distributed import as_completed

    shared_f = client.scatter(shared, broadcast=True, hash=False)  # its own key: never one a caller just released
    live: dict[str, tuple[int, Any]] = {}  # the tasks submitted and not yet collected, by key
    following = iter(range(len(items)))
    limit = (lambda: len(items)) if window is None else window if callable(window) else (lambda: window)

    def refill() -> list[Any]:
        new = []
        while len(live) < max(1, limit()) and (i := next(following, None)) is not None:
            fut = client.submit(fn, shared_f, items[i], pure=False, retries=retries)
            live[fut.key] = (i, fut)
            new.append(fut)
        return new

    queue = as_completed(refill())
    try:
        for fut in queue:
            i, _ = live.pop(fut.key)
            result = fut.result()
            for nxt in refill():  # keep the window full before handing the result back
                queue.add(nxt)
            yield i, result
    finally:
        client.cancel([f for _, f in live.values()])


def workers_of(client: Any) -> int:
    """How many workers the client's scheduler has now."""
    return len(client.scheduler_info().get("workers", {}))
