"""Spin an rclpy executor and stop it so that its nodes can be destroyed safely.

With the pinned rclpy (7.1.6), ``Executor.shutdown`` does not wait for callbacks that have
already begun: it sets its shutdown flag before the check that would wait, and a
``MultiThreadedExecutor`` keeps running the handlers it handed to its thread pool (ros2/rclpy#893,
changed upstream in ros2/rclpy#1309). It also destroys the executor's guard condition, which such
a handler triggers once it has taken its message. So a handler still running when the executor is
shut down, or when its node is destroyed, fails with ``InvalidHandle``, printed at exit as "The
following exception was never retrieved: cannot use Destroyable because destruction was
requested". The order that avoids it: stop spinning, wait for the handlers, shut the executor
down, destroy the nodes. :func:`stop_executor` does the middle two, :class:`SpinThread` all but
the last for an executor spun in a thread.
"""

from __future__ import annotations

import threading
import time

from rclpy.executors import Executor


def wait_for_callbacks(executor: Executor, timeout_s: float) -> bool:
    """Wait up to ``timeout_s`` for the handlers ``executor`` has begun; False at the deadline.

    Only a MultiThreadedExecutor runs handlers outside the spinning thread (rclpy Tasks in its
    ``_futures``, done once their callback returned); a SingleThreadedExecutor's have all
    returned once its spinning thread stopped.
    """
    deadline = time.monotonic() + timeout_s
    started = list(getattr(executor, "_futures", ()))
    while not all(task.done() for task in started):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def stop_executor(executor: Executor, timeout_s: float = 10.0) -> bool:
    """Once nothing spins ``executor`` any more: wait for its handlers, then shut it down.

    Call it before ``destroy_node``. Returns False if a handler was still running after
    ``timeout_s`` (the executor is shut down all the same; destroying the nodes may then fail).
    """
    finished = wait_for_callbacks(executor, timeout_s)
    executor.shutdown(timeout_sec=0)
    return finished


class SpinThread:
    """Spins ``executor`` in a daemon thread, ``spin_once`` at a time, until :meth:`stop`.

    Not ``executor.spin()``: only a shutdown ends that, and shutting down before the handlers
    finish is what this module avoids.
    """

    def __init__(self, executor: Executor, *, name: str = "spin", period_s: float = 0.05):
        self.executor = executor
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)

    def _run(self) -> None:
        context = self.executor.context
        while not self._stop.is_set() and context.ok():
            try:
                self.executor.spin_once(timeout_sec=self._period_s)
            except Exception:
                # A context shut down between the check and the wait (RCLError, "the given
                # context is not valid") ends the spin; anything else is a real error.
                if context.ok():
                    raise

    def start(self) -> SpinThread:
        self._thread.start()
        return self

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Stop spinning, wait for the handlers, shut the executor down; then the caller
        destroys the nodes. False if the thread or a handler outlived ``timeout_s`` (the
        executor is shut down all the same; destroying the nodes may then fail)."""
        deadline = time.monotonic() + timeout_s
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=timeout_s)
        if self._thread.is_alive():
            self.executor.shutdown(timeout_sec=0)  # wakes a spin_once still waiting
            return False
        return stop_executor(self.executor, max(0.0, deadline - time.monotonic()))
