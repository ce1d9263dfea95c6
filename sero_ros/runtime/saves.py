"""The online learner's checkpoints, ROS-free: saved on request (in a thread of its own, so
control goes on), every ``save_every_updates`` updates (in the learner thread) and at
shutdown; each atomic (core.checkpoint), and what the last one did kept for diagnostics."""
from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from sero_ros.runtime.recovery import RecoveryLoop, method_name


class CheckpointSaves:
    def __init__(self, loop: RecoveryLoop, path: Path, save_replay: bool):
        self._loop, self.path, self._save_replay = loop, path, save_replay
        self._saved_updates = loop.online.agent.learner.updates
        self._thread: threading.Thread | None = None
        self.last = ""
        """Where and at how many updates the last good save went, and why."""
        self.failure: str | None = None
        """Why the last save failed; None after a good one."""

    def unsaved(self) -> bool:
        """Updates since the last save (or since the checkpoint was loaded)."""
        return self._loop.online.agent.learner.updates != self._saved_updates

    def save(self, why: str) -> Path:
        """Save now, in this thread (``why``: service, periodic, shutdown, ...)."""
        online = self._loop.online
        extra = {"online": True, "mode": self._loop.mode, "episodes": self._loop.counts["episodes"],
                 "saved_because": why}
        try:
            # At shutdown the control loop and the learner have stopped: nothing adds transitions.
            path = online.save(self.path, method_name(self._loop.settings.criterion), extra, self._save_replay,
                               quiescent=why == "shutdown")
        except Exception as error:
            self.failure = f"{why} save failed: {error}"
            raise
        self.failure = None
        self._saved_updates = online.agent.learner.updates
        self.last = f"{path} at {self._saved_updates} updates ({why})"
        return path

    def in_background(self, why: str, done: Callable[[Path | None, Exception | None], None]) -> bool:
        """Save in a thread of its own; ``done(path, None)`` or ``done(None, error)`` from that
        thread. False (and nothing started) while another save runs."""
        if self._thread is not None or self._loop.online.saving:
            return False

        def work() -> None:
            try:
                path, error = self.save(why), None
            except Exception as failure:  # noqa: BLE001 - reported through done
                path, error = None, failure
            self._thread = None
            done(path, error)

        self._thread = threading.Thread(target=work, name="sero-save", daemon=True)
        self._thread.start()
        return True

    def join(self, timeout_s: float) -> None:
        """Wait for a save in the background to end (at shutdown)."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
