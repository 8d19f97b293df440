"""Executors: what runs a stage function over the tiles and merges the results.

Both run the same module-level functions (``workflow.stages``, ``workflow.lightstages``) and merge
the per-tile partial states in the same fixed pairwise order (:func:`workflow.tiles.reduction_tree`),
so the two agree to float rounding of the BLAS calls (bit for bit in practice).
"""

from __future__ import annotations

import threading
import uuid
from concurrent.futures import Future

import numpy as np

from workflow.tiles import TreeAccumulator, reduction_tree

#: the ThreadpoolController of this process (made on first use: one_blas_thread)
_controller = None


def one_blas_thread():
    """A context in which BLAS runs one thread in this process, as in every ``workflow run`` worker.

    Every stage function runs in one (:meth:`SerialExecutor.map_reduce`, :func:`run_batch`): a
    threaded product rounds differently (with OpenBLAS 0.3.31, a serial run with two BLAS
    threads published a held-out RMS 1.5e-7 off a LocalCluster's, whose workers have one), so
    without it a serial run in such a process, or a user's cluster whose workers have several
    threads, would not give the numbers of the serial oracle. One
    :class:`threadpoolctl.ThreadpoolController` a process: a fresh ``threadpool_limits``
    inspects the loaded libraries again (1.4 ms; this 0.04 ms).
    """
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController

        _controller = ThreadpoolController()
    return _controller.limit(limits=1, user_api="blas")


class SerialExecutor:
    """Runs the stages in this process, tile after tile: the oracle the Dask run must match.

    Partial results are merged as they arrive (:class:`workflow.tiles.TreeAccumulator`), in the
    same fixed tree as the Dask run, holding only O(log n) partials at a time.
    """

    name = "serial"
    n_workers = 1

    def prioritized(self, priority: int) -> SerialExecutor:
        """This executor: in one process the stages run in the order they are called."""
        return self

    def cancel(self) -> None:
        """Nothing to cancel: a serial stage has finished (or raised) before its caller goes on."""

    def map_reduce(self, stage: str, fn, const: tuple, items: list, merge, progress, max_batch: int = 1):
        """``merge``-reduce ``fn(*const, item)`` over ``items`` (fixed tree), reporting each item.

        ``max_batch`` (items per task on a cluster) changes nothing here.
        """
        acc = TreeAccumulator(merge)
        total = len(items)
        progress(stage, 0, total)
        with one_blas_thread():
            for i, item in enumerate(items):
                acc.push(fn(*const, item))
                progress(stage, i + 1, total)
        return acc.result()

    def describe(self) -> dict:
        return {"executor": "serial", "workers": 1}


def batch_size(n_items: int, n_workers: int, largest: int = 8) -> int:
    """Items per task: the largest power of two (at most ``largest``) that leaves about 8 tasks a worker.

    A task has a fixed cost on the cluster (scheduling, a result sent, a merge task, a transfer
    to that merge): with one 256 x 256 tile per task the default's Dask run spent about as long on
    those as on its tiles at 4 MP. Eight or more tasks a worker keep the workers' loads even.
    """
    size = 1
    while size * 2 <= largest and n_items >= size * 2 * 8 * max(1, n_workers):
        size *= 2
    return size


def batches(n_items: int, n_workers: int, largest: int = 8) -> list[tuple[int, int]]:
    """The tasks' item ranges ``[start, stop)``: blocks of :func:`batch_size` items, shorter at the end.

    Where fewer than two blocks a worker remain, the blocks halve, down to one item: the stage's
    last tasks are short, so its workers finish it nearly together. (With eight-tile tasks to the
    end, the two workers of a 16 MP run finished a stage 0.1-0.3 s apart, one of them idle.)
    Every block is a power of two long and starts at a multiple of its length, so it is a subtree
    of :func:`workflow.tiles.reduction_tree` (:func:`merge_schedule`).
    """
    size, start, out = batch_size(n_items, n_workers, largest), 0, []
    while start < n_items:
        # a block starts where the longer blocks before it ended: at a multiple of its own length
        while size > 1 and n_items - start < 2 * size * max(1, n_workers):
            size //= 2
        out.append((start, start + size))
        start += size
    return out


def merge_schedule(n_items: int, blocks: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """The merges of :func:`workflow.tiles.reduction_tree` between ``blocks``, level by level.

    ``blocks``: :func:`batches`. A block's own merges are its task's (:func:`run_batch`); each pair
    ``(a, b)`` left here merges the results that start at items ``a`` and ``b``, as the tree of the
    items does (``slot[a] = merge(slot[a], slot[b])``, each block's result in the slot of its first item).
    """
    owner = np.empty(n_items, dtype=np.int64)
    for i, (start, stop) in enumerate(blocks):
        owner[start:stop] = i
    levels = [[(a, b) for a, b in level if owner[a] != owner[b]] for level in reduction_tree(n_items)]
    return [level for level in levels if level]


def run_batch(fn, const: tuple, items: list, merge):
    """``merge``-reduce ``fn(*const, item)`` over ``items`` in the fixed tree (one task of a batch).

    A batch is an aligned block of the items (``[b * 2**k, (b + 1) * 2**k)``, :func:`batches`), and
    :func:`workflow.tiles.reduction_tree` restricted to such a block is the tree of the block on its
    own: merging the batches' results as :func:`merge_schedule` does adds the same numbers in the
    same order as merging every item's (the serial oracle's order).
    """
    acc = TreeAccumulator(merge)
    with one_blas_thread():
        for item in items:
            acc.push(fn(*const, item))
    return acc.result()


class DaskExecutor:
    """Runs the stages as ``distributed`` futures on a cluster (local or remote).

    A task is a batch of tiles (:func:`batches`; the unit of retry): a task lost with its worker
    is re-run by the scheduler, and the tile functions are idempotent (``.done`` markers), so a
    re-run costs a file read for each tile it had finished. ``retries`` re-runs a task that raised
    (e.g. a transient I/O error on shared storage). Merges run on the cluster in the same fixed
    tree as :class:`SerialExecutor` (:func:`workflow.tiles.reduction_tree`, batches merged within
    their task, :func:`run_batch`); the client only ever receives the final result.
    """

    name = "dask"

    def __init__(self, client, retries: int = 2, priority: int = 0):
        """``client``: a ``distributed.Client``, or a ``concurrent.futures.Future`` of one (a cluster
        still starting, waited for on first use: the run plans its first capture meanwhile).
        ``priority``: of every task this executor submits (:meth:`prioritized`)."""
        self._client = client
        self.retries = retries
        self.priority = int(priority)
        self._token = uuid.uuid4().hex[:8]
        self._calls = 0
        # the futures of the stages running now (by call), which :meth:`cancel` cancels
        self._running: dict[int, list] = {}
        self._lock = threading.Lock()

    def prioritized(self, priority: int) -> DaskExecutor:
        """An executor on the same cluster whose tasks have ``priority`` (higher runs first).

        ``workflow run`` gives each capture its own (earlier captures higher): the next capture's
        fit stage, started while this one is finalized, projected and published, then only fills
        the gaps this one leaves its workers (its validation, its publication).
        """
        return DaskExecutor(self._client, retries=self.retries, priority=priority)

    def cancel(self) -> None:
        """Cancel this executor's running stages: their :meth:`map_reduce` calls raise ``CancelledError``.

        Tiles already finished keep their files and ``.done`` markers (a re-run reuses them).
        """
        with self._lock:
            running = [f for futures in self._running.values() for f in futures]
        if running:
            self.client.cancel(running, force=True)

    @property
    def client(self):
        """The cluster's client (waits for a cluster that is still starting)."""
        if isinstance(self._client, Future):
            self._client = self._client.result()
        return self._client

    @property
    def n_workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def map_reduce(self, stage: str, fn, const: tuple, items: list, merge, progress, max_batch: int = 1):
        """As :meth:`SerialExecutor.map_reduce`, on the cluster, in tasks of up to ``max_batch`` items.

        Batches pay where an item takes a few tens of milliseconds (the default's tiles); where
        it takes seconds (the paper model's fit) a task's overhead is nothing and a batch only
        leaves a worker idle at the end, so the caller keeps those to one item a task.
        """
        from distributed import as_completed

        with self._lock:  # one executor may run two stages at once (a capture's held-out fit)
            self._calls += 1
            call = self._calls
        # unique keys per call: a key that already exists on the scheduler would return the old task
        prefix = f"{fn.__name__.replace('_', '-')}-{self._token}-{call}"
        total = len(items)
        progress(stage, 0, total)
        blocks = batches(total, self.n_workers, largest=max(1, int(max_batch)))
        futures = [
            self.client.submit(run_batch, fn, const, list(items[start:stop]), merge, key=f"{prefix}-{start}",
                               retries=self.retries, pure=False, priority=self.priority)
            for start, stop in blocks
        ]
        sizes = {f.key: stop - start for f, (start, stop) in zip(futures, blocks, strict=True)}
        slots = {start: f for f, (start, _) in zip(futures, blocks, strict=True)}
        for li, level in enumerate(merge_schedule(total, blocks)):
            for a, b in level:
                slots[a] = self.client.submit(merge, slots[a], slots.pop(b), key=f"{prefix}-merge-{li}-{a}",
                                              retries=self.retries, pure=False, priority=self.priority)
        final = slots.pop(0)
        del slots
        with self._lock:
            self._running[call] = [*futures, final]
        try:
            done = 0
            for fut in as_completed(futures):
                if fut.status in ("error", "cancelled"):
                    fut.result()  # raises the task's exception (or CancelledError) here
                done += sizes[fut.key]
                progress(stage, done, total)
            # the client lets go of the tile results; the scheduler keeps (or recomputes) what
            # the pending merges still need
            with self._lock:
                self._running[call] = [final]
            del futures, fut
            return final.result()
        finally:
            with self._lock:
                self._running.pop(call, None)

    def submit(self, fn, *args, **kwargs):
        """``fn(*args, **kwargs)`` as one task on the cluster (retried as a stage's are): its future."""
        return self.client.submit(fn, *args, **kwargs, retries=self.retries, pure=False,
                                  priority=self.priority)

    def describe(self) -> dict:
        import dask
        import distributed

        return {
            "executor": "dask",
            "workers": self.n_workers,
            "scheduler": self.client.scheduler.address,
            "dask": dask.__version__,
            "distributed": distributed.__version__,
        }
