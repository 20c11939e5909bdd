"""A job split into shards that write one file each: plan → skip finished shards → process pool → manifest.

What the feature cache, the replay buffer and the closed-loop simulation share:
- the caller plans its shards deterministically (the same arguments give the same list) and records the plan in a
  JSON manifest (`read_manifest` / `atomic_write_json`), so a rerun can refuse a folder built with another plan;
- every shard writes its one file atomically (`rapid_planner.atomic_io`), so a file that exists is whole; a rerun
  skips the shards whose file exists (and passes `validate`, where given: `pending`) and removes the temporary files
  an interrupted write left (`remove_partial_writes`);
- `run_shards` builds the rest in this process (one worker) or in a pool of worker processes, each set up once by an
  initializer, with a progress bar; a failing shard stops the job with an error naming it.

A leaf beside `atomic_io`: it knows files and processes, nothing of what a shard holds.
"""
from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_all_start_methods, get_context
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, TypeVar

from tqdm import tqdm

from rapid_planner.atomic_io import PathLike

Task = TypeVar("Task")


def read_manifest(path: PathLike, error: Callable[[str], Exception] = ValueError) -> Optional[Dict[str, Any]]:
    """The JSON object of an existing manifest, or None where there is none; `error(message)` is raised for a file
    that is not a JSON object (the message names it)."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise error(f"{path}: not a readable JSON manifest ({e})") from None
    if not isinstance(manifest, dict):
        raise error(f"{path}: the manifest is not a JSON object")
    return manifest


def remove_partial_writes(folder: PathLike) -> None:
    """Delete the temporary files an interrupted `atomic_write` left in `folder` (`.<name>.<random>.tmp`)."""
    folder = Path(folder)
    for tmp in folder.glob(".*.tmp") if folder.is_dir() else []:
        tmp.unlink()


def pending(tasks: Sequence[Task], path_of: Callable[[Task], PathLike],
            validate: Optional[Callable[[Path], bool]] = None) -> List[Task]:
    """The tasks still to run: those whose output file does not exist or, with `validate`, fails it (resume)."""
    def done(task: Task) -> bool:
        path = Path(path_of(task))
        return path.is_file() and (validate is None or validate(path))

    return [t for t in tasks if not done(t)]


def run_shards(fn: Callable[[Task], Any], tasks: Sequence[Task], workers: int = 1,
               initializer: Optional[Callable[..., None]] = None, initargs: tuple = (),
               start_method: Optional[str] = None, progress: bool = True, desc: Optional[str] = None,
               unit: str = "shard", total: Optional[int] = None, initial: int = 0,
               advance: Callable[[Any], int] = lambda result: 1,
               on_error: Optional[Callable[[Task, Exception], Exception]] = None,
               dynamic_ncols: bool = False) -> List[Any]:
    """`fn(task)` for every task; returns the results in the order they finished.

    `workers <= 1` runs them here (no initializer: this process is already set up); otherwise in
    `min(workers, len(tasks))` processes started with `start_method` ("fork" where the platform has it when None:
    no re-import per worker), each running `initializer(*initargs)` once; `fn` must then be picklable. The bar counts
    `advance(result)` per finished task from `initial` to `total` (default: one per task). A failing task cancels the
    ones not started and raises `on_error(task, exception)` (default: the exception itself).
    """
    bar = tqdm(total=len(tasks) + initial if total is None else total, initial=initial, desc=desc, unit=unit,
               disable=not progress, dynamic_ncols=dynamic_ncols)
    results: List[Any] = []
    try:
        if workers <= 1:
            for task in tasks:
                try:
                    result = fn(task)
                except Exception as e:
                    if on_error is None:
                        raise
                    raise on_error(task, e) from e
                results.append(result)
                bar.update(advance(result))
        elif tasks:
            method = start_method or ("fork" if "fork" in get_all_start_methods() else "spawn")
            with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=get_context(method),
                                     initializer=initializer, initargs=initargs) as pool:
                futures = {pool.submit(fn, t): t for t in tasks}
                for future in as_completed(futures):
                    try:
                        result = future.result()
                    except Exception as e:
                        for other in futures:
                            other.cancel()
                        if on_error is None:
                            raise
                        raise on_error(futures[future], e) from e
                    results.append(result)
                    bar.update(advance(result))
    finally:
        bar.close()
    return results
