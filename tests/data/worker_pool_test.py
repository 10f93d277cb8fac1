"""Tests of nocsformer_jax.data.worker_pool: order, the window, errors, `__main__`, sys.path."""

import concurrent.futures
import multiprocessing
import sys
import types

import pytest

from nocsformer_jax.data import worker_pool


def _square_or_fail(x: int) -> int:
  if x == 7:
    raise ValueError("item 7")
  return x * x


def _parent_main_file(_=None) -> str | None:
  """The file of the parent's main module as this (child) process imported it, if it did
  (spawn imports it as `__mp_main__`; else that name is the child's own bootstrap)."""
  return getattr(sys.modules.get("__mp_main__"), "__file__", None)


@pytest.mark.parametrize("chunk_size,in_flight", [(1, 1), (3, 2), (16, 8), (50, 1)])
def test_ordered_map_is_map_in_order(chunk_size, in_flight):
  items = [5, -1, 3, 0, -8, 2, 2, -9, 4, 1, 7]
  with concurrent.futures.ThreadPoolExecutor(3) as pool:
    got = list(worker_pool.ordered_map(pool, abs, items, chunk_size=chunk_size,
                                       chunks_in_flight=in_flight))
  assert got == [abs(x) for x in items]


def test_ordered_map_submits_only_the_window_before_the_first_result():
  submitted = []

  class Recording(concurrent.futures.ThreadPoolExecutor):
    def submit(self, fn, /, *args, **kwargs):
      submitted.append(args[1])  # The chunk.
      return super().submit(fn, *args, **kwargs)

  with Recording(1) as pool:
    results = worker_pool.ordered_map(pool, abs, range(100), chunk_size=4, chunks_in_flight=3)
    assert next(results) == 0
    # 3 chunks queued, the first collected, one more submitted in its place.
    assert submitted == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11], [12, 13, 14, 15]]
    assert list(results) == list(range(1, 100))


def test_ordered_map_raises_a_task_error_at_its_item():
  with worker_pool.process_pool(2) as pool:
    results = worker_pool.ordered_map(pool, _square_or_fail, range(10), chunk_size=2,
                                      chunks_in_flight=2)
    assert [next(results) for _ in range(6)] == [0, 1, 4, 9, 16, 25]
    with pytest.raises(ValueError, match="item 7"):
      next(results)


def test_workers_do_not_reimport_the_parents_main_module(tmp_path, monkeypatch):
  # A parent whose main module is a script that leaves a mark when it is imported.
  marker = tmp_path / "imported"
  script = tmp_path / "parent_main.py"
  script.write_text(f"open({str(marker)!r}, 'a').write('x')\n")
  main = types.ModuleType("__main__")
  main.__file__ = str(script)
  monkeypatch.setitem(sys.modules, "__main__", main)
  # The control: a plain spawn pool runs the script in its worker.
  with concurrent.futures.ProcessPoolExecutor(
      1, mp_context=multiprocessing.get_context("spawn")) as pool:
    assert pool.submit(_parent_main_file).result(timeout=120) == str(script)
  assert marker.read_text() == "x"
  marker.unlink()
  with worker_pool.process_pool(2) as pool:
    assert list(pool.map(_parent_main_file, range(4), timeout=120)) == [None] * 4
  assert not marker.exists()
  assert sys.modules["__main__"] is main  # Put back after the workers started.


def test_sys_path_makes_a_module_the_parent_imported_from_its_folder_importable(tmp_path):
  # As TFDS's CLI imports a builder: its folder on sys.path only while importing it.
  (tmp_path / "folder_module_for_pool_test.py").write_text(
      "def where():\n  return __file__\n")
  sys.path.insert(0, str(tmp_path))
  try:
    import folder_module_for_pool_test  # pylint: disable=g-import-not-at-top,import-error
  finally:
    sys.path.remove(str(tmp_path))
  try:
    with worker_pool.process_pool(1, sys_path=[str(tmp_path)]) as pool:
      where = pool.submit(folder_module_for_pool_test.where).result(timeout=120)
    assert where == folder_module_for_pool_test.__file__
  finally:
    del sys.modules["folder_module_for_pool_test"]
