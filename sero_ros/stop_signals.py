"""The signals that ask a sero process (a node, a run, the demo, a sweep) to stop cleanly."""
from __future__ import annotations

import signal


def stop_signals() -> tuple[signal.Signals, ...]:
    """SIGINT (Ctrl-C), SIGTERM (``kill``, a job scheduler, ``ros2 launch`` escalating) and
    SIGHUP (the terminal or ssh session closed), this last one unless it is ignored: under
    ``nohup`` a closed terminal is meant not to stop the process, so it is left ignored."""
    hangup = () if signal.getsignal(signal.SIGHUP) is signal.SIG_IGN else (signal.SIGHUP,)
    return (signal.SIGINT, signal.SIGTERM, *hangup)
