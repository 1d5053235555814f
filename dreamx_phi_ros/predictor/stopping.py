"""Stop an rclpy executor so that its nodes can be destroyed safely.

With the pinned rclpy (7.1.6), ``Executor.shutdown`` does not wait for callbacks that have
already begun: it sets its shutdown flag before the check that would wait, and a
``MultiThreadedExecutor`` keeps running the handlers it handed to its thread pool (ros2/rclpy#893,
changed upstream in ros2/rclpy#1309). A node destroyed then makes the callback still taking a
message, or publishing, fail with ``InvalidHandle``; rclpy prints that failure at exit as
"The following exception was never retrieved: cannot use Destroyable because destruction was
requested". :func:`stop_executor` shuts the executor down and then waits for those callbacks.
"""

from __future__ import annotations

import threading
import time

from rclpy.executors import Executor


def stop_executor(executor: Executor, *, spinner: threading.Thread | None = None,
                  timeout_s: float = 10.0) -> bool:
    """Shut ``executor`` down and wait up to ``timeout_s`` for the callbacks it already began.

    ``spinner`` is the thread running ``executor.spin()``, if one does: it is joined first, so
    that a handler it took just before the shutdown is counted too. Call this before
    ``destroy_node``. Returns False if the spinner or a callback was still running at the
    deadline (destroying the nodes then may fail or block).
    """
    deadline = time.monotonic() + timeout_s
    executor.shutdown(timeout_sec=timeout_s)
    if spinner is not None:
        spinner.join(timeout=max(0.0, deadline - time.monotonic()))
        if spinner.is_alive():
            return False
    # A MultiThreadedExecutor's handlers handed to its pool: rclpy Tasks, done once their
    # callback returned. A SingleThreadedExecutor runs callbacks in the spinning thread, so
    # once that thread stopped there is nothing to wait for.
    started = list(getattr(executor, "_futures", ()))
    while not all(task.done() for task in started):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True
