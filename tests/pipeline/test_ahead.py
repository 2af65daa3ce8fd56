"""The queue of programs compiled ahead of the stages that run them."""

import threading

from dockjax.pipeline.ahead import beside, queue_ahead


def test_a_job_beside_the_queue_starts_at_once_and_the_queue_after_it_waits():
    release, events = threading.Event(), []
    compiling = {}
    queue_ahead(compiling, "slow", lambda: (release.wait(5), events.append("slow")))
    compiling["beside"] = beside(lambda: events.append("beside"))
    compiling["beside"].result(timeout=5)  # done while the queue's first job still runs
    queue_ahead(compiling, "later", lambda: events.append("later"))
    assert events == ["beside"] and not compiling["later"].done()
    release.set()
    compiling["later"].result(timeout=5)
    assert events == ["beside", "slow", "later"]
