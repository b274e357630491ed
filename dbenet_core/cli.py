"""The ``dbenet`` command line: ``register``, ``eval 3dmatch|kitti|pairs|real``, ``map``, ``train``, ``synth``, ``adapt``.

Thin: parse, call the library, print. Exit codes of ``register``: 0 accepted, 1 rejected (the
reason is printed), 2 unusable input (one-line reason on stderr). ``train`` and ``synth`` live in
``dbenet_core.training.cli`` / ``dbenet_core.synthetic.cli`` and are imported only when chosen, so a
missing training stack never breaks ``dbenet register``; ``eval real`` (the yardstick) is imported
only when chosen too.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import json
import os
import sys
from importlib import import_module
from typing import TYPE_CHECKING, Callable, Iterator, Sequence, get_args

import numpy as np

from dbenet_core.config import ConfigError, DescriptorName, RegistrationConfig
from dbenet_core.errors import EXIT_BAD_INPUT, EXIT_REJECTED, InputError, report_input_error
from dbenet_core.evaluation.metrics import PAIR_MAX_ROTATION_DEG, PAIR_MAX_TRANSLATION
from dbenet_core.localization import DEFAULT_MAP_VOXEL
from dbenet_core.presets import PRESETS, PresetChoice, choose_preset, preset, with_model, with_voxel_size

if TYPE_CHECKING:
    from dbenet_core.evaluation.benchmarks import BenchmarkReport
    from dbenet_core.registration import RegistrationResult

LAZY_SUBCOMMANDS = {
    "train": ("dbenet_core.training.cli", "train or fine-tune a descriptor network"),
    "synth": ("dbenet_core.synthetic.cli", "generate synthetic indoor fragments or outdoor drives"),
    "train-head": ("dbenet_core.training.train_head", "train a model's learned FPFH head (rotation-invariant part)"),
    "adapt": ("dbenet_core.training.adapt", "fine-tune the descriptor on a robot's own unlabelled bag"),
}
EVAL_REAL = ("dbenet_core.evaluation.cli", "the real-data yardstick: dbenet next to FPFH on real pairs at random poses")
"""``eval real``'s module and help: imported only when chosen, so that ``register`` and ``--help``
do not import the yardstick (docs/benchmarks/profile.md measures the start-up)."""
EXIT_ACCEPTED = 0
MAX_VOXELS_PER_AXIS = 2**20  # a finer grid than this is no registration setting, only a slow failure


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LAZY_SUBCOMMANDS:
        return _run_lazy_subcommand(argv[0], argv[1:])
    if argv[:2] == ["eval", "real"]:
        return _eval_real(argv[2:])
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_request:
        return int(exit_request.code or 0)
    try:
        return args.handler(args)
    except InputError as error:
        return report_input_error("dbenet", error)


def _run_lazy_subcommand(name: str, argv: list[str]) -> int:
    module_name, description = LAZY_SUBCOMMANDS[name]
    try:
        module = import_module(module_name)
    except Exception as error:  # any failure of an optional stack is reported, not raised
        print(f"dbenet {name}: unavailable ({type(error).__name__}: {error})", file=sys.stderr)
        return EXIT_BAD_INPUT
    parser = argparse.ArgumentParser(prog=f"dbenet {name}", description=description)
    module.add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_request:
        return int(exit_request.code or 0)
    return int(module.main(args))


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``register`` and ``eval``; ``train`` / ``synth`` are listed for help only."""
    parser = argparse.ArgumentParser(prog="dbenet", description="DBENet point-cloud registration")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    registration = commands.add_parser("register", help="register SOURCE onto TARGET (prints T_target_source)")
    registration.add_argument("source", help="source cloud (.ply .pcd .npy .bin)")
    registration.add_argument("target", help="target cloud (.ply .pcd .npy .bin)")
    _add_pipeline_arguments(registration, default_preset="auto")
    registration.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    registration.add_argument("--out", help="write the source cloud mapped into the target frame to this .ply")
    registration.set_defaults(handler=_register)

    evaluation = commands.add_parser("eval", help="run a benchmark").add_subparsers(dest="benchmark_kind", required=True, metavar="BENCHMARK")
    threedmatch = evaluation.add_parser("3dmatch", help="3DMatch / 3DLoMatch test set (FMR, IR, RR)")
    threedmatch.add_argument("--root", required=True, help="folder with fragments/<scene>/ and benchmarks/<benchmark>/<scene>/")
    threedmatch.add_argument("--benchmark", choices=["3DMatch", "3DLoMatch"], default="3DMatch")
    threedmatch.add_argument("--scenes", nargs="+", help="only these scenes")
    threedmatch.add_argument("--max-pairs", type=int, help="at most this many pairs per scene")
    _add_pipeline_arguments(threedmatch, default_preset="indoor")
    _add_report_arguments(threedmatch, _eval_3dmatch)

    kitti = evaluation.add_parser("kitti", help="KITTI odometry pairs at least 10 m apart (RTE, RRE, success)")
    kitti.add_argument("--root", required=True, help="KITTI odometry root (sequences/, poses/)")
    kitti.add_argument("--sequences", nargs="+", default=["8", "9", "10"], help="sequence numbers")
    kitti.add_argument("--min-distance", type=float, default=10.0, help="metres between the scans of a pair")
    kitti.add_argument("--max-pairs", type=int, help="at most this many pairs per sequence")
    _add_pipeline_arguments(kitti, default_preset="outdoor")
    _add_report_arguments(kitti, _eval_kitti)

    pairs = evaluation.add_parser("pairs", help="a list of 'SOURCE TARGET GROUND_TRUTH' rows")
    pairs.add_argument("list", help="text file, one pair per line; paths relative to the file")
    pairs.add_argument("--max-rotation-error", type=float, default=PAIR_MAX_ROTATION_DEG,
                       help=f"degrees, success threshold (default {PAIR_MAX_ROTATION_DEG:g})")
    pairs.add_argument("--max-translation-error", type=float, default=PAIR_MAX_TRANSLATION,
                       help=f"metres, success threshold (default {PAIR_MAX_TRANSLATION:g})")
    _add_pipeline_arguments(pairs, default_preset="auto")
    _add_report_arguments(pairs, _eval_pairs)

    evaluation.add_parser("real", help=f"{EVAL_REAL[1]} (see 'dbenet eval real --help')", add_help=False)

    mapping = commands.add_parser("map", help="build a prior map from a bag: map.pcd, trajectory_tum.txt, map.png "
                                  "(docs/LOCALIZATION.md)")
    mapping.add_argument("bag", help="rosbag2 folder (sqlite3 / mcap) or ROS 1 .bag")
    mapping.add_argument("--out", required=True, help="map folder (created; see --overwrite)")
    mapping.add_argument("--overwrite", action="store_true", help="replace the map of a folder that holds one")
    mapping.add_argument("--topic", help="PointCloud2 topic (default: the bag's first by name)")
    pose_source = mapping.add_mutually_exclusive_group()
    pose_source.add_argument("--pose-topic", help="the bag's pose topic (PoseStamped, PoseWithCovarianceStamped, "
                             "Odometry, TFMessage): the clouds' frame's pose, interpolated at each cloud's stamp")
    pose_source.add_argument("--poses", help="TUM file (interpolated at the cloud stamps) or KITTI file (one pose "
                             "per cloud); default: the project's own odometry")
    mapping.add_argument("--voxel", type=_positive_float, default=DEFAULT_MAP_VOXEL,
                         help=f"map voxel size in metres (default {DEFAULT_MAP_VOXEL:g})")
    mapping.add_argument("--preset", choices=sorted(PRESETS), default="outdoor",
                         help="registration preset of the odometry, the range crop and --describe (default: outdoor)")
    mapping.add_argument("--descriptor", choices=get_args(DescriptorName), help="default: the preset's (dbenet)")
    mapping.add_argument("--model", help="shipped model name or checkpoint path (default: the preset's)")
    mapping.add_argument("--describe", action="store_true",
                         help="also describe the submaps and cache them beside the map (what localisation loads)")
    mapping.add_argument("--submap-spacing", type=_positive_float,
                         help="metres between submap keyframes (default: SubmapLayout's, docs/LOCALIZATION.md)")
    mapping.add_argument("--submap-radius", type=_positive_float, help="submap radius in metres (default: SubmapLayout's)")
    mapping.add_argument("--threads", type=_count, default=1,
                         help="torch threads of the odometry and --describe (default 1, as the node's parameters file; "
                              "0: torch's own, one per core)")
    mapping.add_argument("--no-progress", action="store_true", help="no progress bars")
    mapping.set_defaults(handler=_map)

    for name, (_, description) in LAZY_SUBCOMMANDS.items():
        commands.add_parser(name, help=f"{description} (see 'dbenet {name} --help')", add_help=False)
    return parser


def _add_pipeline_arguments(parser: argparse.ArgumentParser, default_preset: str) -> None:
    """The preset and its overrides; every override defaults to None, meaning "the preset's"."""
    automatic = default_preset == "auto"
    parser.add_argument("--preset", choices=(["auto"] if automatic else []) + sorted(PRESETS), default=default_preset,
                        help=f"default: {default_preset}" + (" (chosen from the clouds' extent and spacing)" if automatic else ""))
    parser.add_argument("--descriptor", choices=get_args(DescriptorName), help="default: the preset's (dbenet)")
    parser.add_argument("--model", help="shipped model name (indoor, outdoor) or checkpoint path (default: the preset's)")
    parser.add_argument("--device", help="torch device of the network, e.g. cpu or cuda (default: the preset's, cpu)")
    parser.add_argument("--fpfh-weight", type=float,
                        help="share of FPFH in the dbenet descriptor, in [0, 1) (default: the model's own, from its JSON; "
                             "0: the network alone)")
    parser.add_argument("--voxel", type=_positive_float,
                        help="voxel size in metres (default: the preset's, or with --model that model's)")
    parser.add_argument("--rescale", action="store_true",
                        help="let the dbenet descriptor run at a --voxel other than its model's (the cloud is scaled "
                             "by model voxel / voxel); without it the mismatch is refused")
    parser.add_argument("--keypoints", type=int, help="random keypoints per cloud for matching (default: the preset's; 0: all)")
    parser.add_argument("--refine", action="store_true", help="refine with point-to-plane ICP (default: the preset's)")
    parser.add_argument("--seed", type=int, help="seed of keypoint sampling and RANSAC (default: the preset's)")


def _add_report_arguments(parser: argparse.ArgumentParser, handler: Callable[[argparse.Namespace], int]) -> None:
    parser.add_argument("--out", help="folder for the Markdown and JSON report")
    parser.add_argument("--json", action="store_true", help="print the JSON report instead of Markdown")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(handler=handler)


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _count(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def config_from_args(args: argparse.Namespace, choice: PresetChoice | None = None) -> RegistrationConfig:
    """The preset (``choice`` for ``--preset auto``) with the command-line overrides applied (an
    option left out keeps the preset's value)."""
    if args.preset == "auto" and choice is None:
        raise ConfigError("--preset auto is chosen from the clouds: pass their PresetChoice")
    config = preset(choice.name if args.preset == "auto" else args.preset)
    if args.model is not None and (args.descriptor or config.descriptor.name) == "dbenet":
        config = with_model(config, args.model, args.voxel)  # at the model's voxel unless --voxel
    elif args.voxel is not None:
        config = with_voxel_size(config, args.voxel)
    descriptor = _given(("name", args.descriptor), ("model", args.model), ("device", args.device),
                        ("fpfh_weight", args.fpfh_weight), ("rescale", args.rescale or None))
    match = _given(("seed", args.seed))
    if args.keypoints is not None:
        match["num_keypoints"] = args.keypoints or None  # 0: every keypoint
    return config.replace(
        descriptor=dataclasses.replace(config.descriptor, **descriptor),
        refine=dataclasses.replace(config.refine, method="point_to_plane" if args.refine else config.refine.method),
        match=dataclasses.replace(config.match, **match),
        ransac=dataclasses.replace(config.ransac, **_given(("seed", args.seed))),
    )


def _given(*overrides: tuple[str, object]) -> dict[str, object]:
    """The ``(field, value)`` overrides whose value was given (not None)."""
    return {name: value for name, value in overrides if value is not None}


def format_result(result: RegistrationResult, preset_name: str | None = None) -> str:
    """Human-readable lines: verdict, the preset (when given), T_target_source, figures and stage
    timings (seconds)."""
    verdict = "accepted" if result.accepted else f"rejected: {result.reason}"
    matrix = np.array2string(result.transformation, precision=6, suppress_small=True)
    timings = ", ".join(f"{stage} {seconds:.3f}" for stage, seconds in result.timings.items())
    return "\n".join(
        [verdict]
        + ([f"preset {preset_name}"] if preset_name else [])
        + [
            "T_target_source =",
            matrix,
            f"fitness {result.fitness:.4f}  inlier_rmse {result.inlier_rmse:.4f} m  "
            f"inliers {result.num_inliers} of {result.num_correspondences} correspondences",
            f"timings (s): {timings}",
        ]
    )


def _register(args: argparse.Namespace) -> int:
    from dbenet_core.features import validate_points
    from dbenet_core.geometry import transform_points
    from dbenet_core.io import check_output_ply, read_points, write_points
    from dbenet_core.registration import register

    out = None if args.out is None else check_output_ply(args.out)
    with stdout_to_stderr(args.json):
        source, target = read_points(args.source), read_points(args.target)
        choice = choose_preset(validate_points(source, "source"), validate_points(target, "target")) if args.preset == "auto" else None
        config = config_from_args(args, choice)
        for role, points in (("source", source), ("target", target)):
            check_voxel_size(role, points, config.voxel.voxel_size)
        result = register(source, target, config)
    chosen = {"preset": choice.name if choice else args.preset, "preset_choice": dataclasses.asdict(choice) if choice else None}
    text = format_result(result, choice.describe() if choice else args.preset)
    print(json.dumps({**chosen, **result.to_dict()}) if args.json else text, flush=True)
    if out is not None:
        with stdout_to_stderr(args.json):
            write_points(out, transform_points(source, result.transformation))
    return EXIT_ACCEPTED if result.accepted else EXIT_REJECTED


@contextlib.contextmanager
def stdout_to_stderr(active: bool = True) -> Iterator[None]:
    """While ``active``, whatever is written to standard output goes to standard error: Python's
    ``sys.stdout`` and file descriptor 1, where Open3D's C++ log writes its warnings, so that
    ``--json`` prints nothing but the JSON on stdout."""
    if not active:
        yield
        return
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no file descriptor 1 (closed stdout): nothing to redirect there
        saved = None
    else:
        os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        _flush_c_stdio()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)


def _flush_c_stdio() -> None:
    """Flush the C library's stdio buffers (what C++ code wrote but did not flush yet)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library to load by that name on this platform
        pass


class ArgumentError(InputError):
    """A command-line value that cannot work with the given clouds."""


def check_voxel_size(role: str, points: np.ndarray, voxel_size: float) -> None:
    """ArgumentError when ``voxel_size`` (metres) splits the cloud's extent into more than
    :data:`MAX_VOXELS_PER_AXIS` voxels along an axis (Open3D's voxel grid itself fails at 2**31)."""
    finite = points[np.isfinite(points).all(axis=1)]
    extent = float(np.ptp(finite, axis=0).max()) if len(finite) else 0.0
    if extent / voxel_size > MAX_VOXELS_PER_AXIS:
        raise ArgumentError(f"--voxel {voxel_size:g} m is too small for the {role} cloud's extent of {extent:.3g} m "
                            f"(more than {MAX_VOXELS_PER_AXIS} voxels along an axis)")


def _print_report(report: BenchmarkReport, args: argparse.Namespace) -> int:
    if args.out:
        report.write(args.out)
    print(json.dumps(report.to_dict(), indent=2) if args.json else report.to_markdown())
    return 0


def _eval_3dmatch(args: argparse.Namespace) -> int:
    from dbenet_core.evaluation.benchmarks import evaluate_3dmatch

    report = evaluate_3dmatch(args.root, config_from_args(args), args.benchmark, args.scenes, args.max_pairs, not args.quiet)
    return _print_report(report, args)


def _eval_kitti(args: argparse.Namespace) -> int:
    from dbenet_core.evaluation.benchmarks import evaluate_kitti

    sequences = [f"{int(sequence):02d}" if sequence.isdigit() else sequence for sequence in args.sequences]
    report = evaluate_kitti(args.root, sequences, config_from_args(args), args.min_distance, args.max_pairs, not args.quiet)
    return _print_report(report, args)


def _eval_real(argv: list[str]) -> int:
    module_name, description = EVAL_REAL
    evaluation_cli = import_module(module_name)
    parser = argparse.ArgumentParser(prog="dbenet eval real", description=description)
    evaluation_cli.add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_request:
        return int(exit_request.code or 0)
    try:
        evaluation_cli.run(args)
    except InputError as error:
        return report_input_error("dbenet", error)
    return EXIT_ACCEPTED


def _map(args: argparse.Namespace) -> int:
    from dbenet_core.localization import (SubmapLayout, build_map, check_map_folder, describe_submaps, read_map,
                                          write_map)
    from dbenet_core.trajectory import read_trajectory

    out = check_map_folder(args.out, args.overwrite)
    layout = SubmapLayout(**_given(("spacing", args.submap_spacing), ("radius", args.submap_radius)))
    config = preset(args.preset)
    config = config.replace(descriptor=dataclasses.replace(
        config.descriptor, **_given(("name", args.descriptor), ("model", args.model))))
    poses = None if args.poses is None else read_trajectory(args.poses)
    if args.describe or (poses is None and args.pose_topic is None):  # the network, matching and RANSAC run on torch
        from dbenet_core.descriptors import set_torch_threads

        set_torch_threads(args.threads or None)
    build = build_map(args.bag, config, topic=args.topic, poses=poses, pose_topic=args.pose_topic, voxel=args.voxel,
                      progress=not args.no_progress)
    write_map(out, build)
    for note in build.notes:
        print(f"dbenet map: warning: {note}", file=sys.stderr)
    print(f"dbenet map: {len(build.points)} points ({build.voxel:g} m voxels, frame {build.frame}) from "
          f"{len(build.trajectory)} of {build.clouds_read} clouds of {build.topic}, poses: {build.pose_source}; "
          f"{build.seconds:.1f} s; map in {out}")
    if args.describe:
        described = describe_submaps(read_map(out), config, layout=layout, progress=not args.no_progress)
        done = "read from" if described.cache_hit else "described, cached in" if described.cached else "described, not cached in"
        print(f"dbenet map: {len(described.submaps)} submaps ({config.descriptor.name}) {done} {described.cache_path} "
              f"in {described.seconds:.1f} s")
    return EXIT_ACCEPTED


def _eval_pairs(args: argparse.Namespace) -> int:
    from dbenet_core.evaluation.benchmarks import evaluate_pairs

    def config_for(source: np.ndarray, target: np.ndarray) -> tuple[str, RegistrationConfig]:
        choice = choose_preset(source, target) if args.preset == "auto" else None
        return (choice.describe() if choice else args.preset), config_from_args(args, choice)

    report = evaluate_pairs(args.list, config_for, args.max_rotation_error, args.max_translation_error, not args.quiet)
    return _print_report(report, args)


if __name__ == "__main__":
    sys.exit(main())
