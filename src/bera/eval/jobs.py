"""A graph of jobs with content-addressed caching, run by a local or a Ray executor.

A :class:`Job` is a kind (``data``, ``train``, ``defense``, ``eval``, ...), its parameters and
the jobs it depends on. Its key is the SHA-256 of the kind, the parameters, the keys of its
dependencies and :data:`CACHE_VERSION`, so changing one setting changes the key of that job and
of everything downstream of it, and nothing else. A job's folder is ``<cache>/<kind>-<key16>``;
it is finished when ``result.json`` is there (written last, atomically). A rerun skips finished
jobs; a folder without ``result.json`` (an interrupted job) is cleared and the job runs again.

Executors:

* ``local``: jobs run as soon as their dependencies are done, up to ``workers`` at a time in
  worker processes (``workers=1``: in this process, one after another, each job using every core).
* ``ray``: each job is a Ray task (``ray`` extra); ``RAY_ADDRESS`` selects a cluster, otherwise a
  local Ray instance is started. Job functions only read and write the cache folder, so the cache
  must be on storage the Ray workers share.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Callable

#: Bump when a job function's meaning changes, to invalidate every cached result.
CACHE_VERSION = 1


@dataclass(frozen=True)
class Job:
    """One node of the graph.

    Args:
        kind: the job function's name in the registry handed to :func:`run_graph`.
        params: JSON-serializable settings; they, with ``deps``, define the job.
        deps: jobs whose results this one reads (by their name in ``deps``).
        name: a label for logs and the report (not part of the key).
    """

    kind: str
    params: dict
    deps: dict = field(default_factory=dict)
    name: str = ""

    def __post_init__(self):
        if not self.kind:
            raise ValueError("a job needs a kind")
        try:
            json.dumps(self.params, sort_keys=True)
        except TypeError as err:
            raise ValueError(f"job {self.kind!r} has parameters that are not JSON: {err}") from None
        for k, d in self.deps.items():
            if not isinstance(d, Job):
                raise ValueError(f"dependency {k!r} of job {self.kind!r} is not a Job: {d!r}")

    def __hash__(self):
        return hash(self.key)

    @property
    def key(self) -> str:
        doc = {"kind": self.kind, "params": self.params, "version": CACHE_VERSION,
               "deps": {k: d.key for k, d in sorted(self.deps.items())}}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    def folder(self, cache: str) -> str:
        return os.path.join(cache, f"{self.kind}-{self.key[:16]}")


def closure(jobs) -> list[Job]:
    """Every job `jobs` need, dependencies before dependents, each once."""
    seen, order = {}, []

    def visit(j: Job, path=()):
        if j.key in seen:
            return
        if j.key in path:
            raise ValueError(f"dependency cycle at job {j.kind!r}")
        for d in j.deps.values():
            visit(d, (*path, j.key))
        seen[j.key] = j
        order.append(j)

    for j in jobs:
        visit(j)
    return order


def is_done(job: Job, cache: str) -> bool:
    return os.path.isfile(os.path.join(job.folder(cache), "result.json"))


def load_result(job: Job, cache: str) -> dict:
    with open(os.path.join(job.folder(cache), "result.json")) as f:
        return json.load(f)


def execute(fn: Callable, job: Job, cache: str) -> dict:
    """Run one job into its folder (clearing an interrupted attempt); returns its result."""
    folder = job.folder(cache)
    if os.path.isdir(folder) and not is_done(job, cache):
        shutil.rmtree(folder)
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "job.json"), "w") as f:
        json.dump({"kind": job.kind, "name": job.name, "params": job.params, "key": job.key,
                   "deps": {k: d.folder(cache) for k, d in job.deps.items()}}, f, indent=1)
    deps = {k: {"folder": d.folder(cache), **load_result(d, cache)} for k, d in job.deps.items()}
    t0 = time.perf_counter()
    result = fn(job.params, deps, folder)
    result = {**(result or {}), "seconds": time.perf_counter() - t0}
    tmp = os.path.join(folder, "result.json.tmp")
    with open(tmp, "w") as f:
        json.dump(result, f, indent=1)
    os.replace(tmp, os.path.join(folder, "result.json"))
    return result


def _execute_by_name(registry_path: str, job: Job, cache: str) -> dict:
    """Worker-side entry: look the job function up by module path (picklable across processes)."""
    import importlib

    module, attr = registry_path.split(":")
    return execute(getattr(importlib.import_module(module), attr)[job.kind], job, cache)


def run_graph(jobs, cache: str, registry: str, executor: str = "local", workers: int = 1,
              log: Callable[[str], None] = print) -> dict:
    """Run `jobs` and what they need; returns ``{key: result}`` and logs ran / cached counts.

    Args:
        registry: ``"module:NAME"`` of a dict mapping each kind to ``fn(params, deps, folder)``.
        executor: ``local`` or ``ray``.
        workers: local executor: jobs at a time (1 = in this process).
    """
    if executor not in ("local", "ray"):
        raise ValueError(f"executor must be 'local' or 'ray', got {executor!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    order = closure(jobs)
    os.makedirs(cache, exist_ok=True)
    results = {j.key: load_result(j, cache) for j in order if is_done(j, cache)}
    todo = [j for j in order if j.key not in results]
    log(f"{len(order)} jobs: {len(results)} cached, {len(todo)} to run ({executor})")
    stats = {"cached": len(results), "ran": 0}
    if executor == "ray":
        _run_ray(todo, cache, registry, results, log)
    elif workers == 1:
        for j in todo:
            log(f"  run {j.kind:10s} {j.name}")
            results[j.key] = _execute_by_name(registry, j, cache)
    else:
        _run_pool(todo, cache, registry, workers, results, log)
    stats["ran"] = len(todo)
    results["_stats"] = stats
    return results


def _ready(todo, results):
    return [j for j in todo if all(d.key in results for d in j.deps.values())]


def _run_pool(todo, cache, registry, workers, results, log):
    import multiprocessing as mp

    pending, running = list(todo), {}
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        while pending or running:
            for j in _ready(pending, results):
                pending.remove(j)
                log(f"  run {j.kind:10s} {j.name}")
                running[pool.submit(_execute_by_name, registry, j, cache)] = j
            if not running:
                raise RuntimeError("jobs left whose dependencies never finished")
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                results[running.pop(fut).key] = fut.result()


def _run_ray(todo, cache, registry, results, log):
    try:
        import ray
    except ImportError:
        raise ValueError("--executor ray needs the ray extra: pip install 'bera[ray]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=os.environ.get("RAY_ADDRESS") or None, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(_execute_by_name)
    try:
        pending, running = list(todo), {}
        while pending or running:
            for j in _ready(pending, results):
                pending.remove(j)
                log(f"  run {j.kind:10s} {j.name} (ray)")
                running[remote.remote(registry, j, cache)] = j
            if not running:
                raise RuntimeError("jobs left whose dependencies never finished")
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                results[running.pop(ref).key] = ray.get(ref)
    finally:
        if started:
            ray.shutdown()
