"""The decision rule on d^u (core.detection) with hand-made sequences, and the calibration
tool's fast form of it against the state-by-state one."""
from __future__ import annotations

import numpy as np
import pytest

from sero_ros.tools.calibrate import (Recording, auroc, choose, flag_intervals, measure, normal_peak,
                                      rule_statistic, weakest_push)
from sero_ros.core.detection import DetectionSettings, OodDetector

RULE = DetectionSettings(threshold=0.5, confirm_states=3, smoothing_states=1, hysteresis=0.1)


def run_rule(settings: DetectionSettings, distances) -> list[bool]:
    """The flag after each of ``distances``, from a fresh detector."""
    detector = OodDetector(settings)
    return [detector.update(float(distance)) for distance in distances]


def test_a_single_spike_never_raises_the_flag() -> None:
    assert not any(run_rule(RULE, [0.1, 0.1, 0.99, 0.1, 0.1, 0.99, 0.99, 0.1, 0.1]))


def test_sustained_ood_raises_the_flag_on_the_confirming_state() -> None:
    flags = run_rule(RULE, [0.1, 0.9, 0.9, 0.9, 0.9])
    assert flags == [False, False, False, True, True]   # the third state in a row above 0.5


def test_the_flag_falls_only_below_threshold_minus_hysteresis() -> None:
    flags = run_rule(RULE, [0.9, 0.9, 0.9, 0.45, 0.41, 0.39, 0.45])
    assert flags == [False, False, True, True, True, False, False]


def test_smoothing_averages_the_last_states() -> None:
    smooth = DetectionSettings(threshold=0.5, confirm_states=1, smoothing_states=2, hysteresis=0.0)
    # means: 0.1, 0.5 (not above), 0.55 -> up
    assert run_rule(smooth, [0.1, 0.9, 0.2]) == [False, False, True]
    detector = OodDetector(smooth)
    detector.update(0.9)
    assert detector.smoothed == pytest.approx(0.9)


def test_reset_and_configure_start_over() -> None:
    detector = OodDetector(DetectionSettings(threshold=0.5, confirm_states=1))
    assert detector.update(0.9)
    detector.reset()
    assert not detector.is_ood
    detector.configure(DetectionSettings(threshold=0.95, confirm_states=1))
    assert not detector.update(0.9)


@pytest.mark.parametrize("bad", [dict(threshold=1.5), dict(confirm_states=0), dict(smoothing_states=0),
                                 dict(threshold=0.3, hysteresis=0.4)])
def test_settings_out_of_range_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        DetectionSettings(**bad)


@pytest.mark.parametrize("seed", range(20))
def test_the_fast_form_agrees_with_the_detector_state_by_state(seed: int) -> None:
    rng = np.random.default_rng(seed)
    settings = DetectionSettings(threshold=float(rng.choice([0.3, 0.5, 0.7])), confirm_states=int(rng.integers(1, 5)),
                                 smoothing_states=int(rng.integers(1, 5)), hysteresis=0.05)
    distances = np.clip(rng.normal(0.4, 0.25, 400) + (rng.random(400) < 0.05) * 0.6, 0, 1)
    flags = run_rule(settings, distances)
    expected = [False] * len(flags)
    for rise, fall in flag_intervals(settings, distances):
        expected[rise:fall] = [True] * (fall - rise)
    assert flags == expected
    # the statistic the chooser's margin is on: the flag first rises where it passes the threshold
    above = np.flatnonzero(rule_statistic(settings, distances) > settings.threshold)
    assert (flags.index(True) if True in flags else None) == (int(above[0]) if above.size else None)


def test_rule_statistic_by_hand() -> None:
    """Smoothed over 2: 0.1, 0.5, 0.5, 0.4; the least of each 2 in a row: -inf, 0.1, 0.5, 0.4."""
    rule = DetectionSettings(threshold=0.5, confirm_states=2, smoothing_states=2)
    assert rule_statistic(rule, np.array([0.1, 0.9, 0.1, 0.7])) == pytest.approx([-np.inf, 0.1, 0.5, 0.4])
    assert rule_statistic(rule, np.array([0.9])).tolist() == [-np.inf]   # too short to confirm


def test_measure_counts_false_switches_detections_and_delays() -> None:
    recording = Recording(dt=0.05)
    recording.normal = [np.array([0.1, 0.9, 0.9, 0.9, 0.1, 0.1]), np.array([0.1] * 10)]   # one false switch
    recording.pushes = [(np.array([0.1, 0.1, 0.9, 0.9, 0.9, 0.9]), 2),      # fires 2 states after the push
                        (np.array([0.1, 0.1, 0.9, 0.2, 0.2, 0.2]), 2)]      # never confirmed: missed
    recording.falls = [(np.array([0.1, 0.1, 0.5, 0.9, 0.9, 0.9, 0.9]), 2, 3),   # fires within the window
                       (np.array([0.1, 0.9, 0.9, 0.9, 0.1, 0.2, 0.2]), 4, 5),   # a switch before the knock
                       (np.array([0.1, 0.1, 0.2, 0.3, 0.2, 0.3, 0.2]), 2, 3)]   # fallen, d^u low: missed
    result = measure(RULE, recording)
    assert result["false_switches"] == 1 + 1 and result["pushes_detected"] == 1
    assert result["missed"] == 1 and result["detection_delay_median_s"] == pytest.approx(0.1)
    assert result["falls"] == 3 and result["falls_detected"] == 1


def test_normal_hours_count_the_running_before_pushes_and_knocks() -> None:
    """Their false switches count: so does their time (else the rate came out too high)."""
    recording = Recording(dt=0.05)
    recording.normal = [np.full(600, 0.1)]
    recording.pushes = [(np.full(50, 0.1), 40)]
    recording.falls = [(np.full(50, 0.1), 20, 30)]
    assert recording.normal_hours == pytest.approx((600 + 40 + 20) * 0.05 / 3600)


def test_with_no_push_detected_the_fallback_takes_the_highest_threshold() -> None:
    """Every rule misses (no delay, NaN): the tie-break goes on to the threshold, highest first,
    instead of stopping at the NaNs with the grid's first, most trigger-happy rule."""
    recording = Recording(dt=0.05)
    recording.normal = [np.full(400, 0.05)]
    recording.pushes = [(np.full(60, 0.05), 20)]
    settings, result = choose(recording)
    assert result["missed"] == 1 and settings.threshold == 0.95


def test_targets_are_met_only_over_at_least_an_hour_of_running(tmp_path, capsys) -> None:
    import json

    from sero_ros import cli
    from sero_ros.resources import shipped_checkpoint

    assert cli.main(["calibrate", "--task", "half_cheetah", "--checkpoint", str(shipped_checkpoint("half_cheetah")),
                     "--hours", "0.002", "--pushes", "2", "--falls", "0", "--json", "--no-progress"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["normal_hours"] < 1.0 and result["targets_met"] is False


def test_choose_keeps_the_threshold_at_least_the_given_minimum() -> None:
    """Normal at d^u 0.05, pushes that only reach 0.28: the grid's threshold nearest the
    midpoint 0.165 is 0.15 (0.10 above Normal, 0.13 below the pushes); with the own criterion's epsilon 0.4 as
    the floor no rule catches them, and the chooser says so (missed pushes) rather than
    going below the floor."""
    recording = Recording(dt=0.05)
    recording.normal = [np.full(400, 0.05)]
    recording.pushes = [(np.r_[np.full(20, 0.05), np.full(40, 0.28)], 20)] * 3
    settings, result = choose(recording)
    assert settings.threshold == 0.15 and result["missed"] == 0 and result["false_switches"] == 0
    assert result["normal_peak"] == pytest.approx(0.05) and result["weakest_push"] == pytest.approx(0.28)
    settings, result = choose(recording, min_threshold=0.4)
    assert settings.threshold >= 0.4 and result["missed"] == 3


def test_choose_puts_the_threshold_midway_between_the_normal_peak_and_the_weakest_push() -> None:
    """Normal at 0.05 with one lone spike of 0.38; pushes to a steady 0.9. Rules that confirm
    over more states than they smooth never see the spike (Normal peak 0.05), so the widest
    margin is 0.4, at threshold 0.5; of those rules the quickest, 2 states in a row, unsmoothed.
    The highest threshold without a false switch (0.8) would leave 0.1 to the pushes."""
    recording = Recording(dt=0.001)   # every delay well within the target: only the margin decides
    recording.normal = [np.r_[np.full(200, 0.05), 0.38, np.full(200, 0.05)]]
    recording.pushes = [(np.r_[np.full(20, 0.05), np.full(40, 0.9)], 20)] * 3
    settings, result = choose(recording)
    assert (settings.threshold, settings.confirm_states, settings.smoothing_states) == (0.5, 2, 1)
    assert result["normal_peak"] == pytest.approx(0.05) and result["weakest_push"] == pytest.approx(0.9)
    single = DetectionSettings(threshold=0.5, confirm_states=1, smoothing_states=1)
    assert normal_peak(single, recording) == pytest.approx(0.38)        # the spike, unconfirmed
    assert weakest_push(single, recording) == pytest.approx(0.9)


def test_auroc_by_hand() -> None:
    assert auroc(np.array([0.1, 0.2]), np.array([0.8, 0.9])) == 1.0
    assert auroc(np.array([0.9, 0.8]), np.array([0.1, 0.2])) == 0.0
    # positives 0.5 vs negatives (0.5, 0.1): pairs 0.5 ~ 0.5 tie (1/2) and 0.5 > 0.1 (1): 0.75
    assert auroc(np.array([0.5, 0.1]), np.array([0.5])) == pytest.approx(0.75)


def test_sero_calibrate_reports_the_issue_keys_measured_apart_from_the_choice(tmp_path, capsys) -> None:
    import json

    from sero_ros import cli
    from sero_ros.resources import shipped_checkpoint

    out = tmp_path / "calibrate.json"
    assert cli.main(["calibrate", "--task", "half_cheetah", "--checkpoint", str(shipped_checkpoint("half_cheetah")),
                     "--hours", "0.005", "--pushes", "3", "--falls", "2", "--json", "--out", str(out),
                     "--no-progress"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == result
    for key in ("auroc", "false_switches_per_hour", "normal_hours", "pushes", "pushes_detected",
                "detection_delay_median_s", "detection_delay_max_s", "settings"):
        assert key in result, key
    assert result["pushes"] == 3 and result["normal_hours"] >= 0.005
    assert result["falls"] == 2 and 0 <= result["falls_detected"] <= 2
    assert result["seed"] != result["selection"]["seed"]   # measured on other episodes than chosen on
    assert result["criterion"] == "own" and result["settings"]["threshold"] >= result["min_threshold"] == 0.4
    DetectionSettings(**result["settings"])                 # a valid rule
    assert 0.0 <= result["auroc"] <= 1.0


def test_sero_calibrate_prints_the_rule_its_targets_and_its_margin(capsys) -> None:
    from sero_ros import cli
    from sero_ros.resources import shipped_checkpoint

    assert cli.main(["calibrate", "--task", "half_cheetah", "--checkpoint", str(shipped_checkpoint("half_cheetah")),
                     "--hours", "0.002", "--pushes", "2", "--falls", "0", "--no-progress"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-3].startswith("half_cheetah: AUROC ") and "rule threshold" in lines[-3], lines
    assert "false switches" in lines[-2] and "of 2 pushes detected" in lines[-2], lines
    assert lines[-1].startswith("  margin: the rule's Normal peak ") and "(chosen on: " in lines[-1], lines


def test_sero_calibrate_gives_up_with_a_clear_error_on_a_robot_that_never_falls(monkeypatch, capsys) -> None:
    from sero_ros import cli
    from sero_ros.resources import shipped_checkpoint
    from sero_ros.tools import calibrate

    monkeypatch.setattr(calibrate, "KNOCK_MAX_S", 0.0)   # no random action at all: nothing ever falls
    monkeypatch.setattr(calibrate, "KNOCKS_PER_FALL", 2)
    recordings, real_record = [], calibrate.record

    def counted(*args, **kwargs):
        recordings.append(args)
        return real_record(*args, **kwargs)

    monkeypatch.setattr(calibrate, "record", counted)
    assert cli.main(["calibrate", "--task", "half_cheetah", "--checkpoint", str(shipped_checkpoint("half_cheetah")),
                     "--hours", "0.001", "--pushes", "1", "--falls", "3", "--json", "--no-progress"]) == 2
    error = capsys.readouterr().err
    assert "no fall in 2 knocks of 0 s of random actions, tried before the recording" in error and "--falls 0" in error
    # found out before the Normal running and the pushes were recorded, not after them
    assert "choosing on" not in error and [args[2:4] for args in recordings] == [(0.0, 0)]


def test_the_former_default_is_pinned_whatever_the_defaults_become(monkeypatch) -> None:
    from sero_ros.core import detection
    from sero_ros.tools import calibrate

    from sero_ros.resources import shipped_checkpoint

    monkeypatch.setattr(detection.DetectionSettings.__init__, "__defaults__", (0.3, 2, 2, 0.05))
    assert detection.DetectionSettings().as_dict()["threshold"] == 0.3
    result = calibrate.calibrate(shipped_checkpoint("half_cheetah"), "half_cheetah", 0.001, 1, 0, progress=False,
                                 say=lambda text: None, falls=0)
    assert result["former_default"]["settings"] == {"threshold": 0.4, "confirm_states": 3, "smoothing_states": 1,
                                                    "hysteresis": 0.05}


def test_sero_calibrate_stops_on_sigterm_as_on_ctrl_c(tmp_path) -> None:
    import signal
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-m", "sero_ros.cli", "calibrate", "--task", "half_cheetah",
                              "--hours", "1", "--pushes", "1", "--falls", "0", "--no-progress"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert "choosing on" in child.stdout.readline()   # recording
        child.send_signal(signal.SIGTERM)
        _, error = child.communicate(timeout=60)
    finally:
        child.kill()
    assert (child.returncode, error) == (130, "sero: interrupted\n")


@pytest.mark.parametrize("task", ["half_cheetah", "hopper", "walker2d", "ant"])
def test_the_shipped_params_take_the_rule_their_calibration_chose(task: str) -> None:
    """params/<robot>.yaml (both nodes) against docs/results/calibrate_<robot>.json: a
    calibration committed without experiments/apply_calibration.py fails here."""
    import json
    from pathlib import Path

    from sero_ros.nodes.parameters import node_parameters
    from sero_ros.resources import params_file

    chosen = json.loads((Path(__file__).parents[1] / "docs" / "results" / f"calibrate_{task}.json").read_text())
    for node in ("policy_node", "ood_monitor_node"):
        values = node_parameters(params_file(task), f"/{node}")
        assert DetectionSettings(values["uncertainty_threshold"], values["ood_confirm_states"],
                                 values["ood_smoothing_states"], values["hysteresis"]).as_dict() == chosen["settings"], node
