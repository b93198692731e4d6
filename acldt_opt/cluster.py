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


def completed(client: Any, fn: Callable[[Any, Any], Any], shared: Any,
              items: Sequence[Any], retries: int = 0) -> Iterable[tuple[int, Any]]:
    """Run ``fn(shared, item)`` for every item as one task each on ``client`` (``shared`` sent to every
    worker once) and yield ``(index, result)`` in the order the tasks finish; a task that fails or whose
    worker dies runs again up to ``retries`` times, then its exception is raised here; the tasks not yet
    collected are cancelled when the caller stops early."""
    from distributed import as_completed

    shared_f = client.scatter(shared, broadcast=True)
    futures = [client.submit(fn, shared_f, item, pure=False, retries=retries) for item in items]
    index = {f.key: i for i, f in enumerate(futures)}
    try:
        for fut in as_completed(futures):
            yield index[fut.key], fut.result()
    finally:
        client.cancel(futures)


def workers_of(client: Any) -> int:
    """How many workers the client's scheduler has now."""
    return len(client.scheduler_info().get("workers", {}))
