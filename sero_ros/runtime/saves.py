"""The online learner's checkpoints, ROS-free: saved on request (in a thread of its own, so
control goes on), every ``save_every_updates`` updates (in the learner thread) and at
shutdown; each atomic (core.checkpoint), and what the last one did kept for diagnostics.
policy_node saves its loop's learner (``loop_saves``), learner_node its OnlineLearner."""
from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from sero_ros.core.checkpoint import remove_stale_temporaries
from sero_ros.core.online import LearnerFailure, LoopLearner, OnlineLearner
from sero_ros.runtime.recovery import RecoveryLoop, method_name

SHUTDOWN_JOIN_S = 10.0
"""How long the save at shutdown waits for a save still running in the background."""


def remove_unfinished_saves(path: Path, warn: Callable[[str], None]) -> None:
    """Remove the temporary files that saves cut off by a crash left beside ``path`` (before
    anyone saves there again), telling ``warn`` of each."""
    for stale in remove_stale_temporaries(path):
        warn(f"removed {stale}: a save that did not finish (the process died)")


class CheckpointSaves:
    """Saves of ``online`` (an OnlineLearner, or a RemoteLearner: its policy only) to ``path``;
    ``describe()`` gives the method and the header's extra fields at each save."""

    def __init__(self, online: LoopLearner, path: Path, save_replay: bool,
                 describe: Callable[[], tuple[str, dict]]):
        self._online, self.path, self._save_replay, self._describe = online, path, save_replay, describe
        # A RemoteLearner's saves hold its acting policy only: the transitions are learner_node's.
        self._saved_replay = online.replay if save_replay and isinstance(online, OnlineLearner) else None
        self._saved = self._progress()
        self._thread: threading.Thread | None = None
        self.last = ""
        """Where and at how many updates the last good save went, and why."""
        self.failure: str | None = None
        """Why the last save failed; None after a good one."""
        self.periodic_failures = 0
        """Periodic saves that failed (``periodic_failed``)."""

    def _progress(self) -> tuple[int, int]:
        """What a save holds that changes: the updates, and (with the replay) the buffer's write
        position, which moves with every transition stored."""
        return self._online.updates, self._saved_replay.position if self._saved_replay is not None else 0

    def unsaved(self) -> bool:
        """Updates, or transitions stored (a learner stopped before its first update has some),
        since the last save (or since the checkpoint was loaded)."""
        return self._progress() != self._saved

    def save(self, why: str) -> Path:
        """Save now, in this thread (``why``: service, periodic, shutdown, ...)."""
        online = self._online
        method, extra = self._describe()
        # Taken before: what comes during the save may not be in it, and counts as unsaved.
        progress = self._progress()
        try:
            # At shutdown the control loop and the learner have stopped: nothing adds transitions.
            path = online.save(self.path, method, {**extra, "saved_because": why}, self._save_replay,
                               quiescent=why == "shutdown")
        except Exception as error:
            self.failure = f"{why} save failed: {error}"
            raise
        self.failure = None
        self._saved = progress
        self.last = f"{path} at {progress[0]} updates ({why})"
        return path

    def in_background(self, why: str, done: Callable[[Path | None, Exception | None], None]) -> bool:
        """Save in a thread of its own; ``done(path, None)`` or ``done(None, error)`` from that
        thread. False (and nothing started) while another save runs."""
        if self._thread is not None or self._online.saving:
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

    def periodic_failed(self, detail: str, goes_on: str = "learning") -> str:
        """Count a failed periodic save (the learner's ``on_save_error``, in its thread: ``goes_on``,
        the learning, goes on, and the file keeps the last complete save); the warning to give."""
        self.periodic_failures += 1
        return f"periodic save to {self.path} failed, {goes_on} goes on: {detail}"

    def save_at_shutdown(self, enabled: bool) -> str | None:
        """Once the learner has stopped: wait for a save in the background (SHUTDOWN_JOIN_S), then
        save when ``enabled`` and something is unsaved. What to tell (``saved <path>``, or why
        not: a failed local learner's state is never written), None when nothing was to save."""
        self.join(SHUTDOWN_JOIN_S)
        if not (enabled and self.unsaved()):
            return None
        try:
            path = self.save("shutdown")
        except LearnerFailure as error:
            return f"not saved on shutdown: {str(error).removeprefix('not saved: ')}"
        return f"saved {path}"


def loop_saves(loop: RecoveryLoop, path: Path, save_replay: bool) -> CheckpointSaves:
    """The saves of a policy node's loop: its learner, with the mode and episodes it reached."""
    return CheckpointSaves(loop.online, path, save_replay, lambda: (
        method_name(loop.settings.criterion),
        {"online": True, "mode": loop.mode, "episodes": loop.counts["episodes"]}))
