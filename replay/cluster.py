"""Dask distributed for the fleet commands: one client, local or remote, and an unordered map over it.

Dask is an optional extra (``auscultate[fleet]``); nothing here imports it before it is asked for.
A local cluster (``--workers N``) runs N worker processes with one thread each, on loopback only:
scheduler, workers and every dashboard bind to 127.0.0.1 (dashboards on a free port), see
``../shared/PITFALLS.md``. A remote one (``--scheduler tcp://HOST:8786``) is used as it is; its workers
must reach the paths given to them (a shared file system) and run the same auscultate.

A task whose worker dies (killed, out of memory) is rescheduled by the Dask scheduler on another
worker; after ``allowed_failures`` such deaths the scheduler gives up on it (``KilledWorker``) and the
caller gets that error for that item alone: every item gets an outcome.
"""

from __future__ import annotations

import contextlib
import logging
import re
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

EXTRA = "fleet"
INSTALL_HINT = f"pip install 'auscultate[{EXTRA}]'"
SCHEDULER_RE = re.compile(r"^(tcp|tls)://[A-Za-z0-9.\-\[\]:]+:\d{1,5}$")
#: how often the scheduler reschedules a task whose worker died before reporting it lost
ALLOWED_FAILURES = 3


class ClusterError(ValueError):
    """A user mistake about the cluster: the extra is missing, a bad --scheduler, none reachable."""


def check_options(workers: int | None, scheduler: str | None) -> None:
    """Refuse a bad ``--workers`` / ``--scheduler`` before anything runs (and a missing extra)."""
    if workers is not None and scheduler is not None:
        raise ClusterError("--workers starts a local cluster and --scheduler uses an existing one: give one of them")
    if workers is not None and not 1 <= workers <= 256:
        raise ClusterError(f"--workers {workers}: out of range; allowed 1..256")
    if scheduler is not None and not SCHEDULER_RE.match(scheduler):
        raise ClusterError(f"--scheduler {scheduler!r}: give the scheduler's address as tcp://HOST:PORT, e.g. tcp://127.0.0.1:8786")
    if workers is not None or scheduler is not None:
        require_dask()


def require_dask() -> None:
    try:
        import dask.distributed  # noqa: F401
    except ImportError as e:
        raise ClusterError(f"--workers/--scheduler need Dask distributed, which is not installed ({e.name}): {INSTALL_HINT}") from None


@contextlib.contextmanager
def client_for(workers: int | None, scheduler: str | None, timeout_s: float = 10.0,
               workers_timeout_s: float = 30.0) -> Iterator[Any]:
    """A ``dask.distributed.Client`` on a fresh local cluster (``workers``) or on ``scheduler``; ``None``
    when neither is given (the caller runs in process)."""
    if workers is None and scheduler is None:
        yield None
        return
    check_options(workers, scheduler)
    import dask
    from dask.distributed import Client, LocalCluster

    with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}):
        if scheduler is not None:
            try:
                client = Client(scheduler, timeout=timeout_s)
            except (OSError, TimeoutError) as e:
                raise ClusterError(f"--scheduler {scheduler}: cannot reach a Dask scheduler there ({e}); "
                                   "start one (`dask scheduler`) or check the address") from None
            try:
                try:
                    client.wait_for_workers(1, timeout=workers_timeout_s)
                except TimeoutError:
                    raise ClusterError(f"--scheduler {scheduler}: the scheduler has no worker after {workers_timeout_s:g} s; "
                                       "start some (`dask worker " + scheduler + "`)") from None
                yield client
            finally:
                client.close()
            return
        assert workers is not None
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address="127.0.0.1:0", worker_dashboard_address="127.0.0.1:0",
            silence_logs=logging.ERROR,
        )
        try:
            with Client(cluster) as client:
                yield client
        finally:
            cluster.close()


def map_unordered(
    fn: Callable[..., Any], items: Sequence[Any], client: Any, *args: Any, key_prefix: str = "auscultate"
) -> Iterator[tuple[int, Any, BaseException | None]]:
    """``fn(item, *args)`` for every item, one task each; yields ``(index, result, error)`` as tasks
    finish (in process, in order, when ``client`` is None). An error of one item (its exception, or the
    scheduler's ``KilledWorker`` after repeated worker deaths) is yielded for that item; the rest go on."""
    if client is None:
        for i, it in enumerate(items):
            try:
                yield i, fn(it, *args), None
            except Exception as e:  # noqa: BLE001 - reported for this item, the others go on
                yield i, None, e
        return
    from dask.distributed import as_completed

    run = uuid.uuid4().hex[:8]  # keys unique on a scheduler shared with other runs
    futures = client.map(fn, list(items), *[[a] * len(items) for a in args], pure=False,
                         key=[f"{key_prefix}-{run}-{i}" for i in range(len(items))])
    index = {f.key: i for i, f in enumerate(futures)}
    for fut in as_completed(futures):
        i = index[fut.key]
        try:
            res = fut.result()
        except Exception as e:  # noqa: BLE001 - the task failed or its worker was lost too often
            yield i, None, e
        else:
            yield i, res, None
        fut.release()


def map_ordered(fn: Callable[..., Any], items: Sequence[Any], client: Any, *args: Any,
                on_done: Callable[[], None] | None = None, key_prefix: str = "auscultate") -> list[Any]:
    """``[fn(item, *args) for item in items]`` in item order, on ``client`` when given; the first error
    is raised after every task has finished (for benchmarks, whose results depend on the seeds alone)."""
    out: list[Any] = [None] * len(items)
    first: BaseException | None = None
    for i, res, e in map_unordered(fn, items, client, *args, key_prefix=key_prefix):
        out[i] = res
        if e is not None and first is None:
            first = e
        if on_done is not None:
            on_done()
    if first is not None:
        raise first
    return out
