"""The per-episode log (runtime.episode_log) and the recovery milestones `sero demo
--until-recovered` reads from it (demo.measure_recovery), on hand-made episodes."""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from sero_ros.runtime.episode_log import FIELDS, EpisodeLog, EpisodeRecord, read_episode_log
from sero_ros.tools.demo import (DemoError, Push, Resume, measure_recovery, needs_another_flip, normal_episode,
                                 parse_push_reply, previous_run, stitched, write_results, start_over_advice)

DT = 0.05
NAN = math.nan


def record(episode: int, start_mode: str, end_mode: str, end: str, steps: int, episode_return: float,
           total_steps: int, stamp_s: float, first_in: int = -1, switch_to_task: int = -1,
           wall_time: float = 0.0, left: int | None = -1) -> EpisodeRecord:
    return EpisodeRecord(episode=episode, start_mode=start_mode, end_mode=end_mode, end=end, steps=steps,
                         episode_return=episode_return, total_steps=total_steps, stamp_s=stamp_s,
                         wall_time=wall_time, first_in_distribution_step=first_in,
                         first_in_distribution_wall_time=wall_time if first_in >= 0 else NAN,
                         switch_to_task_step=switch_to_task,
                         switch_to_task_wall_time=wall_time if switch_to_task >= 0 else NAN, updates=0,
                         left_distribution_step=left)


def test_the_log_appends_rows_reads_them_back_and_refuses_a_foreign_file(tmp_path: Path) -> None:
    path = tmp_path / "logs" / "episodes.csv"
    first = record(1, "task", "task", "truncated", 1000, 8990.12345678, 1000, 50.05, first_in=0)
    log = EpisodeLog(path)
    log.append(first)
    log.close()
    again = EpisodeLog(path)   # a second run appends under the same header
    again.append(replace(first, episode=2, first_in_distribution_step=-1, first_in_distribution_wall_time=NAN))
    again.close()
    text = path.read_text()
    assert text.splitlines()[0] == ",".join(FIELDS) and text.count("episode,") == 1
    rows = read_episode_log(path)
    assert [r.episode for r in rows] == [1, 2]
    assert rows[0].episode_return == pytest.approx(8990.1235) and rows[0].first_in_distribution_step == 0
    assert math.isnan(rows[1].first_in_distribution_wall_time)
    with path.open("a") as file:   # a row cut off by a crash mid-write
        file.write("3,retraining,retr")
    assert [r.episode for r in read_episode_log(path)] == [1, 2]
    other = tmp_path / "progress.csv"
    other.write_text("step,eval_return_mean\n1,2\n")
    with pytest.raises(ValueError, match="not an episode log"):
        EpisodeLog(other)
    assert other.read_text() == "step,eval_return_mean\n1,2\n"   # left as it was
    assert read_episode_log(tmp_path / "missing.csv") == []


def test_a_log_from_before_left_distribution_step_is_read_and_given_the_column_when_continued(tmp_path: Path) -> None:
    old_columns = FIELDS[:FIELDS.index("left_distribution_step")]
    path = tmp_path / "episodes.csv"
    row = record(1, "retraining", "task", "truncated", 1000, 500.0, 1000, 50.0, first_in=70, switch_to_task=300)
    path.write_text(",".join(old_columns) + "\n" + ",".join(str(getattr(row, name)) for name in old_columns) + "\n")
    (read,) = read_episode_log(path)
    assert read.left_distribution_step is None and read.stayed_in_after_switch is None   # not recorded
    log = EpisodeLog(path)   # a resumed run: the log gains the column, its rows kept as they were
    log.append(replace(row, episode=2, left_distribution_step=-1))
    log.close()
    assert path.read_text().splitlines()[0] == ",".join(FIELDS)
    first, second = read_episode_log(path)
    assert first == read and second.left_distribution_step == -1
    assert [p.name for p in tmp_path.iterdir()] == ["episodes.csv"]


def test_stayed_in_after_the_switch_back() -> None:
    back = record(1, "retraining", "task", "truncated", 1000, 900.0, 1000, 50.0, first_in=70, switch_to_task=300)
    assert replace(back, left_distribution_step=-1).stayed_in_after_switch is True
    assert replace(back, left_distribution_step=340).stayed_in_after_switch is False   # fell in task mode
    assert replace(back, switch_to_task_step=1000).stayed_in_after_switch is True      # switched at the end
    assert replace(back, switch_to_task_step=-1, left_distribution_step=-1).stayed_in_after_switch is None


def test_first_in_distribution_total_steps_and_whole_task_mode() -> None:
    got_up = record(3, "retraining", "task", "truncated", 1000, 9000.0, 2012, 100.75, first_in=8, switch_to_task=212)
    assert got_up.first_in_distribution_total_steps == 2012 - 1000 + 8
    assert not got_up.whole_task_mode
    assert record(4, "task", "task", "truncated", 1000, 9000.0, 3012, 150.8, first_in=0).whole_task_mode
    assert record(5, "task", "task", "truncated", 10, 0.0, 3022, 151.3).first_in_distribution_total_steps is None


# A run: episode 1 Normal (1000 steps, ends at stamp 50.05); its reset state is stamped 50.10;
# the flip comes 7 steps into episode 2 (stamp 50.45) and is detected 5 steps later (50.70).
NORMAL = record(1, "task", "task", "truncated", 1000, 9000.0, 1000, 50.05, first_in=0, wall_time=10.0)
PUSH = Push(stamp_s=50.45, wall_time=11.0)
PUSHED = record(2, "task", "task", "switched", 12, 1.0, 1012, 50.70, first_in=0, wall_time=11.5)


def test_milestones_count_control_steps_from_the_flip() -> None:
    runs = [NORMAL, PUSHED,
            # retraining from the detection on: up at step 300 of its second episode ...
            record(3, "retraining", "retraining", "truncated", 1000, 0.0, 2012, 100.75, wall_time=20.0),
            record(4, "retraining", "task", "truncated", 1000, 5000.0, 3012, 150.85, first_in=300,
                   switch_to_task=500, wall_time=30.0),
            # ... and a whole task-mode episode at 95 % of the Normal return.
            record(5, "task", "task", "truncated", 1000, 8550.0, 4012, 200.95, first_in=0, wall_time=40.0)]
    result = measure_recovery(runs, PUSH, DT, normal_return=9000.0)
    assert result.push_total_steps == 1007
    assert result.steps_to_detect == 5
    assert result.steps_to_in_distribution == 2012 + 300 - 1007
    assert result.steps_to_task == 2012 + 500 - 1007
    assert result.recovered and result.final_task_return == 8550.0 and result.steps_to_recovered == 4012 - 1007
    assert result.wall_s_to_detect == pytest.approx(0.5) and result.wall_s_to_task == pytest.approx(19.0)
    assert result.steps_since_push == 4012 - 1007 and result.switches_to_retraining == 1
    assert result.getting_up is runs[3]
    assert result.retraining_steps == 1000 + 500   # episode 3 whole, episode 4 until its switch


def test_a_switch_back_counts_only_when_the_robot_stayed_up_to_its_episode_end() -> None:
    """A task-mode episode starts at the Normal spawn: after a switch back the robot fell (in
    task mode, unnoticed), so the good episode that follows shows nothing of getting up."""
    fell = record(3, "retraining", "task", "truncated", 1000, 1037.0, 2012, 100.75, first_in=72,
                  switch_to_task=313, left=340)
    good = record(4, "task", "task", "truncated", 1000, 0.95 * 9000.0, 3012, 150.8, first_in=0)
    result = measure_recovery([NORMAL, PUSHED, fell, good], PUSH, DT, 9000.0)
    assert not result.recovered and result.switch_backs_not_kept == 1
    assert result.steps_to_task == 2012 - 1000 + 313 - 1007   # the milestone is still the first switch
    kept = record(5, "retraining", "task", "truncated", 1000, 6000.0, 4012, 200.85, first_in=60, switch_to_task=400)
    again = replace(good, episode=6, total_steps=5012, stamp_s=250.9)
    flipped = replace(PUSHED, episode=5, total_steps=3020, stamp_s=151.2)   # flipped again, detected
    result = measure_recovery([NORMAL, PUSHED, fell, good, flipped, replace(kept, total_steps=4020, stamp_s=201.25),
                               replace(again, total_steps=5020, stamp_s=251.3)], PUSH, DT, 9000.0)
    assert result.recovered and result.steps_to_recovered == 5020 - 1007 and result.switch_backs_not_kept == 1
    # a whole task-mode episode that left distribution before its end does not count either
    left_late = replace(good, left_distribution_step=900)
    kept_then_left = [NORMAL, PUSHED, replace(kept, episode=3, total_steps=2012, stamp_s=100.75), left_late]
    assert not measure_recovery(kept_then_left, PUSH, DT, 9000.0).recovered
    # logs from before left_distribution_step: a switch at the episode's last step is kept;
    # one before it cannot be shown to be
    at_the_end = replace(fell, switch_to_task_step=1000, left_distribution_step=None)
    assert measure_recovery([NORMAL, PUSHED, at_the_end, good], PUSH, DT, 9000.0).recovered
    unknown = replace(fell, left_distribution_step=None)
    result = measure_recovery([NORMAL, PUSHED, unknown, replace(good, left_distribution_step=None)], PUSH, DT, 9000.0)
    assert not result.recovered and result.switch_backs_not_kept == 1


def test_the_demo_flips_again_only_when_task_mode_would_go_on_without_a_recovery() -> None:
    fell = record(3, "retraining", "task", "truncated", 1000, 1037.0, 2012, 100.75, first_in=72,
                  switch_to_task=313, left=340)
    good = record(4, "task", "task", "truncated", 1000, 0.95 * 9000.0, 3012, 150.8, first_in=0)
    floor = 0.9 * 9000.0
    runs = [NORMAL, PUSHED, fell, good]
    assert needs_another_flip(runs, measure_recovery(runs, PUSH, DT, 9000.0), floor)
    below = runs[:-1] + [replace(good, episode_return=0.5 * 9000.0)]   # the floor sends it back to retraining
    assert not needs_another_flip(below, measure_recovery(below, PUSH, DT, 9000.0), floor)
    kept = runs[:2] + [replace(fell, left_distribution_step=-1), good]   # recovered: nothing to test again
    assert not needs_another_flip(kept, measure_recovery(kept, PUSH, DT, 9000.0), floor)
    before_any_switch_back = [NORMAL]
    assert not needs_another_flip(before_any_switch_back, measure_recovery(before_any_switch_back, PUSH, DT, 9000.0),
                                  floor)
    cut = runs[:-1] + [replace(good, end="switched", steps=400)]   # noticed and back in retraining
    assert not needs_another_flip(cut, measure_recovery(cut, PUSH, DT, 9000.0), floor)


def test_the_normal_return_passes_over_a_stalled_episode_and_refuses_a_switch_or_a_fall(tmp_path: Path) -> None:
    stalled = record(1, "task", "task", "dropped", 545, 4957.4, 545, 27.3)
    whole = record(2, "task", "task", "truncated", 1000, 9100.0, 1545, 77.3)
    assert normal_episode([], tmp_path) is None
    assert normal_episode([stalled], tmp_path) is None   # a stall is not the rule firing: wait for the next
    assert normal_episode([stalled, whole], tmp_path) == whole
    switched = record(1, "task", "retraining", "switched", 300, 2700.0, 300, 15.0)
    with pytest.raises(DemoError, match="decision rule fired"):
        normal_episode([switched, whole], tmp_path)
    fell = record(1, "task", "task", "terminated", 80, 90.0, 80, 4.0)
    with pytest.raises(DemoError, match="fell on the Normal task"):
        normal_episode([stalled, fell], tmp_path)


def test_not_recovered_below_ninety_percent_nor_before_back_in_task_nor_on_a_cut_episode() -> None:
    up = record(3, "retraining", "task", "truncated", 1000, 5000.0, 2012, 100.75, first_in=100, switch_to_task=400)
    low = record(4, "task", "task", "truncated", 1000, 0.89 * 9000.0, 3012, 150.8, first_in=0)
    result = measure_recovery([NORMAL, PUSHED, up, low], PUSH, DT, 9000.0)
    assert not result.recovered and result.final_task_return == pytest.approx(0.89 * 9000.0)
    assert result.steps_to_task == 2012 - 1000 + 400 - 1007
    # A task-mode episode in the pushed one's place that was never detected: nothing reached.
    undetected = replace(PUSHED, end="truncated", steps=1000, total_steps=2000, stamp_s=100.05)
    missed = measure_recovery([NORMAL, undetected, replace(low, total_steps=3000, stamp_s=150.1)], PUSH, DT, 9000.0)
    assert missed.steps_to_detect is None and not missed.recovered and missed.final_task_return is None
    assert missed.steps_since_push == 3000 - (2000 - 992)
    # Nothing after the flip yet.
    assert measure_recovery([NORMAL], PUSH, DT, 9000.0).steps_since_push == 0


def test_a_switch_back_of_a_robot_never_up_by_the_tasks_test_is_not_kept() -> None:
    """The own criterion switches back on d^u alone: a fallen robot whose d^u looks familiar is
    not up, however well the next episode from the Normal spawn scores."""
    never_up = record(3, "retraining", "task", "truncated", 1000, 0.0, 2012, 100.75, switch_to_task=600)
    good = record(4, "task", "task", "truncated", 1000, 0.95 * 9000.0, 3012, 150.8, first_in=0)
    result = measure_recovery([NORMAL, PUSHED, never_up, good], PUSH, DT, 9000.0)
    assert not result.recovered and result.switch_backs_not_kept == 1 and result.steps_to_in_distribution is None
    up_after = replace(never_up, first_in_distribution_step=700)     # up only after the switch
    assert not measure_recovery([NORMAL, PUSHED, up_after, good], PUSH, DT, 9000.0).recovered
    at_the_end = replace(never_up, switch_to_task_step=1000, left_distribution_step=None)
    assert not measure_recovery([NORMAL, PUSHED, at_the_end, good], PUSH, DT, 9000.0).recovered


def test_switches_at_an_episodes_end_by_the_return_floor_are_counted() -> None:
    """task_return_floor switches after a whole task-mode episode's 'truncated' row: no
    'switched' row says so, the next episode starting in retraining does."""
    up = record(3, "retraining", "task", "truncated", 1000, 3000.0, 2012, 100.75, first_in=100, switch_to_task=400)
    low = record(4, "task", "task", "truncated", 1000, 0.5 * 9000.0, 3012, 150.8, first_in=0)
    retraining = record(5, "retraining", "retraining", "truncated", 1000, 0.0, 4012, 200.85, first_in=0)
    result = measure_recovery([NORMAL, PUSHED, up, low, retraining], PUSH, DT, 9000.0)
    assert result.switches_to_retraining == 2 and not result.recovered


def test_after_a_relapse_the_milestones_stay_the_first_and_recovery_is_the_later_episode() -> None:
    up = record(3, "retraining", "task", "switched", 600, 3000.0, 1612, 80.75, first_in=100, switch_to_task=400)
    again = record(4, "retraining", "task", "truncated", 1000, 6000.0, 2612, 130.8, first_in=50, switch_to_task=300)
    whole = record(5, "task", "task", "truncated", 1000, 9100.0, 3612, 180.85, first_in=0)
    result = measure_recovery([NORMAL, PUSHED, up, again, whole], PUSH, DT, 9000.0)
    assert result.switches_to_retraining == 2   # the flip's, and the fall after the first switch back
    assert result.steps_to_detect == 5
    assert result.steps_to_in_distribution == 1612 - 600 + 100 - 1007
    assert result.steps_to_task == 1612 - 600 + 400 - 1007
    assert result.recovered and result.steps_to_recovered == 3612 - 1007 and result.getting_up is again


def test_the_push_reply_gives_its_stamp_or_a_clear_error() -> None:
    assert parse_push_reply("pushed hopper into its OOD spawn state (out of distribution) at sim time 12.344 s") \
        == pytest.approx(12.344)
    with pytest.raises(DemoError, match="did not push: /sim/push_ood is not available"):
        parse_push_reply("/sim/push_ood is not available")


def test_a_continued_run_is_stitched_into_one_and_measured_across_the_resume() -> None:
    """A run cut off after its first retraining episode and continued: the new node counts its
    steps and its simulator the stamps from 0 again, 500 s of wall time went by in between."""
    before = [NORMAL, PUSHED,
              record(3, "retraining", "retraining", "truncated", 1000, 0.0, 2012, 100.75, wall_time=20.0)]
    after = [record(1, "retraining", "task", "truncated", 1000, 5000.0, 1000, 50.0, first_in=300,
                    switch_to_task=500, wall_time=530.0),
             record(2, "task", "task", "truncated", 1000, 8550.0, 2000, 100.05, first_in=0, wall_time=540.0)]
    runs = stitched(before + after, [Resume(at_row=3, gap_s=500.0)], DT)
    assert runs[:3] == before
    # steps and stamps go on from the row before (the first episode one dt after it); wall time leaves out the gap
    assert [r.total_steps for r in runs[3:]] == [3012, 4012]
    assert [r.stamp_s for r in runs[3:]] == pytest.approx([100.75 + DT + 50.0, 100.75 + DT + 100.05])
    assert [r.wall_time for r in runs[3:]] == pytest.approx([30.0, 40.0])
    assert runs[3].switch_to_task_wall_time == pytest.approx(30.0) and math.isnan(runs[4].switch_to_task_wall_time)
    result = measure_recovery(runs, PUSH, DT, normal_return=9000.0)
    # what the same run without the cut gives (test_milestones_count_control_steps_from_the_flip)
    assert result.steps_to_in_distribution == 2012 + 300 - 1007 and result.steps_to_task == 2012 + 500 - 1007
    assert result.recovered and result.steps_to_recovered == 4012 - 1007
    assert result.wall_s_to_task == pytest.approx(19.0)
    assert stitched(before, [Resume(at_row=3, gap_s=9.0)], DT) == before   # resumed, no row of its own yet


def test_the_episode_a_stop_cut_counts_in_the_steps_and_the_continued_run_goes_on_after_it() -> None:
    """Cut 400 steps into its second retraining episode (policy_node logs it, end ``stopped``):
    those steps were run, so they count, and the continued run's steps follow them."""
    cut = record(4, "retraining", "retraining", "stopped", 400, 0.0, 2412, 120.75, wall_time=40.0)
    before = [NORMAL, PUSHED, record(3, "retraining", "retraining", "truncated", 1000, 0.0, 2012, 100.75), cut]
    assert measure_recovery(before, PUSH, DT, 9000.0).steps_since_push == 2412 - 1007
    after = [record(1, "retraining", "task", "truncated", 1000, 5000.0, 1000, 50.0, first_in=300, switch_to_task=500),
             record(2, "task", "task", "truncated", 1000, 8550.0, 2000, 100.05, first_in=0)]
    runs = stitched(before + after, [Resume(at_row=4, gap_s=60.0)], DT)
    assert [r.total_steps for r in runs[4:]] == [3412, 4412]
    result = measure_recovery(runs, PUSH, DT, 9000.0)
    assert result.steps_to_task == 2412 + 500 - 1007 and result.retraining_steps == 1000 + 400 + 500
    assert result.recovered and result.steps_to_recovered == 4412 - 1007
    # A task-mode episode cut by a stop is no whole one: it neither recovers nor sets the final return.
    cut_in_task = record(2, "task", "task", "stopped", 600, 8800.0, 4012, 130.0, first_in=0)
    cut_short = measure_recovery([*runs[:5], cut_in_task], PUSH, DT, 9000.0)
    assert not cut_short.recovered and cut_short.final_task_return is None
    assert cut_short.steps_since_push == 4012 - 1007


def test_a_run_is_continued_only_as_the_same_run(tmp_path: Path) -> None:
    settings = {"checkpoint": "checkpoints/half_cheetah.safetensors", "checkpoint_sha256": "ab12",
                "training_steps": 300000, "random_steps": 10000,
                "min_retraining_steps": 0, "updates_per_step": 1.0, "seed": 0, "lockstep": True,
                "learner": "local", "max_steps": 1000, "in_distribution_exit_s": 10.0, "criterion": "own",
                "task_return_floor": 900.0}
    summary = {"task": "half_cheetah", "recovered": False, "steps_since_push": 5000, "push_stamp_s": 8.0,
               "push_wall_time": 1.0, "settings": settings}
    with pytest.raises(DemoError, match="holds no run .episodes.csv. to continue: leave out --resume"):
        previous_run(tmp_path, settings, 9000, "half_cheetah")
    (tmp_path / "episodes.csv").write_text(",".join(FIELDS) + "\n")
    # Cut off before its summary (before the flip): neither continued nor started over in place,
    # and both messages say so, neither sends the user to the other.
    with pytest.raises(DemoError, match="nothing to continue: .*summary.json does not exist: it stopped before the "
                                        "flip or before its summary; choose another --out, or remove its files"):
        previous_run(tmp_path, settings, 9000, "half_cheetah")
    assert start_over_advice(tmp_path).startswith("it cannot be continued (") and "--resume" not in \
        start_over_advice(tmp_path)
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(DemoError, match="policy.safetensors does not exist: the policy's learning was not saved"):
        previous_run(tmp_path, settings, 9000, "half_cheetah")
    assert "random phase" in start_over_advice(tmp_path) and "--resume" not in start_over_advice(tmp_path)
    (tmp_path / "policy.safetensors").write_bytes(b"saved")
    assert start_over_advice(tmp_path) == "choose another --out, or continue it with --resume"
    assert previous_run(tmp_path, {**settings, "max_steps": 9000}, 9000, "half_cheetah") == summary
    with pytest.raises(DemoError, match="holds a run of 'half_cheetah', not 'hopper'"):
        previous_run(tmp_path, settings, 9000, "hopper")
    with pytest.raises(DemoError, match="has updates_per_step 1.0, this command 2.0"):
        previous_run(tmp_path, {**settings, "updates_per_step": 2.0}, 9000, "half_cheetah")
    with pytest.raises(DemoError, match="has in_distribution_exit_s 10.0, this command 2.0"):   # the params file changed
        previous_run(tmp_path, {**settings, "in_distribution_exit_s": 2.0}, 9000, "half_cheetah")
    with pytest.raises(DemoError, match="at 5000 steps after the flip, --max-steps is 5000"):
        previous_run(tmp_path, settings, 5000, "half_cheetah")
    with pytest.raises(DemoError, match="has criterion 'own', this command 'explicit'"):
        previous_run(tmp_path, {**settings, "criterion": "explicit"}, 9000, "half_cheetah")
    # a run from before 'learner' and 'criterion' were recorded ran the local learner and the own criterion
    old = {**summary, "settings": {k: v for k, v in settings.items() if k not in ("learner", "criterion")}}
    (tmp_path / "summary.json").write_text(json.dumps(old))
    assert previous_run(tmp_path, settings, 9000, "half_cheetah") == old
    with pytest.raises(DemoError, match="has learner 'local', this command 'remote'"):
        previous_run(tmp_path, {**settings, "learner": "remote"}, 9000, "half_cheetah")
    with pytest.raises(DemoError, match="has criterion 'own', this command 'explicit'"):
        previous_run(tmp_path, {**settings, "criterion": "explicit"}, 9000, "half_cheetah")
    # the trained policy: the same contents, wherever the file is now; a newer policy shipped
    # under the same path is another run's start
    moved = {**settings, "checkpoint": "elsewhere/half_cheetah.safetensors"}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    assert previous_run(tmp_path, moved, 9000, "half_cheetah") == summary
    with pytest.raises(DemoError, match="started from another trained policy"):
        previous_run(tmp_path, {**settings, "checkpoint_sha256": "cd34"}, 9000, "half_cheetah")
    # runs from before the hash was recorded: the same path and training steps
    unhashed = {**summary, "settings": {k: v for k, v in settings.items() if k != "checkpoint_sha256"}}
    (tmp_path / "summary.json").write_text(json.dumps(unhashed))
    assert previous_run(tmp_path, {**settings, "checkpoint_sha256": "cd34"}, 9000, "half_cheetah") == unhashed
    for other in ({"training_steps": 1000000}, {"checkpoint": "elsewhere/half_cheetah.safetensors"}):
        with pytest.raises(DemoError, match=r"\('checkpoints/half_cheetah.safetensors', 300000 training steps\)"):
            previous_run(tmp_path, {**settings, **other}, 9000, "half_cheetah")
    (tmp_path / "summary.json").write_text(json.dumps({**summary, "push_stamp_s": None}))
    with pytest.raises(DemoError, match="stopped before the flip"):
        previous_run(tmp_path, settings, 9000, "half_cheetah")
    # recovered: nothing to continue, unless today's criterion says it was not (a switch back
    # the robot fell after, which an older demo took for a recovery)
    push = {"push_stamp_s": PUSH.stamp_s, "push_wall_time": PUSH.wall_time, "normal_return": 9000.0}
    done = {**summary, **push, "recovered": True, "steps_to_recovered": 3005}
    (tmp_path / "summary.json").write_text(json.dumps(done))
    log = EpisodeLog(tmp_path / "episodes.csv")
    for row in (NORMAL, PUSHED, record(3, "retraining", "task", "truncated", 1000, 1037.0, 2012, 100.75, first_in=72,
                                       switch_to_task=313, left=340),
                record(4, "task", "task", "truncated", 1000, 8600.0, 3012, 150.8, first_in=0)):
        log.append(row)
    log.close()
    assert previous_run(tmp_path, settings, 9000, "half_cheetah") == done
    log = EpisodeLog(tmp_path / "episodes.csv")
    log.append(record(5, "retraining", "task", "truncated", 1000, 6000.0, 4012, 200.85, first_in=60,
                      switch_to_task=400))
    log.append(record(6, "task", "task", "truncated", 1000, 8600.0, 5012, 250.9, first_in=0))
    log.close()
    with pytest.raises(DemoError, match="recovered at 3005 steps"):
        previous_run(tmp_path, settings, 9000, "half_cheetah")


def test_the_summary_is_written_whatever_becomes_of_the_figures(tmp_path: Path) -> None:
    """Hours of a run end in summary.json: a figure that fails (no offscreen GL on the
    machine, say) is a warning, not a traceback that loses it."""
    said: list[str] = []

    def no_gl(path: Path) -> None:
        raise RuntimeError("no OpenGL context")

    def gif(path: Path) -> int:
        path.write_bytes(b"GIF89a")
        return 5

    summary = {"recovered": True}
    written = write_results(tmp_path, summary, {"episodes.png": no_gl, "recovery.gif": gif}, said.append)
    assert written == ["summary.json", "recovery.gif"]
    assert json.loads((tmp_path / "summary.json").read_text()) == {"recovered": True, "gif_frames": 5}
    assert said == ["sero demo: warning: episodes.png not drawn: RuntimeError: no OpenGL context"]
    assert write_results(tmp_path, {"recovered": False}, {"recovery.gif": no_gl}, said.append) == ["summary.json"]
    assert json.loads((tmp_path / "summary.json").read_text()) == {"recovered": False}
