"""Per-stage profile of one registration, end to end and in-process, for a 3DMatch pair (indoor
preset), the KITTI 00 pair and a Hilti keyframe pair (outdoor preset), with FPFH in the same run.

The library is not instrumented: this script wraps the stage functions where the pipeline calls
them (module attributes and class methods, restored afterwards) with a clock that keeps, per
stage, the inclusive seconds and the self seconds (the inclusive time less that of the wrapped
stages it called), so the self times of a registration add up to its total. Also measured: the
process start-up (``python -c 'import dbenet_core.cli'``, ``dbenet register --help``), the wall
time of ``dbenet register --json`` against the in-process total it prints, the model load and the
first-call warm-up (the first description after the load against the median of the next ones).

    .venv/bin/python bench/profile_stages.py --out docs/benchmarks/profile.md [--repeats 3] [--threads 2]

Median of ``--repeats`` registrations per pair and descriptor after one warm-up; seconds on the
machine as it is (shared cores: compare the ratios to FPFH of the same run).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bench.pair_time import lidar_and_indoor_pairs  # noqa: E402
from bench.threads import emit  # noqa: E402
from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_core.descriptors import cached_model, set_torch_threads  # noqa: E402
from dbenet_core.presets import preset  # noqa: E402

PROFILED = ("3DMatch demo", "KITTI", "Hilti")


class StageClock:
    """Inclusive and self seconds per stage path (the labels of the wrapped calls open at the time,
    outermost first) of the callables it wraps (one thread)."""

    def __init__(self) -> None:
        self.inclusive: dict[tuple[str, ...], float] = defaultdict(float)
        self.own: dict[tuple[str, ...], float] = defaultdict(float)
        self.calls: dict[tuple[str, ...], int] = defaultdict(int)
        self.first_seen: dict[tuple[str, ...], int] = {}  # the order in which paths were first entered
        self._open: list[list] = []  # [label, seconds of wrapped children] of each open call
        self._patches: list[tuple[object, str, object]] = []

    def wrap(self, owner: object, name: str, label) -> None:
        """Time ``owner.name`` under ``label`` (a string, or a function of the call's arguments)."""
        original = getattr(owner, name)

        @functools.wraps(original)
        def timed(*args, **kwargs):
            stage = label if isinstance(label, str) else label(*args, **kwargs)
            self._open.append([stage, 0.0])
            path = tuple(entry[0] for entry in self._open)
            self.first_seen.setdefault(path, len(self.first_seen))
            started = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                seconds = time.perf_counter() - started
                children = self._open.pop()[1]
                if self._open:
                    self._open[-1][1] += seconds
                self.inclusive[path] += seconds
                self.own[path] += seconds - children
                self.calls[path] += 1

        setattr(owner, name, timed)
        self._patches.append((owner, name, original))

    def reset(self) -> None:
        """Forget the seconds measured so far (the wraps stay)."""
        self.inclusive.clear(), self.own.clear(), self.calls.clear()

    def restore(self) -> None:
        """Put every wrapped callable back."""
        for owner, name, original in reversed(self._patches):
            setattr(owner, name, original)
        self._patches.clear()


def _radius_label(kind: str):
    def label(*args, **kwargs) -> str:
        search = args[1] if len(args) > 1 else kwargs.get("search_param", kwargs.get("radius"))
        radius = search if isinstance(search, float) else search.radius
        return f"{kind} r={radius:.3g} m"
    return label


def instrument(clock: StageClock) -> None:
    """Wrap every stage of the pipeline where the pipeline calls it."""
    import open3d as o3d

    from dbenet_core import descriptors, estimation, features, fpfh, modes, registration
    from dbenet_core.kpconv import blocks, pyramid
    from dbenet_core.model import dbenet, fpfh_head, kpfcn, sfcn
    from dbenet_core.sparse import kernel_map

    stages = [
        ("features", registration, "compute_features"),
        ("viewpoint estimate", features, "estimate_viewpoint"),
        ("describe", features, "describe"),
        ("voxelise", dbenet, "quantize"),
        ("voxel centroids", dbenet, "voxel_means"),
        ("KPFCN pyramid", dbenet, "build_pyramid"),
        ("grid subsampling", pyramid, "grid_subsample"),
        ("neighbour search", pyramid, "_search"),
        ("SFCN encoder", sfcn.SFCN, "encode"),
        ("kernel maps", kernel_map.KernelMapCache, "kernel_map"),
        ("strided sites", kernel_map.KernelMapCache, "strided_coords"),
        ("KPFCN forward", kpfcn.KPFCN, "forward"),
        ("KPConv influences", blocks.Neighborhood, "influence"),
        ("fusion (cross-attention)", dbenet.DBENet, "attend"),
        ("SFCN decoder", sfcn.SFCN, "decode"),
        ("FPFH branch", descriptors, "invariant_part"),
        ("multi-radius FPFH", fpfh, "multiscale_fpfh"),
        ("FPFH head MLP", fpfh_head, "describe_histograms"),
        ("FPFH descriptor", descriptors, "fpfh_at"),
        ("voxel grid", descriptors, "voxel_downsample"),
        ("fuse", descriptors, "fuse_descriptors"),
        ("matching", registration, "correspondences"),
        ("RANSAC", registration, "ransac"),
        ("refinement (ICP)", registration, "fit_pose"),
        ("ambiguity search", registration, "strongest_mode"),
        ("second-mode RANSAC", modes, "second_mode"),
        ("alias scan (FFT)", modes, "alias_poses"),
        ("ICP of alternatives", modes, "refine_each"),
        ("refit of a winner", modes, "fit_pose"),
        ("gates", registration, "check_gates"),
    ]
    for label, owner, name in stages:
        if hasattr(owner, name):  # a stage that the code of the day does not have is left out
            clock.wrap(owner, name, label)
    for owner in (fpfh, estimation):
        clock.wrap(owner, "estimate_normals", _radius_label("normals"))
    clock.wrap(o3d.pipelines.registration, "compute_fpfh_feature", _radius_label("FPFH"))


@dataclasses.dataclass
class Profile:
    """Seconds per stage path (inclusive, self) and calls of one registration, and its total."""

    total: float
    inclusive: dict[str, float]
    own: dict[str, float]
    calls: dict[str, int]


def profile_pair(clock: StageClock, pair, config, repeats: int) -> Profile:
    """Per-stage seconds of the registration of ``pair`` whose total is the median of ``repeats``
    (one whole run, so that its stages add up to its total)."""
    from dbenet_core.registration import register

    runs = []
    for _ in range(repeats):
        clock.reset()
        result = register(pair.source, pair.target, config)
        runs.append(Profile(result.timings["total"], dict(clock.inclusive), dict(clock.own), dict(clock.calls)))
    return sorted(runs, key=lambda run: run.total)[len(runs) // 2]


def wall_seconds(command: list[str], repeats: int) -> float:
    """Median wall seconds of a command run ``repeats`` times (output discarded)."""
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        subprocess.run(command, check=False, capture_output=True, cwd=ROOT)
        seconds.append(time.perf_counter() - started)
    return statistics.median(seconds)


def cli_register(pair, preset_name: str, descriptor: str, threads: int, repeats: int) -> tuple[float, float]:
    """Median wall seconds of ``dbenet register --json`` on the pair and the in-process total it printed."""
    dbenet = str(Path(sys.executable).with_name("dbenet"))
    walls, totals = [], []
    with tempfile.TemporaryDirectory() as folder:
        source, target = Path(folder, "source.npy"), Path(folder, "target.npy")
        np.save(source, pair.source), np.save(target, pair.target)
        environment = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        for _ in range(repeats):
            started = time.perf_counter()
            completed = subprocess.run([dbenet, "register", str(source), str(target), "--json", "--preset", preset_name,
                                        "--descriptor", descriptor], capture_output=True, text=True, env=environment)
            walls.append(time.perf_counter() - started)
            totals.append(json.loads(completed.stdout)["timings"]["total"])
    return statistics.median(walls), statistics.median(totals)


def first_call(config, points: np.ndarray, repeats: int) -> tuple[float, float, float]:
    """Seconds of the model load, of the first description after it, and the median of the next ones."""
    from dbenet_core.checkpoints import load_model
    from dbenet_core.features import compute_features

    started = time.perf_counter()
    load_model(config.descriptor.model)
    load = time.perf_counter() - started
    cached_model.cache_clear()
    started = time.perf_counter()
    compute_features(points, config)
    first = time.perf_counter() - started - load  # the cache loads the model again inside
    steady = []
    for _ in range(repeats):
        started = time.perf_counter()
        compute_features(points, config)
        steady.append(time.perf_counter() - started)
    return load, first, statistics.median(steady)


def stage_table(clock: StageClock, profiles: dict[str, Profile]) -> list[str]:
    """Markdown rows: every stage path measured in some profile, each under its caller, callers in
    the order they were first entered."""
    names = list(profiles)
    paths = sorted(set().union(*(p.inclusive for p in profiles.values())), key=lambda path: [clock.first_seen[path[:i + 1]] for i in range(len(path))])
    header = "| stage | " + " | ".join(f"{name} s (self)" for name in names) + " |"
    lines = [header, "|---|" + "---|" * len(names)]
    lines.append("| **total** | " + " | ".join(f"**{profiles[n].total:.3f}**" for n in names) + " |")
    for path in paths:
        cells = []
        for name in names:
            profile = profiles[name]
            if path in profile.inclusive:
                inclusive, own, calls = profile.inclusive[path], profile.own[path], profile.calls[path]
                cell = f"{inclusive:.3f}" + (f" ({own:.3f})" if abs(inclusive - own) > 5e-4 else "")
                cells.append(cell + (f" x{calls}" if calls > 2 else ""))
            else:
                cells.append("-")
        lines.append(f"| {'&nbsp;&nbsp;' * (len(path) - 1)}{path[-1]} | " + " | ".join(cells) + " |")
    residue = []
    for name in names:
        profile = profiles[name]
        residue.append(f"{profile.total - sum(own for path, own in profile.own.items()):.3f}")
    lines.append("| (not in a wrapped stage) | " + " | ".join(residue) + " |")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared-data", type=Path, default=shared_data_folder())
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cli-repeats", type=int, default=1, help="runs of each `dbenet register` command")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    set_torch_threads(args.threads)
    started_at = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load_before = os.getloadavg()[0]
    pairs = {name: pair for name, pair in lidar_and_indoor_pairs(args.shared_data).items() if name in PROFILED}
    python = sys.executable
    startup = {
        "python -c 'import dbenet_core.cli'": wall_seconds([python, "-c", "import dbenet_core.cli"], args.repeats),
        "dbenet register --help": wall_seconds([str(Path(python).with_name("dbenet")), "register", "--help"], args.repeats),
        "python -c 'import dbenet_core.registration, torch, open3d'":
            wall_seconds([python, "-c", "import dbenet_core.registration, torch, open3d"], args.repeats),
    }
    warm = {name: first_call(preset(pairs[name].setting), pairs[name].source, args.repeats) for name in ("3DMatch demo", "KITTI")}
    clock = StageClock()
    instrument(clock)
    profiles: dict[str, Profile] = {}
    try:
        for name, pair in pairs.items():
            base = preset(pair.setting)
            for descriptor in ("dbenet", "fpfh"):
                config = base.replace(descriptor=dataclasses.replace(base.descriptor, name=descriptor))
                profiles[f"{name} {descriptor}"] = profile_pair(clock, pair, config, args.repeats)
    finally:
        clock.restore()
    cli = {f"{name} {descriptor}": cli_register(pair, pair.setting, descriptor, args.threads, args.cli_repeats)
           for name, pair in pairs.items() for descriptor in ("dbenet", "fpfh")}
    lines = [
        "# Per-stage profile of one registration",
        "",
        f"Command: `.venv/bin/python bench/profile_stages.py --repeats {args.repeats} --threads {args.threads}"
        f"{' --out ' + str(args.out) if args.out else ''}` ({started_at}, {os.cpu_count()} cores shared with other "
        f"work, load average {load_before:.1f} before the run, {os.getloadavg()[0]:.1f} after).",
        "",
        f"Pairs: {', '.join(f'{name} {pair.label}' for name, pair in pairs.items())}. Median of {args.repeats} "
        f"`register()` calls per column after one warm-up, {args.threads} torch threads. Each cell: the stage's "
        "seconds including what it calls, and (in brackets) its self time, without the stages listed under it; "
        "the self times of a column add up to its total (the run of median total is shown whole). `xN`: "
        "calls per registration (both clouds).",
        "",
        *stage_table(clock, profiles),
        "",
        "| ratio to FPFH of the same run | " + " | ".join(pairs) + " |",
        "|---|" + "---|" * len(pairs),
        "| total, dbenet / fpfh | " + " | ".join(
            f"{profiles[f'{n} dbenet'].total / profiles[f'{n} fpfh'].total:.2f}x" for n in pairs) + " |",
        "| features, dbenet / fpfh | " + " | ".join(
            f"{profiles[f'{n} dbenet'].inclusive[('features',)] / profiles[f'{n} fpfh'].inclusive[('features',)]:.2f}x"
            for n in pairs) + " |",
        "",
        "Process start-up and the first call (wall seconds, median of the repeats):",
        "",
        "| what | seconds |",
        "|---|---|",
        *[f"| `{what}` | {seconds:.2f} |" for what, seconds in startup.items()],
        *[f"| model load ({name}, `load_model`) | {load:.2f} |" for name, (load, _, _) in warm.items()],
        *[f"| first description after the load ({name}), against the next ones | {first:.2f} vs {steady:.2f} "
          f"(warm-up {first - steady:+.2f}) |" for name, (_, first, steady) in warm.items()],
        "",
        "`dbenet register --json` on the same pairs (files written as .npy first): wall time against the "
        "in-process total it prints (`timings.total`):",
        "",
        "| pair | wall s | in-process total s | wall - total s |",
        "|---|---|---|---|",
        *[f"| {name} | {wall:.2f} | {total:.2f} | {wall - total:.2f} |" for name, (wall, total) in cli.items()],
        "",
    ]
    emit("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
