"""The signals that ask a sero process (a node, a run, the demo, a sweep) to stop cleanly."""
from __future__ import annotations

import contextlib
import os
import signal
import stat
from collections.abc import Iterator


def stop_signals() -> tuple[signal.Signals, ...]:
    """SIGINT (Ctrl-C), SIGTERM (``kill``, a job scheduler, ``ros2 launch`` escalating) and
    SIGHUP (the terminal or ssh session closed), this last one unless it is ignored: under
    ``nohup`` a closed terminal is meant not to stop the process, so it is left ignored."""
    hangup = () if signal.getsignal(signal.SIGHUP) is signal.SIG_IGN else (signal.SIGHUP,)
    return (signal.SIGINT, signal.SIGTERM, *hangup)


def after_hangup(signum: int) -> None:
    """The first thing a stop-signal handler does: after SIGHUP the terminal is gone, and a
    write to it fails (EIO) in whatever print comes next, the clean stop's own messages too;
    stdout and stderr that went to a terminal go to /dev/null from here on."""
    if signum != signal.SIGHUP:
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in (1, 2):
            try:
                if stat.S_ISCHR(os.fstat(fd).st_mode):   # a terminal (files and pipes stay)
                    os.dup2(null, fd)
            except OSError:
                pass   # closed already
    finally:
        os.close(null)


def _raise_interrupt(signum: int, frame: object) -> None:
    after_hangup(signum)
    raise KeyboardInterrupt


@contextlib.contextmanager
def interrupt_on_stop_signals() -> Iterator[None]:
    """While open, SIGTERM and SIGHUP (unless ignored: ``stop_signals``) stop the process as
    Ctrl-C does, with a KeyboardInterrupt, so that the code that stops cleanly on Ctrl-C
    stops cleanly on them too; SIGINT keeps its handler. The handlers before are restored
    as it closes. (A training run and ``sero demo`` take the signals with handlers of their
    own, which only set a flag: the run finishes its step, the demo leaves rclpy's callbacks.)"""
    previous = {signum: signal.signal(signum, _raise_interrupt) for signum in stop_signals()
                if signum != signal.SIGINT}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
