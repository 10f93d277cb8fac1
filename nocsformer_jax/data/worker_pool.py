"""Process pools for the dataset build: spawned workers that skip the parent's `__main__`.

A spawned child re-imports its parent's main module before its first task (so that
objects defined there unpickle). Under `tfds build` that module is TFDS's CLI, which
imports TensorFlow and Apache Beam: seconds of CPU in every worker before its first
frame. The build's tasks are functions of importable modules and need
nothing of `__main__`, so the workers here start without it.

"spawn", not "fork": the parent (the CLI, a test, the main job) may hold TensorFlow or JAX
threads, which a forked child would inherit in an undefined state.
"""

import collections
import concurrent.futures
import itertools
import multiprocessing.context
import os
import sys
import types
from typing import Callable, Iterable, Iterator, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")

# What the children see as the parent's main module: no spec and no file, so spawn's
# preparation imports nothing for it (multiprocessing.spawn.get_preparation_data).
_BARE_MAIN = types.ModuleType("__main__")


class _SpawnProcessWithoutMain(multiprocessing.context.SpawnProcess):
  """A spawned process whose preparation data name no main module to re-import."""

  def start(self):
    # The swap lasts while the preparation data and the process object are pickled to the
    # child (this call), not while the child runs; the pool calls it from the thread that
    # submits, where nothing else reads `__main__` meanwhile.
    main = sys.modules["__main__"]
    sys.modules["__main__"] = _BARE_MAIN
    try:
      super().start()
    finally:
      sys.modules["__main__"] = main


class _SpawnContextWithoutMain(multiprocessing.context.SpawnContext):
  Process = _SpawnProcessWithoutMain


def _extend_sys_path(paths: tuple[str, ...]) -> None:
  """Pool initializer: makes the parent's task modules importable in the child."""
  for path in paths:
    if path not in sys.path:
      sys.path.insert(0, path)


def default_num_workers() -> int:
  """One worker per core, at most 8 (the build's tasks are CPU-bound)."""
  return min(os.cpu_count() or 1, 8)


def process_pool(num_workers: int,
                 sys_path: Sequence[str] = ()) -> concurrent.futures.ProcessPoolExecutor:
  """A pool of `num_workers` spawned processes that skip the parent's `__main__`.

  Args:
    num_workers: processes.
    sys_path: folders put on the children's `sys.path` first: where a task's module lives
      when the parent imported it from a folder of its own (TFDS loads a builder file that
      way, and the children inherit only the parent's `sys.path` of the moment).
  """
  return concurrent.futures.ProcessPoolExecutor(
      num_workers, mp_context=_SpawnContextWithoutMain(), initializer=_extend_sys_path,
      initargs=(tuple(str(p) for p in sys_path),))


def _apply_to_chunk(fn: Callable[[T], R], chunk: list[T]) -> list[R]:
  return [fn(item) for item in chunk]


def ordered_map(pool: concurrent.futures.Executor, fn: Callable[[T], R], items: Iterable[T], *,
                chunk_size: int, chunks_in_flight: int) -> Iterator[R]:
  """`map(fn, items)` on `pool`, in order, with at most `chunks_in_flight` chunks queued.

  Unlike `Executor.map`, which submits every item at once, the window bounds what waits
  in memory when the consumer is slower than the workers (a build of 380k frames).
  `fn` must be picklable (a module-level function); an exception it raises is re-raised
  here when its item's turn comes.
  """
  chunks = iter(lambda it=iter(items): list(itertools.islice(it, chunk_size)), [])
  pending = collections.deque()
  for chunk in itertools.islice(chunks, chunks_in_flight):
    pending.append(pool.submit(_apply_to_chunk, fn, chunk))
  while pending:
    results = pending.popleft().result()
    for chunk in itertools.islice(chunks, 1):
      pending.append(pool.submit(_apply_to_chunk, fn, chunk))
    yield from results
