"""Registration of a table of pairs on a Ray cluster (``pip install ./python[ray]``).

Each of ``num_workers`` Ray actors loads the method once (the network's weights when
``method="se3et"`` or ``"auto"``: the default shipped model unless ``model``/``config``/``weights``
name another) and registers the pairs it is handed; a pair gets the seed ``se3et eval``
and ``se3et.evaluate`` give it, so the records equal the sequential run's. A pair that fails
(missing fragment, too few points, ...) comes back as a record with ``error`` and
``error_type`` set; the other pairs are unaffected, and a worker that dies is reported per pair
as ``error_type="WorkerDied"``.

    import ray, se3et.ray
    ray.init()                      # or ray.init(address="auto") / "ray://head:10001"
    records = se3et.ray.register_pairs("pairs.csv", "fragments/", num_workers=8)

Fragments are read by the workers, so ``fragments`` must be a path every node can read (a
shared file system, or the same copy on each node).
"""

from __future__ import annotations

import os
import re
from typing import Any, Callable, Dict, Iterable, List, Optional, Union

import ray

import se3et

__all__ = ["PairWorker", "register_pairs"]


@ray.remote
class PairWorker:
    """A Ray actor that loads a method once and registers pairs with it."""

    def __init__(self, fragments: str, method: str, options: Dict[str, Any], num_threads: int = 0) -> None:
        if num_threads:
            se3et.set_num_threads(num_threads)
        self.fragments = fragments
        self.method = method
        self.options = dict(options)
        self.model: Optional[se3et.Model] = None
        if method in ("se3et", "auto"):
            # The network once per actor (the default shipped one unless model/config/weights
            # name another).
            self.model = se3et.Model(
                self.options.pop("config", None),
                self.options.pop("weights", None),
                model=self.options.pop("model", None),
                random_init=bool(self.options.pop("random_init", False)),
                seed=int(self.options.get("seed", 0)),
            )

    def run(self, index: int, pair: Dict[str, Any]) -> Dict[str, Any]:
        """The record of one pair, tagged with its index in the table."""
        try:
            if self.model is not None:
                record = se3et.evaluate([pair], self.fragments, self.method, model=self.model, **self.options)[0]
            else:
                record = se3et.evaluate([pair], self.fragments, self.method, **self.options)[0]
        except Exception as error:  # a pair the bindings reject (bad record, bad options)
            record = dict(pair, error=str(error), error_type=type(error).__name__)
        record["index"] = index
        record["worker_pid"] = os.getpid()
        return record


def register_pairs(
    pairs: Union[str, "os.PathLike[str]", Iterable[Dict[str, Any]]],
    fragments: Union[str, "os.PathLike[str]"],
    method: str = "fpfh",
    *,
    num_workers: int = 2,
    num_cpus_per_worker: float = 1.0,
    num_threads: int = 0,
    progress: Union[None, bool, Callable[[int, int], Any]] = None,
    **options: Any,
) -> List[Dict[str, Any]]:
    """Registers every pair of ``pairs`` (a pairs CSV or ``se3et.read_pairs`` dicts) on the
    connected Ray cluster (``ray.init`` is called with no arguments when it is not connected)
    with ``num_workers`` actors of ``num_cpus_per_worker`` CPUs, each with a
    ``num_threads``-thread pool (0: as many as the node's cores). Returns the records in table
    order, as ``se3et.evaluate`` returns them, plus ``index`` and ``worker_pid``. ``progress``
    as in ``se3et.evaluate``: pairs are counted on the driver as they finish."""
    table = se3et.read_pairs(pairs) if isinstance(pairs, (str, os.PathLike)) else list(pairs)
    if not ray.is_initialized():
        ray.init()
    root = os.path.abspath(os.fspath(fragments))
    workers = [
        PairWorker.options(num_cpus=num_cpus_per_worker).remote(root, method, options, num_threads)
        for _ in range(max(1, num_workers))
    ]
    # Round-robin submission: each actor runs its pairs one after another, all actors at once.
    futures = [workers[i % len(workers)].run.remote(i, pair) for i, pair in enumerate(table)]
    index = {future: i for i, future in enumerate(futures)}
    done: Dict[int, Dict[str, Any]] = {}
    tick = se3et._progress(progress, len(futures), "se3et.ray")
    waiting = list(futures)
    while waiting:
        ready, waiting = ray.wait(waiting, num_returns=1)
        for future in ready:
            i = index[future]
            try:
                done[i] = ray.get(future)
            except ray.exceptions.RayError as error:  # the actor died or could not start
                done[i] = dict(table[i], index=i, error=_plain(str(error)), error_type="WorkerDied")
        tick(len(done))
    for worker in workers:
        ray.kill(worker)
    return [done[i] for i in range(len(futures))]


def _plain(text: str) -> str:
    """Ray's error text without its terminal colour codes."""
    return re.sub(r"\x1b\[[0-9;]*m", "", text)

