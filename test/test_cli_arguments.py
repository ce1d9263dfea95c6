"""`sero` rejects out-of-range options with argparse's `error:` line and exit status 2 before
anything runs, `sero demo` reads ROS_DOMAIN_ID as ROS does, and every option's help says what
it is and its default."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sero_ros import cli
from sero_ros.tools import demo
from sero_ros.tools.demo import DemoError, DemoOptions, _domain_id


@pytest.fixture(autouse=True)
def no_demo_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    """A command these tests expect to be refused never starts the ROS stack."""
    def started(options: DemoOptions) -> int:
        raise AssertionError(f"the demo started: {options}")
    monkeypatch.setattr(demo, "run_demo", started)


@pytest.mark.parametrize("argv, option", [
    (["train", "--task", "hopper", "--seed", "-1"], "--seed"),
    (["eval", "--task", "hopper", "--seed", str(2 ** 32)], "--seed"),
    (["train", "--task", "hopper", "--mc-samples", "1"], "--mc-samples"),
    (["train", "--task", "hopper", "--dropout", "1.5"], "--dropout"),
    (["train", "--task", "hopper", "--dropout", "1"], "--dropout"),
    (["train", "--task", "hopper", "--dropout", "-0.1"], "--dropout"),
    (["train", "--task", "hopper", "--batch-size", "300", "--replay", "200"], "--batch-size 300"),
    (["retrain", "--task", "hopper", "--batch-size", "256", "--replay", "100"], "--batch-size 256"),
    (["demo", "--duration", "0"], "--duration"),
    (["demo", "--duration", "nan"], "--duration"),
    (["demo", "--push-after", "-1"], "--push-after"),
    (["demo", "--push-after", "inf"], "--push-after"),               # once: never pushed, without a word
    (["calibrate", "--task", "hopper", "--hours", "inf"], "--hours"),  # once: an OverflowError traceback
    (["demo", "--resume", "--out", "runs/x"], "--resume"),          # continues an --until-recovered run
    (["demo", "--until-recovered", "--resume"], "--resume"),        # ... the one in --out
    (["demo", "--criterion", "explicit"], "--criterion"),           # a setting of an --until-recovered run
    (["demo", "--until-recovered", "--criterion", "oc"], "--criterion"),
    # An option that would have no effect on the kind of demo asked for, given with any value.
    (["demo", "--seed", "0"], "--seed is a setting of an --until-recovered run"),
    (["demo", "--min-retraining-steps", "0"], "--min-retraining-steps is a setting of an --until-recovered run"),
    (["demo", "--max-steps", "5"], "--max-steps is a setting"),
    (["demo", "--random-steps", "10000"], "--random-steps is a setting"),
    (["demo", "--updates-per-step", "2"], "--updates-per-step is a setting"),
    (["demo", "--real-time"], "--real-time is a setting"),
    (["demo", "--json"], "--json is a setting"),
    (["demo", "--until-recovered", "--duration", "90"], "--duration does not go with it"),
    (["demo", "--until-recovered", "--push-after", "0"], "--push-after does not go with it"),
    (["demo", "--until-recovered", "--no-push"], "--no-push does not go with it"),
    # A flip at or after the end never comes.
    (["demo", "--push-after", "8", "--duration", "8"], "--push-after 8 is not before the end (--duration 8)"),
    (["demo", "--duration", "5"], "--push-after 8 is not before the end (--duration 5)"),   # the default flip
    (["demo", "--no-push", "--push-after", "3"], "--push-after is when the robot is flipped"),
    (["bench", "ros", "--seconds", "0"], "--seconds"),
    (["bench", "ros", "--updates-per-step", "0"], "--updates-per-step"),
    (["bench", "ros", "--domain-id", "233"], "--domain-id"),
    (["bench", "ros", "--pin-learner"], "--pin-learner pins learner_node, which runs only with --learner remote"),
    (["bench", "soak", "--domain-id", "-1"], "--domain-id"),
])
def test_out_of_range_options_exit_2_naming_the_option(argv: list[str], option: str,
                                                       capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as caught:
        cli.main(argv)
    assert caught.value.code == 2
    error = capsys.readouterr().err
    assert "error:" in error and option in error and "Traceback" not in error, error


def test_train_refuses_no_dropout_which_d_u_needs(capsys: pytest.CaptureFixture) -> None:
    """Without dropout every MC pass is the same, d^u is 0 everywhere and never flags a state.
    (Parsed only: accepted, the command would train.)"""
    with pytest.raises(SystemExit) as caught:
        cli.build_parser().parse_args(["train", "--task", "hopper", "--dropout", "0"])
    assert caught.value.code == 2
    assert "--dropout: must be in (0, 1): d^u is the variance over dropout masks" in capsys.readouterr().err


def test_calibrate_and_render_refuse_an_out_they_could_not_write_before_the_work(tmp_path: Path, capsys) -> None:
    # The JSON is written after the hours of measuring: a directory there once lost them.
    assert cli.main(["calibrate", "--task", "hopper", "--out", str(tmp_path)]) == 2
    error = capsys.readouterr().err
    assert f"--out {tmp_path} is a directory" in error and "Traceback" not in error, error
    blocked = tmp_path / "file"
    blocked.write_text("")
    assert cli.main(["calibrate", "--task", "hopper", "--out", str(blocked / "calibrate.json")]) == 2
    assert f"{blocked} is not a directory" in capsys.readouterr().err
    assert cli.main(["render", "--task", "hopper", "--out", str(tmp_path)]) == 2   # sero render too
    assert f"--out {tmp_path} is a directory" in capsys.readouterr().err


@pytest.mark.parametrize("argv, needed", [
    (["train", "--task", "hopper", "--out"], "a run directory"),
    (["retrain", "--task", "hopper", "--out"], "a run directory"),
    (["demo", "--out"], "a run directory"),
    (["bench", "ros", "--log-dir"], "a directory for the node logs"),
    (["bench", "soak", "--log-dir"], "a directory for the node logs"),
])
def test_a_directory_option_that_names_a_file_is_refused_naming_it(argv: list[str], needed: str, tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    """Once "[Errno 17] File exists: 'afile'", from a mkdir after the command had started."""
    option, blocked = argv[-1], tmp_path / "afile"
    blocked.write_text("kept")
    assert cli.main([*argv, str(blocked)]) == 2
    assert capsys.readouterr().err == f"sero: error: {option} {blocked} is a file; {needed} is needed\n"
    assert cli.main([*argv, str(blocked / "run")]) == 2
    assert f"{option} {blocked / 'run'} lies in {blocked}, a file; {needed}" in capsys.readouterr().err
    assert blocked.read_text() == "kept" and os.listdir(tmp_path) == ["afile"]


def test_the_edges_of_the_ranges_are_accepted() -> None:
    parser = cli.build_parser()
    args = parser.parse_args(["train", "--task", "hopper", "--seed", "0", "--mc-samples", "2", "--dropout", "0.001",
                              "--batch-size", "200", "--replay", "200"])
    assert (args.seed, args.mc_samples, args.dropout, args.batch_size, args.replay) == (0, 2, 0.001, 200, 200)
    args = parser.parse_args(["demo", "--push-after", "0", "--duration", "0.5"])
    assert (args.push_after, args.duration, args.no_push) == (0.0, 0.5, False)
    assert parser.parse_args(["demo", "--no-push"]).no_push
    assert parser.parse_args(["bench", "ros", "--domain-id", "0", "--updates-per-step", "0.5"]).domain_id == 0
    assert parser.parse_args(["bench", "soak", "--domain-id", "232"]).domain_id == 232


def test_the_demo_gets_the_options_given_and_its_defaults_for_the_rest(monkeypatch: pytest.MonkeyPatch) -> None:
    asked: list[DemoOptions] = []
    monkeypatch.setattr(demo, "run_demo", lambda options: asked.append(options) or 0)
    assert cli.main(["demo"]) == 0
    assert asked.pop() == DemoOptions()
    assert cli.main(["demo", "--no-push", "--duration", "5"]) == 0   # no flip to come before the end
    assert (asked[-1].push_after_s, asked.pop().duration_s) == (None, 5.0)
    assert cli.main(["demo", "--push-after", "0", "--duration", "0.5"]) == 0
    assert (asked[-1].push_after_s, asked.pop().duration_s) == (0.0, 0.5)
    assert cli.main(["demo", "--until-recovered", "--seed", "3", "--max-steps", "7", "--json"]) == 0
    assert asked.pop() == DemoOptions(until_recovered=True, seed=3, max_steps=7, json=True)
    assert cli.main(["demo", "--until-recovered", "--random-steps", "0", "--min-retraining-steps", "5",
                     "--updates-per-step", "2", "--criterion", "explicit", "--real-time"]) == 0
    assert asked.pop() == DemoOptions(until_recovered=True, random_steps=0, min_retraining_steps=5,
                                      updates_per_step=2.0, criterion="explicit", real_time=True)


def test_an_empty_ros_domain_id_is_the_default_as_in_ros(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    unset = _domain_id(DemoOptions())
    assert 100 <= unset < 200
    monkeypatch.setenv("ROS_DOMAIN_ID", "")
    assert _domain_id(DemoOptions()) == unset
    for text, expected in (("0", 0), ("7", 7), ("232", 232)):
        monkeypatch.setenv("ROS_DOMAIN_ID", text)
        assert _domain_id(DemoOptions()) == expected
    assert _domain_id(DemoOptions(domain_id=5)) == 5


@pytest.mark.parametrize("text", ["abc", "-1", "233", "1.5", "٣"])
def test_a_ros_domain_id_that_is_not_one_is_named(text: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", text)
    with pytest.raises(DemoError, match=f"ROS_DOMAIN_ID={text!r} is not a ROS domain id"):
        _domain_id(DemoOptions())


def test_demo_with_a_bad_ros_domain_id_exits_2_before_it_writes_anything(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = subprocess.run([sys.executable, "-m", "sero_ros.cli", "demo", "--out", str(out)],
                            env=dict(os.environ, ROS_DOMAIN_ID="abc"), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.strip() == ("sero: error: ROS_DOMAIN_ID='abc' is not a ROS domain id (an integer "
                                     "from 0 to 232); set another or unset it")
    assert not out.exists()


def test_demo_recovered_without_a_shipped_retrained_policy_names_the_ones_there(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setattr(cli, "shipped_checkpoint",
                        lambda task, retrained=False: tmp_path / f"{task}{'_retrained' * retrained}.safetensors")
    (tmp_path / "hopper_retrained.safetensors").write_bytes(b"")
    with pytest.raises(SystemExit) as caught:
        cli.main(["demo", "--recovered", "--task", "ant"])
    assert caught.value.code == 2
    error = capsys.readouterr().err
    assert "no retrained policy is shipped for ant" in error and "shipped for: hopper" in error, error


def test_the_demo_command_runs_without_loading_torch(tmp_path: Path) -> None:
    """The demo's own process starts the nodes and watches them: torch (seconds to import)
    is for the nodes. Stopped at its first check (a bad ROS_DOMAIN_ID), after the dispatch."""
    code = ("import sys\nfrom sero_ros import cli\n"
            f"assert cli.main(['demo', '--out', {str(tmp_path / 'demo')!r}]) == 2\n"
            "loaded = [name for name in sys.modules if name == 'torch' or name.startswith('torch.')]\n"
            "assert not loaded, loaded[:5]")
    result = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, ROS_DOMAIN_ID="abc"),
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def _options(parser, path: str = "sero"):
    """Every option of every (sub)command, with the command it belongs to."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, command in action.choices.items():
                yield from _options(command, f"{path} {name}")
        elif not isinstance(action, argparse._HelpAction):
            yield path, action


def test_every_option_says_what_it_is_and_its_default() -> None:
    """`sero <command> --help` is what a user reads first: no option without a text, and an
    option whose default is a value names it."""
    silent, no_default = [], []
    for path, action in _options(cli.build_parser()):
        name = f"{path} {'/'.join(action.option_strings) or action.dest}"
        if not action.help:
            silent.append(name)
        elif action.default not in (None, False, argparse.SUPPRESS) and "default" not in action.help:
            no_default.append(name)
    assert not silent, f"options without help: {silent}"
    assert not no_default, f"options whose help does not name the default: {no_default}"
