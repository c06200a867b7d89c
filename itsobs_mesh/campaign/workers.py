"""The campaign's worker processes on one machine: a process pool that ends with the campaign.

A ``ProcessPoolExecutor`` worker waits on its call queue for as long as it lives, and nothing tells it
that its parent is gone: a campaign killed by SIGTERM (the default action ends the process without any
clean-up) left its ``--jobs`` workers running idle (seen: two of them, for an hour).  Here

* the parent turns SIGTERM into an exception while the pool runs, so the ``with`` block unwinds, the pending
  runs are cancelled and every worker is terminated (what is finished is already in the results file);
* each worker watches its parent and exits once the parent is gone (a SIGKILLed campaign cannot clean up).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator

PARENT_POLL_S = 0.5  # how often a worker looks whether its campaign still runs


class CampaignTerminated(Exception):
    """The campaign process got SIGTERM while its workers ran."""


def _watch_parent(parent: int) -> None:
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)  # the campaign is gone: nothing is waiting for this worker's result

    threading.Thread(target=watch, name="campaign-parent-watch", daemon=True).start()


@contextlib.contextmanager
def worker_pool(jobs: int) -> Iterator:
    """A ``ProcessPoolExecutor`` of ``jobs`` spawned workers that ends with the campaign (module docstring)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    def on_term(signum, _frame):
        raise CampaignTerminated(f"signal {signum}")

    main = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGTERM, on_term) if main else None
    pool = ProcessPoolExecutor(
        max_workers=jobs, mp_context=mp.get_context("spawn"), initializer=_watch_parent, initargs=(os.getpid(),)
    )
    try:
        yield pool
    except BaseException:
        # (private attributes of CPython's pool, 3.11: the runs queued for a worker that is about to go must not
        # keep the interpreter's exit waiting for them to be sent, and the workers still running a group go)
        call_queue = getattr(pool, "_call_queue", None)
        if call_queue is not None:
            call_queue.cancel_join_thread()
        workers = list((getattr(pool, "_processes", None) or {}).values())  # (shutdown forgets them)
        pool.shutdown(wait=False, cancel_futures=True)
        for p in workers:
            p.terminate()
        raise
    else:
        pool.shutdown(wait=True)
    finally:
        if main:
            signal.signal(signal.SIGTERM, before)
