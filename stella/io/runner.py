"""One runner for long per-item jobs (render, masks, locate, detect).

:func:`run_items` maps a task over items, in chunks, and returns the results in item order:

* **Executors.** ``"process"`` (default): a local process pool of ``workers`` processes
  (``spawn`` start method: torch and fork do not mix), or in this process when ``workers`` is 1.
  ``"ray"``: one Ray actor per worker, on the cluster at ``ray_address`` (or ``RAY_ADDRESS``),
  on the Ray already initialised in this process, or on a local Ray started here. The same
  items give identical results under either executor: a task must depend only on its item and
  on what ``init`` set up, never on which worker runs it.
* **Worker state.** ``init(*init_args)`` runs once in every worker before its first chunk (and
  once in this process when running in-process); it typically loads a catalogue or a model into
  a module-level dict that ``task`` reads.
* **Resumable.** With ``chunk_dir``, each finished chunk is kept as ``chunk-NNNNNN.pkl``;
  ``run.json`` there records ``key`` (the inputs and settings: file hashes, resolved config) and
  the chunking. A later call with the same key, items count and chunk size reuses the finished
  chunks; a different key discards them. :func:`remove_chunks` clears the folder once the
  caller has written its output.
* **Workers die with their parent.** Each pool worker asks the kernel for SIGKILL when its
  parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``) and also watches its parent id from a thread,
  so a ``kill -9`` of the command leaves no worker running. (Ray's own processes share the fate
  of the driver that started them.)

Tasks and ``init`` must be module-level functions (they are pickled by reference), items and
results picklable. A task should turn an expected per-item failure into a value (a status),
not raise; an exception in a task stops the run and is re-raised here.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from stella.errors import InputError

EXECUTORS = ("process", "ray")
_RUN_FILE = "run.json"


# ----------------------------------------------------------------------------- worker side
def _die_with_parent(parent_pid: int) -> None:
    """Make this worker die when ``parent_pid`` does (prctl on Linux, plus a watch thread)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watch thread below still works
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        import time

        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(1.0)

    threading.Thread(target=watch, name="stella-parent-watch", daemon=True).start()


def _worker_boot(parent_pid: int, packed_init: bytes) -> None:
    """Pool initializer: fate-share with the parent, then the caller's ``init``.

    ``init`` and its arguments arrive pickled inside ``packed_init`` and are unpickled only after
    the fate-sharing is set up: unpickling them imports their modules (numpy, scipy, torch...),
    which takes seconds on a busy machine, and a parent killed during those seconds must not
    leave the worker running.
    """
    _die_with_parent(parent_pid)
    init, init_args = pickle.loads(packed_init)  # our own bytes, from the parent process
    if init is not None:
        init(*init_args)


def _run_chunk(task: Callable[[Any], Any], chunk: Sequence[Any]) -> list[Any]:
    return [task(item) for item in chunk]


# ----------------------------------------------------------------------------- chunk files
def _chunk_path(chunk_dir: Path, index: int) -> Path:
    return chunk_dir / f"chunk-{index:06d}.pkl"


def _canonical(key: Any) -> Any:
    """``key`` as JSON would give it back (tuples become lists, numpy scalars plain numbers)."""
    from stella.io import _json_default

    return json.loads(json.dumps(key, default=_json_default, sort_keys=True))


def _open_chunks(chunk_dir: Path, key: Any, n_items: int, chunk_size: int) -> dict[int, list[Any]]:
    """Finished chunks of a previous run with the same key and chunking; stale ones are removed."""
    from stella.io import atomic_write_json

    chunk_dir.mkdir(parents=True, exist_ok=True)
    record = {"key": _canonical(key), "n_items": n_items, "chunk_size": chunk_size}
    run_file = chunk_dir / _RUN_FILE
    previous = None
    if run_file.is_file():
        try:
            previous = json.loads(run_file.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            previous = None
    if previous != record:
        for stale in chunk_dir.glob("chunk-*.pkl"):
            stale.unlink()
        atomic_write_json(run_file, record)
        return {}
    done: dict[int, list[Any]] = {}
    n_chunks = -(-n_items // chunk_size)
    for path in sorted(chunk_dir.glob("chunk-*.pkl")):
        try:
            index = int(path.stem.split("-")[1])
            with open(path, "rb") as handle:
                results = pickle.load(handle)  # our own files, written by _save_chunk
        except (ValueError, OSError, pickle.UnpicklingError, EOFError):
            path.unlink()
            continue
        expected = min(chunk_size, n_items - index * chunk_size) if index < n_chunks else -1
        if isinstance(results, list) and len(results) == expected:
            done[index] = results
        else:
            path.unlink()
    return done


def _save_chunk(chunk_dir: Path, index: int, results: list[Any]) -> None:
    from stella.io import atomic_write_bytes

    atomic_write_bytes(_chunk_path(chunk_dir, index), pickle.dumps(results, protocol=pickle.HIGHEST_PROTOCOL))


def remove_chunks(chunk_dir: str | os.PathLike | None) -> None:
    """Delete the chunk files and ``run.json`` of a finished run (and the folder when empty)."""
    if chunk_dir is None:
        return
    chunk_dir = Path(chunk_dir)
    if not chunk_dir.is_dir():
        return
    for path in [*chunk_dir.glob("chunk-*.pkl"), chunk_dir / _RUN_FILE]:
        if path.exists():
            path.unlink()
    try:
        chunk_dir.rmdir()
    except OSError:  # something else lives there: leave it
        pass


# ----------------------------------------------------------------------------- executors
def _run_in_process(task, chunks, on_done) -> None:
    for index, chunk in chunks:
        on_done(index, _run_chunk(task, chunk))


def _run_process_pool(task, chunks, init, init_args, workers, on_done) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    context = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_worker_boot,
                             initargs=(os.getpid(), pickle.dumps((init, tuple(init_args))))) as pool:
        pending = {pool.submit(_run_chunk, task, chunk): index for index, chunk in chunks}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    index = pending.pop(future)
                    on_done(index, future.result())
        except BaseException:
            for future in pending:
                future.cancel()
            raise


def resolve_ray_address(ray_address: str | None) -> str | None:
    """The cluster to join: ``ray_address``, else ``RAY_ADDRESS``, else None (a local Ray)."""
    return ray_address or os.environ.get("RAY_ADDRESS") or None


def _run_ray(task, chunks, init, init_args, workers, ray_address, on_done) -> None:
    try:
        import ray
    except ImportError:
        raise InputError("--executor ray: Ray is not installed (pip install 'stella-cbn[cluster]')") from None
    started_here = False
    if not ray.is_initialized():
        address = resolve_ray_address(ray_address)
        try:
            if address is None:
                ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        except ConnectionError as exc:
            raise InputError(f"--ray-address {address}: cannot join the Ray cluster ({exc})") from None
        started_here = True

    @ray.remote(num_cpus=1)
    class _Worker:
        def __init__(self, init_function, arguments):
            if init_function is not None:
                init_function(*arguments)

        def run(self, chunk):
            return _run_chunk(task, chunk)

    try:
        actors = [_Worker.remote(init, tuple(init_args)) for _ in range(max(1, workers))]
        queue = list(chunks)
        pending: dict[Any, tuple[int, Any]] = {}

        def submit(actor) -> None:
            index, chunk = queue.pop(0)
            pending[actor.run.remote(chunk)] = (index, actor)

        for actor in actors:
            if queue:
                submit(actor)
        while pending:
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                index, actor = pending.pop(ref)
                on_done(index, ray.get(ref))
                if queue:
                    submit(actor)
        for actor in actors:
            ray.kill(actor)
    finally:
        if started_here:
            ray.shutdown()


# ----------------------------------------------------------------------------- the runner
def run_items(items: Sequence[Any], task: Callable[[Any], Any], *, init: Callable[..., Any] | None = None,
              init_args: tuple = (), workers: int = 1, executor: str = "process", ray_address: str | None = None,
              chunk_size: int = 16, chunk_dir: str | os.PathLike | None = None, key: Any = None,
              progress: str | None = "items", unit: str = "item",
              on_chunk: Callable[[int, list[Any]], None] | None = None) -> list[Any]:
    """Apply ``task`` to every item, in chunks, on a process pool or Ray; results in item order.

    Parameters
    ----------
    items : the work, one picklable item per unit (an image, a pose).
    task : module-level function ``item -> result``; it must depend only on the item and on the
        worker state made by ``init`` (so that every executor gives the same results).
    init, init_args : module-level function run once per worker (and once here when running in
        this process) as ``init(*init_args)``.
    workers : processes (or Ray actors), >= 1. ``workers=1`` with the process executor runs in
        this process.
    executor : ``"process"`` (local process pool) or ``"ray"``.
    ray_address : Ray cluster to join (default ``RAY_ADDRESS``, else a Ray already initialised
        in this process, else a local one with ``workers`` CPUs).
    chunk_size : items per chunk (the unit of resumption and of scheduling).
    chunk_dir : folder for the finished chunks (None: not resumable).
    key : JSON-able description of the inputs and settings (e.g. file hashes, resolved config);
        chunks of a run with another key are discarded.
    progress : label of the tqdm progress bar, or None for none.
    unit : the progress bar's unit.
    on_chunk : called as ``on_chunk(chunk_index, results)`` in this process as each chunk finishes
        (in completion order), e.g. to report per-item failures.

    Returns
    -------
    list : ``[task(item) for item in items]``, in item order.
    """
    from tqdm import tqdm

    if executor not in EXECUTORS:
        raise InputError(f"--executor: value {executor!r}: expected one of {', '.join(EXECUTORS)}")
    workers = int(workers)
    if workers < 1:
        raise InputError(f"--workers: value {workers}: must be >= 1")
    chunk_size = max(1, int(chunk_size))
    items = list(items)
    all_chunks = [(k, items[start:start + chunk_size]) for k, start in enumerate(range(0, len(items), chunk_size))]
    chunk_path = Path(chunk_dir) if chunk_dir is not None else None
    done = _open_chunks(chunk_path, key, len(items), chunk_size) if chunk_path is not None else {}
    todo = [(k, chunk) for k, chunk in all_chunks if k not in done]
    in_process = executor == "process" and workers == 1
    if todo and in_process and init is not None:
        init(*init_args)  # before the progress bar, so that a bad input file is the only line printed
    bar = tqdm(total=len(items), initial=sum(len(r) for r in done.values()), desc=progress or "", unit=unit,
               disable=progress is None)

    def on_done(index: int, results: list[Any]) -> None:
        if chunk_path is not None:
            _save_chunk(chunk_path, index, results)
        done[index] = results
        if on_chunk is not None:
            on_chunk(index, results)
        bar.update(len(results))

    try:
        if not todo:
            pass
        elif executor == "ray":
            _run_ray(task, todo, init, init_args, workers, ray_address, on_done)
        elif in_process:
            _run_in_process(task, todo, on_done)
        else:
            _run_process_pool(task, todo, init, init_args, min(workers, len(todo)), on_done)
    finally:
        bar.close()
    return [result for k, _ in all_chunks for result in done[k]]

