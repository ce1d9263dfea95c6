"""The decision rule on d^u: when a robot counts as out of distribution.

d^u of one state is a Monte Carlo estimate, and a policy running normally meets the odd
state it rarely saw: a single value above a threshold says little. The rule smooths d^u
over a few states, asks for the smoothed value to stay above the threshold for a few
states in a row before the flag rises, and lets it fall only below threshold - hysteresis.
One definition: ood_monitor_node's /sero/is_ood, policy_node's automatic switch to
retraining and ``sero calibrate`` (which chooses the settings per robot) all use it.
"""
from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class DetectionSettings:
    """Settings of the rule; ``sero calibrate`` proposes them per robot (params/<robot>.yaml)."""

    threshold: float = 0.4
    """The flag rises when the smoothed d^u is above this for ``confirm_states`` states in a row."""
    confirm_states: int = 3
    smoothing_states: int = 1
    """d^u is averaged over the last this many states (1: not smoothed)."""
    hysteresis: float = 0.05
    """The flag falls when the smoothed d^u is below threshold - hysteresis."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        if not 0.0 <= self.hysteresis <= self.threshold:
            raise ValueError(f"hysteresis must be in [0, threshold {self.threshold}], got {self.hysteresis}")
        for name in ("confirm_states", "smoothing_states"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    def as_dict(self) -> dict:
        return asdict(self)


class OodDetector:
    """The rule applied to one stream of d^u values, one state at a time."""

    def __init__(self, settings: DetectionSettings = DetectionSettings()):
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        """Forget the states seen so far: the flag is down and must be confirmed anew."""
        self._recent: deque[float] = deque(maxlen=self.settings.smoothing_states)
        self._above = 0
        self.smoothed = float("nan")
        self.is_ood = False

    def configure(self, settings: DetectionSettings) -> None:
        """New settings (e.g. a run-time parameter change); starts over like ``reset``."""
        self.settings = settings
        self.reset()

    def update(self, distance: float) -> bool:
        """Take the d^u of the next state; returns the flag after it."""
        settings = self.settings
        self._recent.append(distance)
        self.smoothed = sum(self._recent) / len(self._recent)
        if self.is_ood:
            if self.smoothed < settings.threshold - settings.hysteresis:
                self.is_ood = False
                self._above = 0
        else:
            self._above = self._above + 1 if self.smoothed > settings.threshold else 0
            self.is_ood = self._above >= settings.confirm_states
        return self.is_ood

