"""The signals that ask a sero process (a node, a run, the demo, a sweep) to stop cleanly."""
from __future__ import annotations

import os
import signal
import stat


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
