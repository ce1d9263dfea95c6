"""The ``sero`` command: the study's training and retraining phases offline, evaluation, benchmarks."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path

# Offscreen MuJoCo rendering (sero render); MuJoCo reads this when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from sero_ros.core.methods import (BATCH_SIZE, CRITERIA, DIVERGENCES, DROPOUT_P, HIDDEN_SIZE, MC_SAMPLES,
                                   MC_SAMPLES_MAX, RECOVERED_FRACTION, RETRAIN_METHODS)
from sero_ros.resources import LEARNER_PLACES, MAX_ROS_DOMAIN_ID, checkpoint_or_shipped, shipped_checkpoint
from sero_ros.tasks import TASK_NAMES, VARIANTS


def _in_range(kind: type, check: Callable[[float], bool], rule: str) -> Callable[[str], float]:
    """An argparse type: ``kind(text)``, refused unless ``check`` passes ("must be <rule>")."""
    def parse(text: str):
        value = kind(text)
        if not check(value):
            raise argparse.ArgumentTypeError(f"must be {rule}, got {value}")
        return value
    parse.__name__ = kind.__name__  # argparse's "invalid int value: 'x'" names it
    return parse


_positive_int = _in_range(int, lambda v: v >= 1, ">= 1")
_non_negative_int = _in_range(int, lambda v: v >= 0, ">= 0")
_seed = _in_range(int, lambda v: 0 <= v < 2 ** 32, "in [0, 2^32)")
_node_seed = _in_range(int, lambda v: 0 <= v < 2 ** 31, "in [0, 2^31)")
_mc_samples = _in_range(int, lambda v: 2 <= v <= MC_SAMPLES_MAX,
                        f">= 2 (a variance needs two samples) and <= {MC_SAMPLES_MAX} (the nodes' mc_samples range)")
_domain_id = _in_range(int, lambda v: 0 <= v <= MAX_ROS_DOMAIN_ID, f"a ROS domain id in [0, {MAX_ROS_DOMAIN_ID}]")
_positive_float = _in_range(float, lambda v: math.isfinite(v) and v > 0, "finite and > 0")
_non_negative_float = _in_range(float, lambda v: math.isfinite(v) and v >= 0, "finite and >= 0")
_dropout = _in_range(float, lambda v: 0 < v < 1, "in (0, 1): d^u is the variance over dropout masks, "
                                                "so without dropout it never flags a state")


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, choices=TASK_NAMES, help="the robot")
    parser.add_argument("--seed", type=_seed, default=0, help="seed of the env, the networks and the run (default 0)")
    parser.add_argument("--threads", type=_positive_int, default=None,
                        help="torch CPU threads (default: torch's choice)")


def _add_run_options(parser: argparse.ArgumentParser, steps: int, random_steps: int) -> None:
    parser.add_argument("--steps", type=_positive_int, default=steps, help=f"environment steps (default {steps})")
    parser.add_argument("--out", type=Path, default=None,
                        help="run directory (default runs/<task>-<method>-seed<seed>); "
                             "a resume file there is continued")
    parser.add_argument("--eval-every", type=_positive_int, default=5000,
                        help="steps between evaluations, a row of progress.csv each (default 5000)")
    parser.add_argument("--eval-episodes", type=_positive_int, default=5,
                        help="deterministic episodes per evaluation (default 5)")
    parser.add_argument("--save-every", type=_positive_int, default=50_000,
                        help="steps between resume files (default 50000)")
    parser.add_argument("--random-steps", type=_non_negative_int, default=random_steps,
                        help=f"uniform random actions before the policy acts (default {random_steps})")
    parser.add_argument("--replay", type=_positive_int, default=1_000_000,
                        help="replay capacity in transitions (default 1000000)")
    parser.add_argument("--batch-size", type=_positive_int, default=BATCH_SIZE, help=f"minibatch size (default {BATCH_SIZE})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--bf16", action="store_true",
                        help="the learner's hidden-layer products in bfloat16 (output layers stay float32); "
                             "faster on CPUs with bf16 instructions")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sero", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="training phase: SAC on the Normal task, records sigma_max")
    _add_common(train)
    _add_run_options(train, steps=1_000_000, random_steps=10_000)
    train.add_argument("--hidden", type=_positive_int, default=HIDDEN_SIZE, help=f"hidden layer width (default {HIDDEN_SIZE})")
    train.add_argument("--dropout", type=_dropout, default=DROPOUT_P,
                       help=f"dropout p, in (0, 1): d^u needs it (default {DROPOUT_P})")
    train.add_argument("--mc-samples", type=_mc_samples, default=MC_SAMPLES,
                       help=f"MC-dropout samples of d^u (>= 2, and at most {MC_SAMPLES_MAX}, the nodes' mc_samples range; "
                            f"default {MC_SAMPLES})")

    retrain = commands.add_parser("retrain", help="retraining phase on the OOD task from a trained checkpoint")
    _add_common(retrain)
    _add_run_options(retrain, steps=200_000, random_steps=10_000)
    retrain.add_argument("--method", choices=RETRAIN_METHODS, default="sero",
                         help="the study's method or ablation (default sero; docs/METHOD.md)")
    retrain.add_argument("--checkpoint", type=Path, default=None,
                         help="trained policy (default: the shipped checkpoints/<task>.safetensors)")
    retrain.add_argument("--divergence", choices=DIVERGENCES, default="sampled",
                         help="UPC divergence: the study code's -log pi(a_org|s) (default) or KL(pi||pi_org)")
    retrain.add_argument("--keep-learner-state", action="store_true",
                         help="keep the trained critic, target critic, alpha and optimiser state (default: "
                              "only the actor carries over, as in the study)")

    evaluate = commands.add_parser("eval", help="mean and std of the return on Normal and OOD")
    _add_common(evaluate)
    evaluate.add_argument("--checkpoint", type=Path, default=None,
                          help="policy (default: the shipped checkpoints/<task>.safetensors)")
    evaluate.add_argument("--episodes", type=_positive_int, default=20,
                          help="deterministic episodes of each task variant (default 20)")
    evaluate.add_argument("--json", action="store_true", help="print JSON instead of a table")

    calibrate = commands.add_parser("calibrate", help="d^u of Normal running and of pushes with the shipped policy; "
                                                      "chooses the OOD decision rule's settings")
    calibrate.add_argument("--task", required=True, choices=TASK_NAMES, help="the robot")
    calibrate.add_argument("--checkpoint", type=Path, default=None,
                           help="policy (default: the shipped checkpoints/<task>.safetensors)")
    calibrate.add_argument("--hours", type=_positive_float, default=1.0,
                           help="sim hours of Normal running to choose on, and as many to measure on (default 1)")
    calibrate.add_argument("--pushes", type=_positive_int, default=50,
                           help="pushes into the OOD state to choose on, and as many to measure on (default 50)")
    calibrate.add_argument("--falls", type=_non_negative_int, default=50,
                           help="falls (random-action knocks that leave the robot down) to choose on, and as many "
                                "to measure on (default 50)")
    calibrate.add_argument("--criterion", choices=CRITERIA, default="own",
                           help="policy_node's criterion the rule is for (default own: the threshold is at "
                                "least the task's epsilon, else the switch back would fight the rule)")
    calibrate.add_argument("--seed", type=_seed, default=0,
                           help="seed of the recording chosen on; the one measured on is this + 100000 (default 0)")
    calibrate.add_argument("--json", action="store_true", help="print the result as JSON")
    calibrate.add_argument("--out", type=Path, default=None, help="also write the JSON to this file")
    calibrate.add_argument("--no-progress", action="store_true", help="no progress bar")

    render = commands.add_parser("render", help="offscreen GIF of one deterministic episode")
    _add_common(render)
    render.add_argument("--checkpoint", type=Path, default=None,
                        help="policy (default: the shipped checkpoints/<task>.safetensors)")
    render.add_argument("--variant", choices=VARIANTS, default="ood",
                        help="the task variant, i.e. where the episode starts (default ood)")
    render.add_argument("--out", type=Path, required=True, help="GIF file to write")
    render.add_argument("--steps", type=_positive_int, default=300, help="control steps to render (default 300)")
    render.add_argument("--every", type=_positive_int, default=2, help="keep every n-th frame (default 2)")

    report = commands.add_parser("report", help="rebuild the plots and tables of docs/RESULTS.md from the "
                                                "committed results")
    report.add_argument("--results", type=Path, default=Path("docs/results"),
                        help="train_*/retrain_* CSVs and eval_*.json (default docs/results)")
    report.add_argument("--doc", type=Path, default=Path("docs/RESULTS.md"),
                        help="page whose <!-- report:NAME --> blocks are rewritten (default docs/RESULTS.md)")
    report.add_argument("--media", type=Path, default=None, help="PNG directory (default: media/ beside --doc)")
    report.add_argument("--collect", type=Path, default=None, metavar="RUNS",
                        help="first copy the progress.csv of each finished run in RUNS (e.g. runs) into --results")

    demo = commands.add_parser("demo", help="the whole ROS stack: run, flip the robot, watch it retrain")
    demo.add_argument("--task", choices=TASK_NAMES, default="half_cheetah", help="the robot (default half_cheetah)")
    demo.add_argument("--checkpoint", type=Path, default=None,
                      help="policy to run (default: the shipped checkpoints/<task>.safetensors)")
    # The options of one kind of demo default to None (or False), so that one given to the other
    # kind is told from one left out (main refuses it: it would have no effect); DemoOptions
    # holds the defaults.
    demo.add_argument("--duration", type=_positive_float, default=None,
                      help="seconds from the stack being up (the policy acting) to the stop (default 90)")
    demo.add_argument("--push-after", type=_non_negative_float, default=None,
                      help="seconds of normal running, from the stack being up, before the robot is flipped "
                           "(default 8)")
    demo.add_argument("--no-push", action="store_true", help="never flip the robot")
    demo.add_argument("--no-retraining", action="store_true",
                      help="only act: watch a (retrained) policy without learning")
    demo.add_argument("--recovered", action="store_true",
                      help="the shipped retrained policy (checkpoints/<task>_retrained.safetensors) with "
                           "retraining off: it turns the flipped robot over by itself")
    demo.add_argument("--learner", choices=LEARNER_PLACES, default="local",
                      help="where the learning runs: local (policy_node's thread; the default) or remote (a "
                           "learner_node process beside the stack, over DDS)")
    demo.add_argument("--out", type=Path, default=None,
                      help="log directory (default runs/demo-<task>-<time>, runs/recovery-<task>-<time>)")
    recovery = demo.add_argument_group(
        "until recovered", "--until-recovered: Normal episode, flip, and on until the policy has retrained "
                           f"online, gone back to task mode by itself and scored {RECOVERED_FRACTION:.0%} of the Normal return "
                           "on a whole task-mode episode")
    recovery.add_argument("--until-recovered", action="store_true",
                          help="run until recovered or --max-steps (lock-step unless --real-time)")
    recovery.add_argument("--max-steps", type=_positive_int, default=None,
                          help="control steps after the flip before it gives up, at the end of the episode that "
                               "reaches them (default 1000000)")
    recovery.add_argument("--random-steps", type=_non_negative_int, default=None,
                          help="retraining's random-action warm-up, no update before it ends (default 10000, "
                               "the study's start)")
    recovery.add_argument("--updates-per-step", type=_positive_float, default=None,
                          help="learner updates per stored transition (default 1, the study's)")
    recovery.add_argument("--min-retraining-steps", type=_non_negative_int, default=None,
                          help="retraining lasts at least this many steps before going back to task mode "
                               "(policy_node's min_retraining_steps; default 0)")
    recovery.add_argument("--criterion", choices=CRITERIA, default=None,
                          help="policy_node's criterion for the reward and the way back to task mode: own "
                               "(d^u < epsilon) or explicit (the task's predicate); default: the params file's")
    recovery.add_argument("--real-time", action="store_true",
                          help="the simulator at the robot's rate (lockstep false) instead of lock-step")
    recovery.add_argument("--seed", type=_node_seed, default=None,
                          help="seed of the nodes (spawn noise, learner; default 0)")
    recovery.add_argument("--json", action="store_true", help="print the summary as JSON (the last line)")
    recovery.add_argument("--resume", action="store_true",
                          help="continue the cut-off run in --out (the command that started it, plus --resume; "
                               "--max-steps may grow): the policy comes back from its saved learner and replay, "
                               "retraining from the OOD spawn")

    sweep = commands.add_parser("sweep", help="a grid of train/retrain runs from a YAML SPEC, as Ray tasks "
                                              "(finished runs skipped, cut-off runs resumed)")
    sweep.add_argument("spec", type=Path, help="YAML file: 'runs' (task, method, seed, steps, checkpoint, out, "
                                               "options) and optional 'defaults'")
    sweep.add_argument("--max-parallel", type=_positive_int, default=os.cpu_count() or 1,
                       help="runs at once, one CPU each (default: this machine's cores)")
    sweep.add_argument("--address", default=None,
                       help="a running Ray cluster (e.g. ray://head:10001 or auto); default: Ray on this machine")
    sweep.add_argument("--runs-dir", type=Path, default=Path("runs"),
                       help="where runs without an 'out' write (default runs)")
    sweep.add_argument("--report-every", type=_positive_float, default=60.0,
                       help="seconds between progress lines (default 60)")
    sweep.add_argument("--nice", type=_in_range(int, lambda v: 0 <= v <= 19, "in [0, 19]"), default=0,
                       help="scheduling priority of the runs below this shell's (Linux nice, 0-19; default 0)")
    sweep.add_argument("--dry-run", action="store_true", help="check the SPEC and list the runs; start nothing")

    bench = commands.add_parser("bench", help="benchmarks")
    bench_kinds = bench.add_subparsers(dest="bench", required=True)
    learner = bench_kinds.add_parser("learner", help="SeRO update rate vs SB3 SAC; d^u latency")
    learner.add_argument("--task", choices=TASK_NAMES, default="half_cheetah", help="the robot (default half_cheetah)")
    learner.add_argument("--rounds", type=_positive_int, default=7,
                         help="rounds, alternating the two sides; medians reported (default 7)")
    learner.add_argument("--updates", type=_positive_int, default=50, help="updates per round (default 50)")
    learner.add_argument("--threads", type=_positive_int, default=None, help="torch CPU threads (default: torch's choice)")
    learner.add_argument("--json", action="store_true", help="print the result as JSON")
    ros = bench_kinds.add_parser("ros", help="ROS stack: lock-step steps/s vs the in-process loop; "
                                             "real-time control latency and missed periods",
                                 description="Phase (a): lock-step steps/s of the ROS stack against the in-process "
                                             "loop, in alternating rounds; phase (b): real-time control at the task's "
                                             "rate (1/dt: half_cheetah 20 Hz, hopper 125 Hz) with learning on. "
                                             "Details: sero_ros/tools/bench_ros.py.")
    ros.add_argument("--task", choices=TASK_NAMES, default="half_cheetah", help="the robot (default half_cheetah)")
    ros.add_argument("--checkpoint", type=Path, default=None,
                     help="policy (default: the shipped one; without it a tiny one is trained for the bench)")
    ros.add_argument("--seconds", type=_positive_float, default=30.0, help="measured seconds per phase (default 30)")
    ros.add_argument("--threads", type=_positive_int, default=1, help="torch threads of each side (default 1)")
    ros.add_argument("--updates-per-step", type=_positive_float, default=1.0, help="policy_node's updates_per_step (default 1)")
    ros.add_argument("--inprocess-updates", choices=("matched", "setting"), default="matched",
                     help="in-process updates per step: what the ROS learner achieved (default) or the setting")
    ros.add_argument("--no-sync-updates", action="store_true",
                     help="lock-step phase: let the learner (policy_node's, or learner_node) fall behind "
                          "instead of holding commands")
    ros.add_argument("--phase", choices=("both", "lockstep", "latency"), default="both",
                     help="lockstep: steps/s against the in-process loop; latency: real-time control latency "
                          "and missed periods (default both)")
    ros.add_argument("--learner", choices=LEARNER_PLACES, default="local",
                     help="where policy_node's learner runs: local (its thread, default) or remote (a learner_node "
                          "process, over DDS). remote also measures the local stack in the same run: the top-level "
                          "keys are the remote stack's, 'local' holds the local stack's under the same keys; "
                          "weights_bytes / weights_publish_ms (p50) / weights_publish_p99_ms: learner_node's cost "
                          "per weights publication (null for local)")
    ros.add_argument("--pin-learner", action="store_true",
                     help="with --learner remote: learner_node alone on the last CPU, the remote stack's other nodes "
                          "on the rest, as if the learner ran on a machine of its own")
    ros.add_argument("--log-dir", type=Path, default=None, help="node logs (default: a new temporary directory)")
    ros.add_argument("--domain-id", type=_domain_id, default=None,
                     help=f"ROS_DOMAIN_ID, 0-{MAX_ROS_DOMAIN_ID} (default: a quiet one)")
    ros.add_argument("--json", action="store_true", help="print the result as JSON")
    soak = bench_kinds.add_parser("soak", help="real-time stack with retraining on for minutes: memory, "
                                               "missed periods, dropped messages, updates")
    soak.add_argument("--minutes", type=_positive_float, default=30.0, help="measured minutes (default 30)")
    soak.add_argument("--task", choices=TASK_NAMES, default="half_cheetah", help="the robot (default half_cheetah)")
    soak.add_argument("--checkpoint", type=Path, default=None,
                      help="policy (default: the shipped one; without it a tiny one is trained for the bench)")
    soak.add_argument("--threads", type=_positive_int, default=1, help="torch threads of each node (default 1)")
    soak.add_argument("--log-dir", type=Path, default=None, help="node logs (default: a new temporary directory)")
    soak.add_argument("--domain-id", type=_domain_id, default=None,
                      help=f"ROS_DOMAIN_ID, 0-{MAX_ROS_DOMAIN_ID} (default: a quiet one)")
    soak.add_argument("--json", action="store_true", help="print the result as JSON")
    return parser


_SHORT_DEMO_ONLY = ("duration", "push_after", "no_push", "no_retraining", "recovered")
_UNTIL_RECOVERED_ONLY = ("max_steps", "random_steps", "updates_per_step", "min_retraining_steps", "criterion",
                         "real_time", "seed", "json")
"""The demo options (argparse dests) of one kind of demo only; each defaults to None or False."""
_DEMO_VALUES = {"duration": "duration_s", "push_after": "push_after_s", "max_steps": "max_steps",
                "random_steps": "random_steps", "updates_per_step": "updates_per_step",
                "min_retraining_steps": "min_retraining_steps", "seed": "seed", "criterion": "criterion"}
"""The demo's value options (default None: left out, DemoOptions's default) -> DemoOptions's field."""


def _refused(message: str) -> int:
    """Says why the command is refused (bad input: one line, no traceback); its exit status, 2."""
    print(f"sero: error: {message}", file=sys.stderr)
    return 2


DIRECTORY_OPTIONS = {"train": ("--out", "out", "a run directory"), "retrain": ("--out", "out", "a run directory"),
                     "demo": ("--out", "out", "a run directory"),
                     "bench": ("--log-dir", "log_dir", "a directory for the node logs")}
"""The option (with its dest) of each command that writes a directory of files, and what it names."""


def _not_a_directory(path: Path) -> str | None:
    """Why no directory can be (made) at ``path``, else None: a file is there or above it."""
    path = path.absolute()
    existing = next(folder for folder in (path, *path.parents) if folder.exists())
    if existing.is_dir():
        return None
    return "is a file" if existing == path else f"lies in {existing}, a file"


def _given(args: argparse.Namespace, dests: tuple[str, ...]) -> list[str]:
    """The options among ``dests`` given on the command line (not None or False: a given 0 counts)."""
    return ["--" + dest.replace("_", "-") for dest in dests
            if getattr(args, dest) is not None and getattr(args, dest) is not False]


MEMORY_OPTIONS = {"train": ("replay", "batch_size", "hidden", "mc_samples"), "retrain": ("replay", "batch_size")}
"""The options (dests) that size what a command holds in memory."""


def _out_of_memory(error: BaseException) -> bool:
    """numpy's MemoryError, or torch's allocation failure (a RuntimeError)."""
    return isinstance(error, MemoryError) or "can't allocate memory" in str(error) or "out of memory" in str(error)


def _run_options(args, method: str):
    from sero_ros.offline import RunOptions
    from sero_ros.run_dir import run_dir_name

    out = args.out or Path("runs") / run_dir_name(args.task, method, args.seed)
    return RunOptions(task=args.task, steps=args.steps, out_dir=out, seed=args.seed,
                      eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                      save_every=args.save_every, replay_capacity=args.replay,
                      random_steps=args.random_steps, batch_size=args.batch_size,
                      progress=not args.no_progress, bf16_matmuls=args.bf16)


def _set_torch_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in ("train", "retrain") and args.batch_size > args.replay:
        parser.error(f"--batch-size {args.batch_size} is larger than --replay {args.replay}: "
                     "the buffer would never hold a batch, so no update would happen")
    if getattr(args, "bench", None) == "ros" and args.pin_learner and args.learner != "remote":
        parser.error("--pin-learner pins learner_node, which runs only with --learner remote")
    if args.command in DIRECTORY_OPTIONS:
        # Checked before anything runs: the mkdir that fails later says only "[Errno 17] File exists".
        option, dest, needed = DIRECTORY_OPTIONS[args.command]
        folder = getattr(args, dest, None)   # None: the default (or bench learner, which writes none)
        if folder is not None and (problem := _not_a_directory(folder)):
            return _refused(f"{option} {folder} {problem}; {needed} is needed")
    # bench ros and soak hand --threads to the nodes they start; the other commands that take it
    # compute here. torch takes seconds to import, so what does not compute never loads it.
    if getattr(args, "threads", None) and getattr(args, "bench", None) not in ("ros", "soak"):
        _set_torch_threads(args.threads)
    from sero_ros.core.checkpoint import CheckpointError, unwritable, write_atomically

    try:
        if args.command == "train":
            from sero_ros.offline import replay_memory_problem, train

            options = _run_options(args, "sac")
            if problem := replay_memory_problem(options):
                return _refused(problem)
            final = train(options, args.hidden, args.dropout, args.mc_samples)
            print(f"trained policy: {final}")
        elif args.command == "retrain":
            from sero_ros.offline import replay_memory_problem, retrain

            checkpoint = checkpoint_or_shipped(args.checkpoint, args.task)
            options = _run_options(args, args.method)
            if problem := replay_memory_problem(options):
                return _refused(problem)
            final = retrain(options, checkpoint, args.method, args.divergence, args.keep_learner_state)
            print(f"retrained policy: {final}")
        elif args.command == "eval":
            from sero_ros.offline import evaluate_checkpoint

            result = evaluate_checkpoint(checkpoint_or_shipped(args.checkpoint, args.task), args.task,
                                         args.episodes, args.seed)
            if args.json:
                print(json.dumps(result, indent=2))
            else:
                print(f"{'task':<14}{'Normal':>22}{'OOD':>22}{'OOD, raw r^e':>22}   ({result['episodes']} "
                      f"episodes, {result['training_steps']} training steps)")
                normal, ood = result["normal"], result["ood"]
                print(f"{args.task:<14}{normal['mean']:>12.1f} +- {normal['std']:<7.1f}"
                      f"{ood['mean']:>12.1f} +- {ood['std']:<7.1f}"
                      f"{ood['task_reward_mean']:>12.1f} +- {ood['task_reward_std']:<7.1f}")
                if "uncertainty_distance" in normal:
                    for name, variant in (("Normal", normal), ("OOD", ood)):
                        spread = variant["uncertainty_distance"]
                        print(f"d^u on {name:<7} median {spread['median']:.3f}, p99 {spread['p99']:.3f}, "
                              f"max {spread['max']:.3f}; above {spread['threshold']:g} at "
                              f"{100 * spread['fraction_above_threshold']:.1f}% of {spread['states']} states")
        elif args.command == "calibrate":
            from sero_ros.tools.calibrate import CalibrationError, calibrate as run_calibration

            if args.out and (problem := unwritable(args.out)):
                return _refused(f"--out {args.out} {problem}")
            _set_torch_threads(1)
            say = (lambda text: print(text, file=sys.stderr)) if args.json else print
            try:
                result = run_calibration(checkpoint_or_shipped(args.checkpoint, args.task), args.task, args.hours,
                                         args.pushes, args.seed, progress=not args.no_progress, say=say,
                                         falls=args.falls, criterion=args.criterion)
            except CalibrationError as error:
                return _refused(str(error))
            text = json.dumps(result, indent=2)
            if args.out:
                try:
                    args.out.parent.mkdir(parents=True, exist_ok=True)
                    write_atomically(args.out, (text + "\n").encode())   # a committed JSON is never left cut
                except OSError as error:   # the hours of measuring are printed, not lost
                    print(text)
                    print(f"sero: error: cannot write {args.out} ({error.strerror or error}); the result is above",
                          file=sys.stderr)
                    return 1
            if args.json:
                print(text)
            else:
                settings = result["settings"]
                print(f"{args.task}: AUROC {result['auroc']:.4f}; rule threshold {settings['threshold']:g}, "
                      f"confirm {settings['confirm_states']}, smoothing {settings['smoothing_states']}, "
                      f"hysteresis {settings['hysteresis']:g}")
                print(f"  on {result['normal_hours']:.2f} h of Normal running not chosen on: "
                      f"{result['false_switches']} false switches ({result['false_switches_per_hour']:.2f}/h); "
                      f"{result['pushes_detected']} of {result['pushes']} pushes detected, delay median "
                      f"{result['detection_delay_median_s']:.3f} s, max {result['detection_delay_max_s']:.3f} s; "
                      f"targets {'met' if result['targets_met'] else 'NOT met'}")
                print(f"  margin: the rule's Normal peak {result['normal_peak']:.3f} (chosen on: "
                      f"{result['selection']['normal_peak']:.3f}) and weakest push {result['weakest_push']:.3f} "
                      f"({result['selection']['weakest_push']:.3f}) about its threshold {settings['threshold']:g}")
        elif args.command == "render":
            from sero_ros.tools.render import render_episode

            if problem := unwritable(args.out):
                return _refused(f"--out {args.out} {problem}")
            if args.out.suffix.lower() != ".gif":   # found out after the episode otherwise
                return _refused(f"--out {args.out}: a GIF file is written, name it *.gif")
            result = render_episode(checkpoint_or_shipped(args.checkpoint, args.task), args.task, args.variant,
                                    args.out, args.steps, args.every, seed=args.seed)
            print(f"wrote {result['out']}: {result['frames']} frames, return {result['return']:.1f}, "
                  f"in-distribution at the end: {result['in_distribution_at_end']}")
        elif args.command == "report":
            from sero_ros.tools.report import ReportError, build_report, check_page, collect

            try:
                check_page(args.doc)   # before --collect writes anything
                notes = collect(args.collect, args.results) if args.collect else []
                notes += build_report(args.results, args.doc, args.media)
            except ReportError as error:
                return _refused(str(error))
            print("\n".join(notes))
        elif args.command == "demo":
            from sero_ros.tools.demo import DemoError, DemoOptions, run_demo

            if args.recovered and args.checkpoint is not None:
                parser.error("--recovered runs the shipped retrained checkpoint: leave out --checkpoint")
            if args.resume and not (args.until_recovered and args.out):
                parser.error("--resume continues an --until-recovered run: give --until-recovered and its --out")
            if args.until_recovered and (misplaced := _given(args, _SHORT_DEMO_ONLY)):
                parser.error(f"--until-recovered flips the robot and retrains until recovered or --max-steps: "
                             f"{misplaced[0]} does not go with it")
            if not args.until_recovered and (misplaced := _given(args, _UNTIL_RECOVERED_ONLY)):
                parser.error(f"{misplaced[0]} is a setting of an --until-recovered run")
            if args.no_push and args.push_after is not None:
                parser.error("--push-after is when the robot is flipped: it does not go with --no-push")
            checkpoint = shipped_checkpoint(args.task, retrained=True) if args.recovered else args.checkpoint
            if args.recovered and not checkpoint.exists():
                shipped = [task for task in TASK_NAMES if shipped_checkpoint(task, retrained=True).exists()]
                parser.error(f"--recovered: no retrained policy is shipped for {args.task} (its retraining has "
                             f"not recovered yet: docs/RESULTS.md); shipped for: {', '.join(shipped) or 'none'}")
            given = {field: getattr(args, dest) for dest, field in _DEMO_VALUES.items()
                     if getattr(args, dest) is not None}
            options = DemoOptions(task=args.task, checkpoint=checkpoint,
                                  retraining=not (args.no_retraining or args.recovered), out_dir=args.out,
                                  until_recovered=args.until_recovered, real_time=args.real_time,
                                  learner=args.learner, json=args.json, resume=args.resume, **given)
            if args.no_push:
                options.push_after_s = None
            if (not options.until_recovered and options.push_after_s is not None
                    and options.push_after_s >= options.duration_s):
                parser.error(f"--push-after {options.push_after_s:g} is not before the end (--duration "
                             f"{options.duration_s:g}): the robot would never be flipped; give a shorter "
                             "--push-after or a longer --duration, or --no-push")
            try:
                return run_demo(options)
            except DemoError as error:
                return _refused(str(error))
        elif args.command == "sweep":
            from sero_ros.sweep import SpecError, load_spec, progress_line, run_sweep

            try:
                runs = load_spec(args.spec, args.runs_dir)
            except SpecError as error:
                return _refused(str(error))
            if args.dry_run:
                for run in runs:
                    state = run.state
                    after = f" after {', '.join(run.needs)}" if run.needs else ""
                    where = f" ({progress_line(run)})" if state == "to run" and progress_line(run) else ""
                    print(f"{run.name}: {state}{after}{where}: sero {' '.join(run.argv)}")
                return 0
            outcome = run_sweep(runs, args.max_parallel, args.address, args.report_every, args.nice)
            for name, result in outcome.items():
                print(f"{name}: {result}")
            if any(result.startswith("stopped") for result in outcome.values()):
                return 130
            return 0 if all(result.startswith(("finished", "skipped")) for result in outcome.values()) else 1
        elif args.command == "bench" and args.bench == "ros":
            from sero_ros.tools.bench_ros import run_cli

            return run_cli(args)
        elif args.command == "bench" and args.bench == "soak":
            from sero_ros.tools.bench_soak import run_cli as run_soak

            return run_soak(args)
        elif args.command == "bench" and args.bench == "learner":
            from sero_ros.tools.bench_learner import UNCERTAINTY_STATES, bench_learner

            if args.rounds > UNCERTAINTY_STATES:
                parser.error(f"--rounds {args.rounds}: at most {UNCERTAINTY_STATES}, the states the d^u side "
                             "times in its rounds")
            result = bench_learner(args.task, args.rounds, args.updates)
            if args.json:
                print(json.dumps(result))
            else:
                for key, value in result.items():
                    print(f"{key:>28}: {value}")
    except (CheckpointError, OSError) as error:   # OSError: a missing file, a read-only or full disk, ...
        return _refused(str(error))
    except (MemoryError, RuntimeError) as error:
        if not _out_of_memory(error):
            raise
        sizes = ", ".join(f"--{dest.replace('_', '-')} {getattr(args, dest)}"
                          for dest in MEMORY_OPTIONS.get(args.command, ()))
        return _refused(f"out of memory ({str(error).splitlines()[0]})" + (f"; it holds what {sizes} ask for: "
                                                                           "give smaller ones" if sizes else ""))
    except KeyboardInterrupt as stopped:  # train/retrain say where they stopped (offline.RunInterrupted)
        print(f"sero: {str(stopped) or 'interrupted'}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
