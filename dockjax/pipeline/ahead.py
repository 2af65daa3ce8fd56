"""The background compile queue: jobs (compiles of a later stage's programs) run one at a
time in threads beside the device's work, and the stages wait for theirs before they run."""

from __future__ import annotations

import concurrent.futures
import time


def queue_ahead(compiling: dict, name: str, job) -> None:
    """`job` (a compile) in a background thread once every job queued before it is done, as
    `compiling[name]`, the future of its seconds: the jobs compile one at a time beside the
    device's work, and XLA compiles outside the GIL."""
    earlier = list(compiling.values())
    pool = concurrent.futures.ThreadPoolExecutor(1)
    compiling[name] = pool.submit(_after, earlier, job)
    pool.shutdown(wait=False)


def beside(job) -> concurrent.futures.Future:
    """`job` in a thread of its own, at once (not behind the queue): the future of its seconds.
    Put in `compiling`, the jobs queued after it wait for it as for any other."""
    pool = concurrent.futures.ThreadPoolExecutor(1)
    future = pool.submit(_timed, job)
    pool.shutdown(wait=False)
    return future


def _after(earlier: list[concurrent.futures.Future], job) -> float:
    concurrent.futures.wait(earlier)
    return _timed(job)


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def wait_for_compile(compiled, log, stage: str = "finetune", what: str = "chunk program",
                     during: str = "offline") -> None:
    # Waited for, not raced: the same program compiled twice at once would cost both. A job
    # still running here (the stage before had little or nothing to train) is said so.
    ready = compiled.done()
    if not ready:
        log(f"[{stage}] compiling the {what} (started in the {during} stage) ...")
    try:
        seconds = compiled.result()
        log(f"[{stage}] {what} compiled in {seconds:.1f} s during the {during} stage" if ready
            else f"[{stage}] {what} compiled in {seconds:.1f} s, started in the {during} "
                 "stage and finished here")
    except Exception as e:  # the stage compiles its own, and raises then if it must
        log(f"[{stage}] compiling ahead failed ({type(e).__name__}: {e}); the stage compiles "
            "its own")


def after_compile(fn, compiled: concurrent.futures.Future | None):
    """`fn` that waits for its program's compile ahead before it runs (the same program
    compiled twice at once would cost both); one that failed leaves `fn` to compile its own."""
    def call(*args):
        if compiled is not None:
            concurrent.futures.wait([compiled])
        return fn(*args)

    return call


def run_all(jobs) -> None:
    for job in jobs:
        job()
