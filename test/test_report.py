"""`sero report`: tables, figures and the marker blocks of the results page, on small fixtures."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sero_ros.run_dir import parse_run_dir_name
from sero_ros.tools import report
from sero_ros.tools.report import ReportError

HEADER = ("step,eval_return_mean,eval_return_std,episodes,updates,alpha,critic_loss,policy_loss,"
          "steps_per_s,wall_s\n")


def write_csv(path: Path, rows: list[tuple[int, float]], newline: str = "\n") -> Path:
    lines = [HEADER.strip()] + [f"{step},{value},1.0,5,{step},0.1,1.0,-1.0,50.0,{step / 50}" for step, value in rows]
    path.write_bytes((newline.join(lines) + newline).encode())
    return path


def write_eval(path: Path, normal=(1000.0, 20.0), ood=(0.0, 0.0), raw=(-500.0, 2.5), steps=300000,
               method: str = "sac") -> Path:
    path.write_text(json.dumps({
        "checkpoint": "c.safetensors", "task": "half_cheetah", "episodes": 20, "training_steps": steps,
        "method": method,
        "normal": {"mean": normal[0], "std": normal[1], "task_reward_mean": normal[0], "task_reward_std": normal[1]},
        "ood": {"mean": ood[0], "std": ood[1], "task_reward_mean": raw[0], "task_reward_std": raw[1]}}))
    return path


PAGE = """# Results

Hand-written intro that must stay.

<!-- report:training-table -->
old training table
<!-- /report:training-table -->

<!-- report:training-figures -->
<!-- /report:training-figures -->

Prose between blocks.

<!-- report:table1 -->
| stale | row |
<!-- /report:table1 -->

<!-- report:retraining-table -->
<!-- /report:retraining-table -->

<!-- report:retraining-figures -->
<!-- /report:retraining-figures -->

Closing prose.
"""


@pytest.fixture
def docs(tmp_path: Path) -> Path:
    """docs/ with results for HalfCheetah: training, eval, sero over seeds 0-2, sac-zero seed 0."""
    root = tmp_path / "docs"
    results = root / "results"
    results.mkdir(parents=True)
    write_csv(results / "train_half_cheetah_seed0.csv", [(5000, 10.0), (10000, 500.0), (15000, 950.0)])
    write_eval(results / "eval_half_cheetah.json")
    write_csv(results / "retrain_half_cheetah_sero_seed0.csv", [(5000, 0.0), (10000, 400.0), (15000, 900.0)])
    write_csv(results / "retrain_half_cheetah_sero_seed1.csv", [(5000, 100.0), (10000, 950.0), (15000, 800.0)])
    # seed 2 still running: only two evaluations
    write_csv(results / "retrain_half_cheetah_sero_seed2.csv", [(5000, 200.0), (10000, 200.0)])
    write_csv(results / "retrain_half_cheetah_sac-zero_seed0.csv", [(5000, 0.0), (10000, 0.0)])
    (results / "soak_30min.json").write_text("{}")  # not part of the scheme: ignored
    (root / "RESULTS.md").write_text(PAGE)
    return root


def test_aggregate_mean_and_min_max_over_seeds_present(docs: Path) -> None:
    results = report.load_results(docs / "results")
    runs = results.retrain["half_cheetah"]["sero"]
    points = report.aggregate([runs[s] for s in sorted(runs)])
    assert [(p.step, p.seeds) for p in points] == [(5000, 3), (10000, 3), (15000, 2)]
    assert points[0].mean == pytest.approx(100.0) and (points[0].low, points[0].high) == (0.0, 200.0)
    assert points[1].mean == pytest.approx((400 + 950 + 200) / 3)
    assert (points[2].mean, points[2].low, points[2].high) == (850.0, 800.0, 900.0)


def test_retraining_summary_numbers_and_reach_step(docs: Path) -> None:
    results = report.load_results(docs / "results")
    summary = report.retrain_summary(results, "half_cheetah", "sero")
    assert summary.seeds == (0, 1, 2) and summary.last_steps == (15000, 15000, 10000)
    assert summary.final_mean == pytest.approx((900 + 800 + 200) / 3)
    assert (summary.final_low, summary.final_high) == (200.0, 900.0)
    assert summary.best_mean == pytest.approx((900 + 950 + 200) / 3)
    # 90% of the eval JSON's Normal return 1000 is 900: seed 0 at 15k, seed 1 at 10k, seed 2 never
    assert summary.reach == (15000, 10000, None)
    assert summary.back == (10000, 5000, 5000)  # 10 % of 1000
    table = report.retraining_table(results)
    assert "| HalfCheetah | SeRO | 0, 1, 2 | 10k–15k | 633 (200 to 900) | 683 | 10k / 5k / 5k | 900 | 15k / 10k / not reached |" in table
    assert "Normal return of the trained policy: HalfCheetah 1000 (results/eval_half_cheetah.json, 20 episodes)." in table
    assert "| HalfCheetah | SAC-zero | 0 | 10k | 0.0 | 0.0 | not reached | 900 | not reached |" in table
    assert table.index("SeRO |") < table.index("SAC-zero |")


def test_reach_falls_back_to_the_training_curve_without_eval_json(docs: Path) -> None:
    (docs / "results" / "eval_half_cheetah.json").unlink()
    results = report.load_results(docs / "results")
    assert report.reference_return(results, "half_cheetah")[0] == 950.0  # last training evaluation
    assert "| HalfCheetah | SeRO | 0, 1, 2 | 10k–15k | 633 (200 to 900) | 683 | 10k / 5k / 5k | 855 | 15k / 10k / not reached |" \
        in report.retraining_table(results)


def test_table1_from_eval_json_with_the_study_numbers(docs: Path) -> None:
    results = report.load_results(docs / "results")
    table = report.table1(results)
    assert "| HalfCheetah | 300k | 1000 ± 20 | 0.0 ± 0.0 | -500.0 ± 2.5 | 11896 | -635 |  |" in table
    assert "| Ant | not evaluated yet |  |  |  | 5555 | 0.86 |  |" in table


def test_table1_shows_d_u_along_the_episodes_when_the_eval_recorded_it(docs: Path) -> None:
    path = docs / "results" / "eval_half_cheetah.json"
    payload = json.loads(path.read_text())
    payload["normal"]["uncertainty_distance"] = {"median": 0.0839, "p99": 0.2387}
    payload["ood"]["uncertainty_distance"] = {"median": 1.0, "p99": 1.0}
    path.write_text(json.dumps(payload))
    table = report.table1(report.load_results(docs / "results"))
    assert "| -635 | 0.08 (0.24) / 1.00 (1.00) |" in table
    del payload["ood"]["uncertainty_distance"]["p99"]
    path.write_text(json.dumps(payload))
    with pytest.raises(report.ReportError, match="missing key ood.uncertainty_distance.p99"):
        report.load_results(docs / "results")


def test_retrained_policy_beside_the_trained_one_not_in_table1(docs: Path) -> None:
    write_eval(docs / "results" / "eval_half_cheetah_retrained.json", normal=(990.0, 10.0), ood=(900.0, 50.0),
               raw=(880.0, 55.0), method="sero")
    results = report.load_results(docs / "results")
    assert set(results.evals) == set(results.retrained_evals) == {"half_cheetah"}
    table = report.retrained_table(results)
    assert "| HalfCheetah | trained | 300k | 1000 ± 20 | 0.0 ± 0.0 | -500.0 ± 2.5 |" in table
    assert "| HalfCheetah | retrained (SeRO) | 300k | 990 ± 10 | 900 ± 50 | 880 ± 55 |" in table
    assert "retrained" not in report.table1(results)


def test_a_retrained_policy_is_shown_beside_the_policy_it_started_from(docs: Path) -> None:
    # A 1M policy shipped since: the 300k one's eval moved to results/half_cheetah_300k/.
    write_eval(docs / "results" / "eval_half_cheetah_retrained.json", normal=(990.0, 10.0), ood=(900.0, 50.0),
               raw=(880.0, 55.0), method="sero", steps=300000)
    write_eval(docs / "results" / "eval_half_cheetah.json", normal=(3000.0, 30.0), steps=1000000)
    table = report.retrained_table(report.load_results(docs / "results"))
    assert "| HalfCheetah | trained |" not in table           # not the 1M policy: it did not start from it
    (docs / "results" / "half_cheetah_300k").mkdir()
    write_eval(docs / "results" / "half_cheetah_300k" / "eval_half_cheetah.json")
    table = report.retrained_table(report.load_results(docs / "results"))
    assert "| HalfCheetah | trained | 300k | 1000 ± 20 | 0.0 ± 0.0 | -500.0 ± 2.5 |" in table
    assert "3000" not in table


def test_number_formats() -> None:
    assert report.mean_std(report.Stat(8313.52, 114.7)) == "8314 ± 115"
    assert report.mean_std(report.Stat(-527.667, 2.43)) == "-527.7 ± 2.4"
    assert report.mean_std(report.Stat(-0.01, 0.0)) == "0.0 ± 0.0"
    assert [report.kilo(s) for s in (300000, 12500, 5000, 500)] == ["300k", "12.5k", "5k", "500"]


def test_report_rewrites_only_the_blocks_and_is_idempotent(docs: Path) -> None:
    page = docs / "RESULTS.md"
    notes = report.build_report(docs / "results", page)
    text = page.read_text()
    for prose in ("Hand-written intro that must stay.", "Prose between blocks.", "Closing prose."):
        assert prose in text
    assert "old training table" not in text and "| stale | row |" not in text
    assert "| HalfCheetah | 0 | 15k | 950 | 950 at 15k | `results/train_half_cheetah_seed0.csv` |" in text
    assert "![HalfCheetah retraining](media/retrain_half_cheetah.png)" in text
    assert "band: min–max over seeds" in text
    assert any(n.startswith("rewrote") for n in notes)
    media = docs / "media"
    names = sorted(p.name for p in media.iterdir())
    assert names == ["retrain_half_cheetah.csv", "retrain_half_cheetah.png", "retrain_half_cheetah_learner.csv",
                     "retrain_half_cheetah_learner.png", "train_half_cheetah.csv", "train_half_cheetah.png"]
    assert "![HalfCheetah learner](media/retrain_half_cheetah_learner.png)" in text
    for png in media.glob("*.png"):
        data = png.read_bytes()
        assert data.startswith(b"\x89PNG") and 5_000 < len(data) < 150_000
        assert b"Matplotlib" not in data  # no Software entry
    before = {p: p.read_bytes() for p in [page, *media.iterdir()]}
    notes = report.build_report(docs / "results", page)
    assert any(n.startswith("unchanged") for n in notes)
    assert {p: p.read_bytes() for p in [page, *media.iterdir()]} == before
    curve = (media / "retrain_half_cheetah.csv").read_text().splitlines()
    assert curve[0] == "series,step,seeds,mean,min,max"
    assert "sero,15000,2,850.000,800.000,900.000" in curve


def test_rewrite_blocks_reports_missing_and_rejects_bad_markers() -> None:
    text, missing = report.rewrite_blocks("a\n<!-- report:x -->\nold\n<!-- /report:x -->\nb\n", {"x": "new", "y": "-"})
    assert text == "a\n<!-- report:x -->\nnew\n<!-- /report:x -->\nb\n" and missing == ["y"]
    with pytest.raises(ReportError, match="line 1: unknown block report:z"):
        report.rewrite_blocks("<!-- report:z -->\n<!-- /report:z -->", {"x": ""})
    with pytest.raises(ReportError, match="report:x is never closed"):
        report.rewrite_blocks("<!-- report:x -->\n", {"x": ""})
    with pytest.raises(ReportError, match="line 2: <!-- /report:y --> closes no open block"):
        report.rewrite_blocks("<!-- report:x -->\n<!-- /report:y -->", {"x": "", "y": ""})


@pytest.mark.parametrize("content, problem", [
    ("", "empty file"),
    ("step,return\n5000,1\n", "header lacks column(s) eval_return_mean"),
    (HEADER, "no evaluation rows"),
    (HEADER + "5000,abc,1,5,1,1,1,1,1,1\n", "line 2: eval_return_mean 'abc' is not a number"),
    (HEADER + "5000,1,1,5,1,1,1,1,1,1\nfive,1,1,5,1,1,1,1,1,1\n", "line 3: step 'five' is not an integer"),
    (HEADER + "5000,1,1\n", "line 2: wrong number of fields"),
])
def test_malformed_csv_names_file_and_problem(docs: Path, content: str, problem: str) -> None:
    bad = docs / "results" / "retrain_half_cheetah_sero_seed0.csv"
    bad.write_text(content)
    with pytest.raises(ReportError) as error:
        report.build_report(docs / "results", docs / "RESULTS.md")
    assert str(bad) in str(error.value) and problem in str(error.value)
    assert (docs / "RESULTS.md").read_text() == PAGE  # nothing written


def test_missing_inputs_and_bad_names(tmp_path: Path, docs: Path) -> None:
    with pytest.raises(ReportError, match="results directory .*nowhere does not exist"):
        report.build_report(tmp_path / "nowhere", docs / "RESULTS.md")
    with pytest.raises(ReportError, match="results page .*MISSING.md does not exist"):
        report.build_report(docs / "results", docs / "MISSING.md")
    (docs / "results" / "eval_hopper.json").write_text('{"episodes": 5, "normal": {"mean": 1}}')
    with pytest.raises(ReportError, match="eval_hopper.json: missing key normal.std"):
        report.load_results(docs / "results")
    (docs / "results" / "eval_hopper.json").unlink()
    (docs / "results" / "retrain_half_cheetah.csv").write_text(HEADER)
    with pytest.raises(ReportError, match="retrain_half_cheetah.csv: name does not follow the scheme"):
        report.load_results(docs / "results")


def test_duplicate_steps_of_a_resumed_run_keep_the_last(tmp_path: Path) -> None:
    curve = report.read_curve(write_csv(tmp_path / "p.csv", [(5000, 1.0), (10000, 2.0), (10000, 3.0)], "\r\n"))
    assert curve.steps == (5000, 10000) and curve.returns == (1.0, 3.0) and curve.episodes == 5


def _final(run: Path, training_steps: int = 0, updates: int = 100, task: str | None = None, **extra) -> None:
    """A run's final checkpoint with only a header, of the run its directory's name says
    unless ``task`` or ``extra`` say otherwise: what collect reads of it."""
    from sero_ros.core.checkpoint import CheckpointHeader, save_checkpoint

    task_named, method, seed = parse_run_dir_name(run.name)
    run.mkdir(parents=True, exist_ok=True)
    save_checkpoint(run / "final.safetensors", CheckpointHeader(
        task=task or task_named, obs_size=11, action_size=3, hidden_size=8, dropout_p=0.1, mc_samples=2,
        training_steps=training_steps, updates=updates, method=report.RUN_METHODS.get(method, "sac"),
        extra={"seed": seed, **extra}), {})


def test_collect_copies_finished_runs_under_the_scheme(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    _final(runs / "half_cheetah-sac-seed0")
    write_csv(runs / "half_cheetah-sac-seed0" / "progress.csv", [(5000, 1.0)], "\r\n")
    running = runs / "hopper-sac-zero-seed2"
    running.mkdir()
    (running / "progress.csv").write_bytes((HEADER + "5000,7,1,5,1,1,1,1,1,1\n10000,8").encode())
    (runs / "ant-sero-seed0").mkdir()
    (runs / "ant-sero-seed0" / "progress.csv").write_text(HEADER)  # no evaluation yet
    (runs / "demo-half_cheetah-x").mkdir()  # not a run of the scheme
    results = tmp_path / "results"
    notes = report.collect(runs, results)
    assert sorted(p.name for p in results.iterdir()) == ["train_half_cheetah_seed0.csv"]
    assert (results / "train_half_cheetah_seed0.csv").read_bytes() == \
        (runs / "half_cheetah-sac-seed0" / "progress.csv").read_bytes()
    assert f"skipped {running} (step 5,000): in progress (collected once it finishes)" in notes
    assert any("(finished, step 5,000)" in n for n in notes)
    assert any(n.startswith("skipped") and "ant-sero-seed0: no evaluation yet" in n for n in notes)
    assert all(n.startswith(("unchanged", "skipped")) for n in report.collect(runs, results))
    # Its partial last line left out, once it finishes.
    _final(running)
    report.collect(runs, results)
    assert (results / "retrain_hopper_sac-zero_seed2.csv").read_text() == HEADER + "5000,7,1,5,1,1,1,1,1,1\n"
    with pytest.raises(ReportError, match="runs directory .*absent does not exist"):
        report.collect(tmp_path / "absent", results)


def test_collect_leaves_a_run_continued_past_its_final_checkpoint(tmp_path: Path) -> None:
    """A 200k run asked for 1M goes on in its directory, its 200k final still there: in progress."""
    run = tmp_path / "runs" / "hopper-sero-seed0"
    _final(run, run_step=10000)
    write_csv(run / "progress.csv", [(5000, 1.0), (10000, 2.0), (15000, 3.0)])
    notes = report.collect(tmp_path / "runs", tmp_path / "results")
    assert notes == [f"skipped {run} (step 15,000): in progress (collected once it finishes)"]


def test_collect_keeps_a_longer_log(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "ant-sac-seed0"
    _final(run)
    results = tmp_path / "results"
    results.mkdir()
    shipped = write_csv(results / "train_ant_seed0.csv", [(5000, 1.0), (10000, 2.0), (15000, 3.0)], "\n")
    before = shipped.read_bytes()
    write_csv(run / "progress.csv", [(5000, 4.0), (10000, 5.0)], "\n")
    notes = report.collect(tmp_path / "runs", results)
    assert shipped.read_bytes() == before
    assert notes == [f"skipped {run} (step 10,000): {shipped} reaches further (step 15,000); remove it to replace it"]
    write_csv(run / "progress.csv", [(5000, 4.0), (10000, 5.0), (15000, 6.0)], "\n")
    assert report.collect(tmp_path / "runs", results)[0].startswith("copied")
    assert shipped.read_bytes() == (run / "progress.csv").read_bytes()


def test_collect_leaves_runs_from_another_policy_and_diverged_runs(tmp_path: Path) -> None:
    results = tmp_path / "results"
    results.mkdir()
    evaluation = {"training_steps": 1000000, "episodes": 20, "normal": {"mean": 2.0, "std": 0.1},
                  "ood": {"mean": 0.0, "std": 0.0, "task_reward_mean": 1.0, "task_reward_std": 0.0}}
    (results / "eval_hopper.json").write_text(json.dumps(evaluation))
    old = tmp_path / "runs" / "hopper-sero-seed0"
    _final(old, training_steps=300000)
    write_csv(old / "progress.csv", [(5000, 1.0)])
    diverged = tmp_path / "runs" / "hopper-sero-seed1"
    _final(diverged, training_steps=1000000)
    write_csv(diverged / "progress.csv", [(5000, 1.0), (10000, math.nan)])
    notes = report.collect(tmp_path / "runs", results)
    assert notes == [f"skipped {old} (step 5,000): it retrained a 300k-step policy, eval_hopper.json evaluates "
                     "the 1000k-step one",
                     f"skipped {diverged} (step 10,000): eval_return_mean 'nan' at step 10000 (diverged?)"]
    assert sorted(p.name for p in results.iterdir()) == ["eval_hopper.json"]
    (results / "retrain_hopper_sero_seed0.csv.tmp").write_text("cut off")   # a write cut off: not a result
    report.load_results(results)


def test_collect_leaves_a_run_its_directory_name_misnames(tmp_path: Path) -> None:
    """A Hopper run in a directory named cheetah-... or walker2d-... is not filed under that name."""
    runs, results = tmp_path / "runs", tmp_path / "results"
    named_so = {"cheetah-sac-seed0": {}, "hopper-foo-seed0": {}, "walker2d-sac-seed0": {"task": "hopper"},
                "hopper-sac-seed1": {"seed": 0}, "hopper-sero-bf16-seed0": {}, "hopper-sac-seed2": {}}
    for name, recorded in named_so.items():
        _final(runs / name, **({"task": "hopper"} if name.startswith(("cheetah", "hopper-foo")) else recorded))
        write_csv(runs / name / "progress.csv", [(5000, 1.0)])
    notes = report.collect(runs, results)
    known = ("known tasks: half_cheetah, hopper, walker2d, ant, walker2d_study; methods: sac, sero, sero-oc, "
             "sac-zero, sac-env, sero-aux, sero-upc, sero-bf16")
    assert notes == [
        f"skipped {runs / 'cheetah-sac-seed0'}: its name says task 'cheetah', method 'sac'; {known}",
        f"skipped {runs / 'hopper-foo-seed0'}: its name says task 'hopper', method 'foo'; {known}",
        f"skipped {runs / 'hopper-sac-seed1'} (step 5,000): its final.safetensors is of another run (seed 0) than "
        "its name says (task 'hopper', method 'sac', seed 1); rename the directory",
        f"copied {runs / 'hopper-sac-seed2' / 'progress.csv'} -> {results / 'train_hopper_seed2.csv'} (finished, step 5,000)",
        f"copied {runs / 'hopper-sero-bf16-seed0' / 'progress.csv'} -> {results / 'retrain_hopper_sero-bf16_seed0.csv'} "
        "(finished, step 5,000)",
        f"skipped {runs / 'walker2d-sac-seed0'} (step 5,000): its final.safetensors is of another run (task 'hopper') "
        "than its name says (task 'walker2d', method 'sac', seed 0); rename the directory"]
    assert sorted(p.name for p in results.iterdir()) == ["retrain_hopper_sero-bf16_seed0.csv", "train_hopper_seed2.csv"]


def test_collect_skips_a_malformed_log_naming_the_file_and_goes_on(tmp_path: Path) -> None:
    runs, results = tmp_path / "runs", tmp_path / "results"
    for name in ("hopper-sac-seed0", "hopper-sac-seed1", "hopper-sac-seed2"):
        _final(runs / name)
    (runs / "hopper-sac-seed0" / "progress.csv").write_bytes(HEADER.encode() + b"5000,1.0,1,5,1,1,1,1,1,\xff\n")
    write_csv(runs / "hopper-sac-seed1" / "progress.csv", [(5000, 1.0)])
    with (runs / "hopper-sac-seed1" / "progress.csv").open("a") as log:
        log.write("abc,2.0,1,5,1,1,1,1,1,1\n")
    write_csv(runs / "hopper-sac-seed2" / "progress.csv", [(5000, 1.0)])
    notes = report.collect(runs, results)
    assert notes[:2] == [
        f"skipped {runs / 'hopper-sac-seed0'}: {runs / 'hopper-sac-seed0' / 'progress.csv'}: not UTF-8 text (byte {len(HEADER) + 23})",
        f"skipped {runs / 'hopper-sac-seed1'}: {runs / 'hopper-sac-seed1' / 'progress.csv'}, line 3: step 'abc' is not an integer"]
    assert notes[2].startswith("copied") and sorted(p.name for p in results.iterdir()) == ["train_hopper_seed2.csv"]
    (results / "train_hopper_seed2.csv").write_bytes(b"\xff" + HEADER.encode())
    with pytest.raises(ReportError, match=r"train_hopper_seed2.csv: not UTF-8 text \(byte 0\)"):
        report.read_curve(results / "train_hopper_seed2.csv")


def test_cli_report(docs: Path, capsys) -> None:
    from sero_ros.cli import main

    assert main(["report", "--results", str(docs / "results"), "--doc", str(docs / "RESULTS.md")]) == 0
    assert "rewrote" in capsys.readouterr().out
    assert main(["report", "--results", str(docs / "nope"), "--doc", str(docs / "RESULTS.md")]) == 2
    assert "sero: error: results directory" in capsys.readouterr().err
    # A page the report cannot rebuild is refused before --collect copies anything.
    runs = docs / "runs"
    _final(runs / "hopper-sac-seed0")
    write_csv(runs / "hopper-sac-seed0" / "progress.csv", [(5000, 1.0)])
    before = sorted(p.name for p in (docs / "results").iterdir())
    assert main(["report", "--collect", str(runs), "--results", str(docs / "results"),
                 "--doc", str(docs / "MISSING.md")]) == 2
    assert "results page" in capsys.readouterr().err
    assert sorted(p.name for p in (docs / "results").iterdir()) == before


def test_a_page_with_none_of_the_blocks_is_refused_before_anything_is_written(docs: Path, capsys) -> None:
    from sero_ros.cli import main

    page = docs / "other" / "page.md"
    page.parent.mkdir()
    page.write_text("# Notes\n\nNo report blocks here.\n")
    assert main(["report", "--results", str(docs / "results"), "--doc", str(page)]) == 2
    assert capsys.readouterr().err.startswith(f"sero: error: results page {page} has none of the report's blocks")
    assert sorted(p.name for p in page.parent.iterdir()) == ["page.md"]       # no media/ beside it
    page.write_bytes(b"<!-- report:table1 -->\xff")
    assert main(["report", "--results", str(docs / "results"), "--doc", str(page)]) == 2
    assert capsys.readouterr().err == f"sero: error: results page {page}: not UTF-8 text (byte 22)\n"


def test_the_committed_results_page_is_what_the_committed_data_gives(tmp_path: Path) -> None:
    """docs/RESULTS.md's generated tables come from docs/results as committed (issue 4:
    `sero report` rebuilds them), so a collect without a rebuild, or a hand edit inside a
    marker, shows here."""
    import shutil

    committed = Path(__file__).resolve().parent.parent / "docs"
    copy = Path(shutil.copytree(committed, tmp_path / "docs", ignore=shutil.ignore_patterns("*.png", "*.gif")))
    for plotted in (copy / "media").glob("*.csv"):
        plotted.unlink()
    report.build_report(copy / "results", copy / "RESULTS.md")
    assert (copy / "RESULTS.md").read_text() == (committed / "RESULTS.md").read_text()
    rebuilt = sorted((copy / "media").glob("*.csv"))      # the numbers behind each figure
    assert [p.name for p in rebuilt] == sorted(p.name for p in (committed / "media").glob("*.csv"))
    for plotted in rebuilt:
        assert plotted.read_text() == (committed / "media" / plotted.name).read_text(), plotted.name


def test_detection_table_from_calibrate_json(docs: Path) -> None:
    calibration = {"task": "hopper", "training_steps": 300000, "auroc": 0.99876, "false_switches_per_hour": 0.0,
                   "normal_hours": 1.0, "pushes": 50, "pushes_detected": 49, "detection_delay_median_s": 0.048,
                   "detection_delay_max_s": 0.4, "targets_met": False,
                   "settings": {"threshold": 0.9, "confirm_states": 4, "smoothing_states": 2, "hysteresis": 0.05}}
    (docs / "results" / "calibrate_hopper.json").write_text(json.dumps(calibration))
    table = report.detection_table(report.load_results(docs / "results"))
    assert ("| Hopper | 300k | 0.9988 | 0.9 / 4 / 2 / 0.05 | 0.00 in 1.00 h | 49 of 50 | 0.048 / 0.400 | no | "
            "not measured |") in table   # a calibration from before --falls
    assert "| Ant | not calibrated yet |" in table
    (docs / "results" / "calibrate_hopper.json").write_text(json.dumps({**calibration, "falls": 50, "falls_detected": 7}))
    table = report.detection_table(report.load_results(docs / "results"))
    assert "| 0.048 / 0.400 | no | 7 of 50 |" in table
    del calibration["auroc"]
    (docs / "results" / "calibrate_hopper.json").write_text(json.dumps(calibration))
    with pytest.raises(report.ReportError, match="calibrate_hopper.json: lacks auroc"):
        report.load_results(docs / "results")


def test_online_recovery_table_beside_the_offline_run_of_the_same_settings(docs: Path) -> None:
    results = docs / "results"
    summary = {"task": "half_cheetah", "recovered": True, "steps_to_detect": 5, "steps_to_in_distribution": 61000,
               "steps_to_task": 61300, "final_task_return": 960.0, "normal_return": 1010.0, "wall_s": 1800.0,
               "steps_since_push": 62300, "switch_backs_not_kept": 1,
               "settings": {"training_steps": 300000, "random_steps": 10000, "updates_per_step": 1.0,
                            "lockstep": True, "seed": 0}, "offline_run": "online_offline_half_cheetah_sero-oc_seed0.csv"}
    (results / "online_recovery_half_cheetah.json").write_text(json.dumps(summary))
    write_csv(results / "online_offline_half_cheetah_sero-oc_seed0.csv", [(5000, 10.0), (40000, 905.0), (60000, 950.0)])
    stuck = {**summary, "recovered": False, "steps_to_task": None, "final_task_return": None, "offline_run": None,
             "steps_since_push": 181005,
             "settings": {**summary["settings"], "lockstep": False, "rate_hz": 20.0, "updates_per_step": 2.0,
                          "min_retraining_steps": 5000, "seed": 1, "in_distribution_exit_s": 2.0}}
    (results / "online_recovery_half_cheetah_realtime_u2.json").write_text(json.dumps(stuck))
    table = report.online_recovery_table(report.load_results(results))
    lines = table.splitlines()
    # Lock-step first; offline judged by the online run's bar, 90 % of its Normal return 1010
    # (909: at 60k), not by the shipped policy's eval JSON (1000, so 900: at 40k).
    assert lines[2] == ("| HalfCheetah | lock-step, 1 update/step | 0 | 300k | 10,000 | yes | 5 | 61,000 | 61,300 | 1 | "
                        "960 of 1010 | 62,300 | 30 min | 60,000 |")
    assert lines[3].startswith("| HalfCheetah | real time, 20.0 Hz, retraining >= 5,000 steps, to task after 2 s in "
                               "distribution, 2 update/step | 1 | "
                               "300k | 10,000 | no | 5 | 61,000 | not reached | 1 | none | 181,005 |")
    del stuck["steps_to_task"]
    (results / "online_recovery_half_cheetah_realtime_u2.json").write_text(json.dumps(stuck))
    with pytest.raises(report.ReportError, match="realtime_u2.json: lacks steps_to_task"):
        report.load_results(results)
    (results / "online_recovery_half_cheetah_realtime_u2.json").unlink()
    summary["offline_run"] = "missing.csv"
    (results / "online_recovery_half_cheetah.json").write_text(json.dumps(summary))
    with pytest.raises(report.ReportError, match="offline run .*missing.csv does not exist"):
        report.online_recovery_table(report.load_results(results))


def _grid(results: Path, task: str, curves: dict[str, list[list[float]]]) -> None:
    """Retraining runs of ``task``: per method, one list of returns per seed, evaluated every 5k."""
    for method, seeds in curves.items():
        for seed, returns in enumerate(seeds):
            write_csv(results / f"retrain_{task}_{method}_seed{seed}.csv",
                      [(5000 * (i + 1), r) for i, r in enumerate(returns)])


def test_findings_judged_on_a_common_horizon(docs: Path) -> None:
    """The study's four findings on hand-made curves (Normal 1000: 10 % is 100, 90 % is 900,
    evaluations every 5k, judged within 20k)."""
    results = docs / "results"
    for old in results.glob("retrain_*.csv"):
        old.unlink()
    _grid(results, "half_cheetah", {
        "sac-env": [[0, 0, 50, 0]],                                  # never at 100: stuck
        "sac-zero": [[0, 0, 0, 0], [0, 200, 800, 850], [0, 0, 0, 0]],  # back, never at 900: fails
        "sero": [[0, 500, 900, 950], [0, 0, 950, 990], [0, 0, 0, 0]],  # 900 at 15k, 15k, never
        "sero-oc": [[0, 100, 400, 920, 990]],                         # 900 at 20k: inside 15k..never
    })
    found = {f.claim: f for f in report.findings(report.load_results(results), "half_cheetah", min_steps=20000)}
    stuck = found["SAC-env stays stuck (never back in distribution)"]
    assert stuck.verdict == "reproduced" and stuck.evidence.startswith("1 of 1 seeds never at 10% within 20k")
    fails = found["SAC-zero fails to recover"]
    assert fails.verdict == "reproduced" and "3 of 3 seeds never at 90% within 20k" in fails.evidence
    sero = found["SeRO recovers and restores the training return"]
    assert sero.verdict == "reproduced" and "2 of 3 seeds at 90% within 20k (first at it: 15k / 15k / never)" in sero.evidence
    # SeRO+OC ran 25k but is judged within SeRO's 20k, where it reached 900 at 20k
    oc = found["SeRO+OC matches SeRO"]
    assert oc.verdict == "reproduced" and "SeRO+OC 20k" in oc.evidence

    # A SAC-env seed that came back, a SAC-zero seed that recovered, SeRO on one seed of
    # three (15k), and SeRO+OC at 10k: faster than SeRO's range (15k to never)
    _grid(results, "half_cheetah", {"sac-env": [[0, 150, 0, 0]], "sac-zero": [[0, 0, 0, 0], [0, 900, 950, 950]],
                                    "sero": [[0, 0, 0, 0], [0, 0, 950, 990], [0, 0, 0, 0]],
                                    "sero-oc": [[0, 950, 950, 950]]})
    found = {f.claim: f for f in report.findings(report.load_results(results), "half_cheetah", min_steps=20000)}
    assert [f.verdict for f in found.values()] == ["not reproduced"] * 4
    assert "(inside SeRO's seed range: no)" in found["SeRO+OC matches SeRO"].evidence
    # SeRO with fewer seeds than the grid's three: open while the seeds to come can decide it
    for sero, verdict in [([[0, 0, 0, 0]], "open: 1 of the grid's 3 SeRO seeds run"),
                          ([[0, 950, 950, 950]], "open: 1 of the grid's 3 SeRO seeds run"),
                          ([[0, 0, 0, 0]] * 2, "not reproduced"),
                          ([[0, 950, 950, 950]] * 2, "reproduced")]:
        for old in results.glob("retrain_half_cheetah_sero_seed*.csv"):
            old.unlink()
        _grid(results, "half_cheetah", {"sero": sero})
        found = {f.claim: f for f in report.findings(report.load_results(results), "half_cheetah", min_steps=20000)}
        assert found["SeRO recovers and restores the training return"].verdict == verdict, sero
    # neither recovers: nothing to match
    _grid(results, "half_cheetah", {"sero": [[0, 0, 0, 0]] * 3, "sero-oc": [[0, 0, 0, 0]]})
    found = {f.claim: f for f in report.findings(report.load_results(results), "half_cheetah", min_steps=20000)}
    assert found["SeRO+OC matches SeRO"].verdict == "not shown: neither recovered"


def test_findings_wait_for_the_grids_seeds_that_could_still_decide_them(docs: Path) -> None:
    """SeRO+OC at 20k against one SeRO seed that never got there: a SeRO seed still to run
    may widen SeRO's range over it, so the finding is open; inside the range it is decided.
    SAC-zero failing on the seeds run so far waits for the grid's third; one that recovered
    decides it."""
    results = docs / "results"

    def judged(curves: dict[str, list[list[float]]], task: str = "half_cheetah") -> dict[str, str]:
        for old in results.glob("retrain_*.csv"):
            old.unlink()
        _grid(results, task, curves)
        return {f.claim: f.verdict for f in report.findings(report.load_results(results), task, min_steps=20000)}

    oc = [[0, 100, 400, 920]]   # 900 at 20k
    matches = "SeRO+OC matches SeRO"
    assert judged({"sero": [[0, 0, 0, 0]], "sero-oc": oc})[matches] == "open: 1 of the grid's 3 SeRO seeds run"
    assert judged({"sero": [[0, 0, 0, 0]] * 3, "sero-oc": oc})[matches] == "not reproduced"
    assert judged({"sero": [[0, 0, 0, 0], [0, 950, 950, 950]], "sero-oc": oc})[matches] == "reproduced"
    fails = "SAC-zero fails to recover"
    assert judged({"sac-zero": [[0, 0, 0, 0]] * 2})[fails] == "open: 2 of the grid's 3 SAC-zero seeds run"
    assert judged({"sac-zero": [[0, 0, 0, 0], [0, 950, 950, 950]]})[fails] == "not reproduced"
    # slower: SeRO 10k and 15k, a third anywhere: its median 10k to 15k
    write_eval(results / "eval_hopper.json")
    slower = "SAC-zero recovers slower than SeRO"
    sero = [[0, 950, 950, 950], [0, 0, 950, 950]]
    assert judged({"sero": sero, "sac-zero": [[0, 0, 0, 950]] * 2}, "hopper")[slower] == "reproduced"  # 20k at least
    assert judged({"sero": sero, "sac-zero": [[0, 950, 950, 950]] * 2}, "hopper")[slower] == "not reproduced"
    assert judged({"sero": sero, "sac-zero": [[0, 0, 950, 950]] * 2}, "hopper")[slower] == (
        "open: 2 of the grid's 3 SeRO seeds run, 2 of the grid's 3 SAC-zero seeds run")   # 15k: either way
    # SeRO's median is never: whatever SAC-zero's seeds still to run do, none is slower
    assert judged({"sero": [[0, 0, 0, 0]] * 3, "sac-zero": [[0, 0, 0, 0]]}, "hopper")[slower] == (
        "not shown: SeRO did not recover")
    assert judged({"sero": [[0, 0, 0, 0]] * 2, "sac-zero": [[0, 0, 0, 0]]}, "hopper")[slower] == (
        "not shown: SeRO did not recover")   # two of SeRO's three never: its median is never
    assert judged({"sero": [[0, 0, 0, 0]], "sac-zero": [[0, 0, 0, 0]]}, "hopper")[slower] == (
        "open: 1 of the grid's 3 SeRO seeds run, 1 of the grid's 3 SAC-zero seeds run")
    assert judged({"sero": [[0, 0, 0, 0]] * 2, "sac-zero": [[0, 950, 950, 950]] * 2}, "hopper")[slower] == (
        "not reproduced")   # SAC-zero's median is 10k whatever its third seed does: faster
    assert judged({"sero": [[0, 0, 0, 0]] * 3, "sac-zero": [[0, 0, 0, 0]] * 2}, "hopper")[slower] == (
        "not shown: neither recovered")   # two of three never: SAC-zero's median is never too
    assert judged({"sero": [[0, 0, 0, 0]] * 3, "sac-zero": [[0, 0, 0, 0]] * 3}, "hopper")[slower] == (
        "not shown: neither recovered")


def test_findings_open_until_the_runs_are_long_enough_and_slower_elsewhere(docs: Path) -> None:
    results = docs / "results"
    _grid(results, "hopper", {"sero": [[0, 950, 950, 950], [0, 0, 950, 950]],   # 90 % at 10k and 15k
                              "sac-zero": [[0, 0, 0, 950], [0, 0, 950, 950]]})  # at 20k and 15k
    write_eval(results / "eval_hopper.json")
    loaded = report.load_results(results)
    found = {f.claim: f for f in report.findings(loaded, "hopper", min_steps=20000)}
    slower = found["SAC-zero recovers slower than SeRO"]
    # medians over the two seeds run: SAC-zero (15k + 20k) / 2, SeRO (10k + 15k) / 2; the
    # grid's third seeds could still put both at 15k
    assert "SAC-zero 17.5k" in slower.evidence and "SeRO 12.5k" in slower.evidence
    assert slower.verdict.startswith("open: 2 of the grid's 3 SeRO seeds run")
    assert found["SAC-env stays stuck (never back in distribution)"].verdict == "open: no SAC-env run yet"
    _grid(results, "hopper", {"sac-zero": [[0, 0, 0, 0]] * 3, "sero": [[0, 0, 0, 0]] * 3})
    neither = report.findings(report.load_results(results), "hopper", min_steps=20000)
    assert [f.verdict for f in neither if f.claim.startswith("SAC-zero")] == ["not shown: neither recovered"]
    assert found["SeRO+OC matches SeRO"].verdict == "open: no SeRO+OC run yet"
    # with the grid's horizon (200k) these 20k runs are too short to judge
    table = report.findings_table(loaded)
    assert "| Hopper | SeRO recovers and restores the training return | shortest run at 20k | open: runs shorter than 200k |" in table
    assert table.index("| HalfCheetah |") < table.index("| Hopper |")


def test_learner_columns_beside_the_returns(tmp_path: Path) -> None:
    """alpha, critic loss, Q at the spawn and the share of OOD states with d^u < 1 as logged;
    empty cells (nan) are left out of the mean over seeds."""
    header = "step,eval_return_mean,alpha,critic_loss,q_at_spawn,ood_share_below_1\n"
    (tmp_path / "a.csv").write_text(header + "5000,0,0.5,10,-3,0.0\n10000,1,0.25,,-2,0.5\n")
    (tmp_path / "b.csv").write_text(header + "5000,0,0.3,20,-1,\n10000,1,0.35,4,0,0.25\n")
    curves = [report.read_curve(tmp_path / n) for n in ("a.csv", "b.csv")]
    assert curves[0].learner["alpha"] == (0.5, 0.25) and math.isnan(curves[0].learner["critic_loss"][1])
    loss = report.aggregate_learner(curves, "critic_loss")
    assert [(p.step, p.seeds, p.mean) for p in loss] == [(5000, 2, 15.0), (10000, 1, 4.0)]
    share = report.aggregate_learner(curves, "ood_share_below_1")
    assert [(p.step, p.seeds, p.low, p.high) for p in share] == [(5000, 1, 0.0, 0.0), (10000, 2, 0.25, 0.5)]
    assert report.aggregate_learner([report.read_curve(write_csv(tmp_path / "c.csv", [(5000, 1.0)]))],
                                    "q_at_spawn") == []  # not a column of that file
    (tmp_path / "d.csv").write_text(header + "5000,0,0.5,lots,-3,0.0\n")
    with pytest.raises(ReportError, match="d.csv, line 2: critic_loss 'lots' is not a number"):
        report.read_curve(tmp_path / "d.csv")
