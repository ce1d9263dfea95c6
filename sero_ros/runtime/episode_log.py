"""One CSV row per episode of the online loop (policy_node's ``episode_log``).

Written by the node as each episode ends, read by ``sero demo --until-recovered`` and by
anyone watching a robot recover (``tail -f``). The columns are ``EpisodeRecord``'s fields.
"""
from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import IO

from sero_ros.core.checkpoint import write_atomically

ENDS = ("terminated", "truncated", "switched", "dropped", "stopped")
"""How an episode ended: the task's termination, the time limit, a switch to retraining
(the task-mode episode is cut there and a retraining episode starts at that state), input
that went stale or the node deactivated (the next state starts a new episode), or the node
shut down mid-episode (its steps count: a run continued later goes on from them)."""


@dataclass(frozen=True)
class EpisodeRecord:
    episode: int
    """1, 2, ... in the order episodes ended (a cut task-mode episode included)."""
    start_mode: str
    end_mode: str
    end: str
    steps: int
    episode_return: float
    """The task reward r^e summed over in-distribution states (OOD states score 0)."""
    total_steps: int
    """Control steps of this node so far, this episode's included."""
    stamp_s: float
    """Stamp (robot time) of the episode's last state."""
    wall_time: float
    """Unix time when the episode ended."""
    first_in_distribution_step: int
    """Step of the episode's first in-distribution state (0: it started there); -1: none."""
    first_in_distribution_wall_time: float
    """Unix time of that state (NaN: none)."""
    switch_to_task_step: int
    """Step at which this episode went from retraining to task mode; -1: it did not."""
    switch_to_task_wall_time: float
    """Unix time of that switch (NaN: none)."""
    updates: int
    """The learner's updates so far."""
    left_distribution_step: int | None = None
    """Step at which the robot, in distribution earlier in the episode, first left it again (by
    the task's predicate; in retraining that ends the episode, in task mode it does not: a fall
    there is the decision rule's to notice); -1: it did not; None: not recorded (a log from
    before this column)."""

    @property
    def first_in_distribution_total_steps(self) -> int | None:
        """``total_steps`` at the episode's first in-distribution state (None: none)."""
        if self.first_in_distribution_step < 0:
            return None
        return self.total_steps - self.steps + self.first_in_distribution_step

    @property
    def whole_task_mode(self) -> bool:
        """Controlled in task mode from its first step to its last."""
        return self.start_mode == self.end_mode == "task" and self.switch_to_task_step < 0

    @property
    def stayed_in_after_switch(self) -> bool | None:
        """After this episode's switch back to task mode, the robot stayed in distribution to the
        episode's end (True also when the switch came at its last step); False also when it was
        never in distribution by the task's test before the switch (the own criterion goes by
        d^u alone: a fallen robot d^u calls familiar is not up); None: no switch, or not
        recorded."""
        if self.switch_to_task_step < 0:
            return None
        if not 0 <= self.first_in_distribution_step <= self.switch_to_task_step:
            return False
        if self.switch_to_task_step >= self.steps:
            return True
        if self.left_distribution_step is None:
            return None
        return self.left_distribution_step <= self.switch_to_task_step   # -1: never left


FIELDS = tuple(field.name for field in fields(EpisodeRecord))
_BEFORE_LEFT_DISTRIBUTION = FIELDS[:FIELDS.index("left_distribution_step")]
"""The header of logs written before ``left_distribution_step``: read as they are, given the
column before a run appends to them."""
_CASTS = {field.name: {"int": int, "float": float, "str": str,
                       "int | None": lambda text: int(text) if text else None}[field.type]
          for field in fields(EpisodeRecord)}


class EpisodeLog:
    """Appends records to a CSV file; an existing file must have our header."""

    def __init__(self, path: Path):
        self.path = Path(path)
        existing = self.path.exists() and self.path.stat().st_size > 0
        if existing:
            with self.path.open(newline="") as file:
                header = next(csv.reader(file), [])
            if tuple(header) == _BEFORE_LEFT_DISTRIBUTION:
                _add_the_new_columns(self.path)
            elif tuple(header) != FIELDS:
                raise ValueError(f"{self.path} exists and is not an episode log (its header is "
                                 f"{','.join(header)[:120]!r}); remove it or choose another path")
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] = self.path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=FIELDS)
        if not existing:
            self._writer.writeheader()
            self._file.flush()

    def append(self, record: EpisodeRecord) -> None:
        if record.end not in ENDS:
            raise ValueError(f"episode end {record.end!r} is not one of {', '.join(ENDS)}")
        # 4 decimals: a stamp to 0.1 ms, a return to 1e-4.
        self._writer.writerow({name: round(value, 4) if isinstance(value, float) else value
                               for name, value in asdict(record).items()})
        self._file.flush()   # a reader (or a crash) sees every finished episode

    def close(self) -> None:
        self._file.close()


def _add_the_new_columns(path: Path) -> None:
    """Rewrite a log from before ``left_distribution_step`` with today's header, its rows
    as they were (the new column empty: not recorded), so a continued run records it.
    Atomically: a crash leaves the old log whole."""
    with path.open(newline="") as file:
        rows = list(csv.DictReader(file))
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=FIELDS, restval="")
    writer.writeheader()
    writer.writerows(rows)
    write_atomically(path, text.getvalue().encode())


def read_episode_log(path: Path) -> list[EpisodeRecord]:
    """The records of ``path`` ([] when it does not exist); a cut-off last line is left out."""
    path = Path(path)
    if not path.exists():
        return []
    records = []
    with path.open(newline="") as file:
        for row in csv.DictReader(file):
            if None in row.values() or None in row:   # a line still being written
                continue
            try:
                records.append(EpisodeRecord(**{name: _CASTS[name](row[name]) for name in FIELDS if name in row}))
            except (TypeError, ValueError):   # a required column missing, or a value that is not one
                continue
    return records
