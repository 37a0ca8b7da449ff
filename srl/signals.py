"""Stopping a run cleanly: Ctrl-C or a cluster's signal makes the trainer save a checkpoint at its next step.

Slurm sends SIGTERM before it kills a preempted or timed-out job (or `--signal=USR1@120` ahead of time); submitit
requeues on SIGUSR2. Whoever handled the signal before still gets it, after the checkpoint is written.
"""
from __future__ import annotations

import signal
import sys
import threading
from types import FrameType

STOP_SIGNALS = ("SIGINT", "SIGTERM", "SIGUSR1", "SIGUSR2")


class Stopped(Exception):
    """Training stopped on a signal, after saving a checkpoint at the current step."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


class StopSignals:
    """Between catch() and release(), a stop signal only sets `received`; the training loop polls it each step."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._previous: dict[int, object] = {}

    def catch(self) -> None:
        if threading.current_thread() is threading.main_thread():  # Python handles signals there only
            for name in STOP_SIGNALS:
                if hasattr(signal, name):
                    number = getattr(signal, name)
                    self._previous[number] = signal.signal(number, self._catch)

    def release(self) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous.clear()

    def _catch(self, signum: int, frame: FrameType | None) -> None:
        if signum == signal.SIGINT and self.received is not None:
            raise KeyboardInterrupt  # a second Ctrl-C stops at once, without the checkpoint
        self.received = signum
        print(f"\n{signal.Signals(signum).name}: saving a checkpoint at the current step, then stopping"
              + (" (Ctrl-C again to stop without it)." if signum == signal.SIGINT else "."), file=sys.stderr)

    def stop(self) -> None:
        """Once the checkpoint is saved: pass the signal on to its earlier handler (submitit's requeue), then stop."""
        previous = self._previous.get(self.received)
        if callable(previous) and previous is not signal.default_int_handler:
            previous(self.received, None)
        raise Stopped(self.received)
