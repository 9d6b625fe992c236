"""Run evaluation jobs in this process or in a pool of spawned worker processes (JAX is not fork-safe)."""
from __future__ import annotations


def run_jobs(run, jobs, initializer, initargs, workers: int, progress=None, sort_key=None) -> list:
    """results of run(job) for every job; progress(result) after each. With workers > 1 the jobs go to
    a spawn pool in ``sort_key`` order (so that a worker reuses the filters it compiled)."""
    if workers <= 1:
        initializer(*initargs)
        out = []
        for job in jobs:
            out.append(run(job))
            if progress is not None:
                progress(out[-1])
        return out
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    ordered = sorted(jobs, key=sort_key) if sort_key is not None else list(jobs)
    results = []
    with ctx.Pool(workers, initializer=initializer, initargs=initargs) as pool:
        for r in pool.imap_unordered(run, ordered, chunksize=1):
            if progress is not None:
                progress(r)
            results.append(r)
    return results
