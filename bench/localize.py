"""Benchmark: localisation in a prior map (issue 30, item 5): the time to the first fix, tracking
latency, error against truth, fixes refused and wrong, for the shipped model and for a peer run
in the same process: FPFH + RANSAC as the global step (hdl_global_localization's FPFH + RANSAC:
hand-crafted features of the scan and of the map's submaps, no learned descriptor), then the same
tracking. Every case uses the public API (``Localizer(...).step``), the outdoor preset, one torch
thread, ``LocalizeConfig()`` but where a row says otherwise.

Cases:

- **street**: a synthetic street (``test/street_map.py``: 24 scans at 2 Hz and 10 m/s, mapped at
  0.1 m from the true poses), its second pass (1.5 m left, 2.5 m ahead, 24 scans in order) through
  one ``Localizer`` with the check on its worker (as the node runs it); then kidnaps: 3 scans
  from the start, then carried to scans ``K``..``K+2`` (``--kidnaps``), relocalised within 3 scans?
- **walk**: the real Hilti OS0 walk (``../shared/data/train/hilti_os0_rate``, 90 scans 0.5 s apart,
  LIO poses as the truth), mapped from the poses of every scan but every fifth; those 18 scans
  each localised by a new ``Localizer`` (from an unknown pose), then the 90 scans in order.

A fix is wrong beyond 0.3 m / 2 deg of the truth (the issue's target for a fix); tracking latency is
the wall time of the steps that tracking answered (the check runs on its worker).

    .venv/bin/python bench/localize.py --out docs/benchmarks/localize.md
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))  # the street of the tests, and their bag writer

from bag_helpers import write_clouds_bag  # noqa: E402
from street_map import build_street, second_pass  # noqa: E402

from dbenet_core.datasets.kitti import read_poses  # noqa: E402
from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_core.geometry import transform_errors  # noqa: E402
from dbenet_core.io import read_points  # noqa: E402
from dbenet_core.localization import (LocalizeConfig, Localizer, build_map, describe_submaps, read_map,  # noqa: E402
                                      write_map)
from dbenet_core.presets import preset  # noqa: E402
from dbenet_core.trajectory import Trajectory  # noqa: E402

WALK = shared_data_folder() / "train" / "hilti_os0_rate"
WRONG = (0.3, 2.0)  # m, deg
STREET_SCANS = 24


def configured(descriptor: str):
    config = preset("outdoor")
    return config.replace(descriptor=dataclasses.replace(config.descriptor, name=descriptor))


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run_sequence(localizer: Localizer, scans: list[np.ndarray], truths: list[np.ndarray], period_s: float) -> dict:
    """Every scan through one localizer, in order: the figures of the sequence."""
    started, first_fix, errors, tracking_ms, fixes, wrong, refused, stages = time.perf_counter(), None, [], [], 0, 0, 0, []
    for k, (scan, truth) in enumerate(zip(scans, truths)):
        step = localizer.step(scan, 100.0 + period_s * k)
        if not step.accepted:
            refused += int(step.estimator is None)
            continue
        if first_fix is None:
            first_fix = (k, time.perf_counter() - started)
        rotation, translation = transform_errors(step.pose, truth)
        errors.append(translation)
        if step.estimator == "tracking":
            tracking_ms.append(1000.0 * step.timings["total"])
        else:
            fixes += 1
            stages.append(step.timings)
            wrong += int(translation > WRONG[0] or rotation > WRONG[1])
    localizer.close()
    return {"scans": len(scans), "poses": len(errors), "fixes": fixes, "wrong": wrong, "no_pose": len(scans) - len(errors),
            "first_fix": first_fix, "tracking_ms": tracking_ms, "errors": errors, "fix_stages": stages}


def kidnaps(localizer_of, drive, destinations: list[int]) -> list[tuple[int, int | None, int]]:
    """(destination, scans until relocalised or None, wrong fixes) of each kidnap."""
    rows = []
    for destination in destinations:
        localizer = localizer_of()
        sequence = second_pass(drive, range(2, 5)) + second_pass(drive, range(destination, destination + 3))
        steps = [(localizer.step(scan, 100.0 + 0.5 * k), truth) for k, (scan, truth) in enumerate(sequence)]
        localizer.close()
        after = [k for k, (step, _) in enumerate(steps[3:]) if step.accepted]
        wrong = sum(1 for step, truth in steps if step.accepted and (transform_errors(step.pose, truth)[1] > WRONG[0]
                                                                     or transform_errors(step.pose, truth)[0] > WRONG[1]))
        rows.append((destination, after[0] + 1 if after else None, wrong))
    return rows


def street_case(work: Path, descriptor: str, destinations: list[int]) -> dict:
    config = configured(descriptor)
    drive, prior_map, _ = build_street(work / f"street_{descriptor}", STREET_SCANS)
    started = time.perf_counter()
    described = describe_submaps(prior_map, config)
    describe_s = time.perf_counter() - started
    started = time.perf_counter()
    localizer = Localizer(prior_map, described, config, LocalizeConfig(check_asynchronous=True))
    setup_s = time.perf_counter() - started
    scans = second_pass(drive, range(STREET_SCANS))
    figures = run_sequence(localizer, [s for s, _ in scans], [t for _, t in scans], 0.5)
    figures.update(describe_s=describe_s, setup_s=setup_s, submaps=len(described.submaps),
                   kidnaps=kidnaps(lambda: Localizer(prior_map, described, config), drive, destinations))
    return figures


def walk_case(work: Path, descriptor: str) -> dict:
    config = configured(descriptor)
    poses = read_poses(WALK / "poses.txt")
    files = sorted((WALK / "velodyne").glob("*.bin"))
    scans = [read_points(path) for path in files]
    held_out = list(range(0, len(scans), 5))
    mapped = [i for i in range(len(scans)) if i not in held_out]
    stamps = [10**9 + i * 500_000_000 for i in range(len(scans))]
    folder = work / f"walk_{descriptor}"
    write_clouds_bag(folder / "bag", [scans[i] for i in mapped], [stamps[i] for i in mapped])
    build = build_map(folder / "bag", config, poses=Trajectory([stamps[i] for i in mapped], poses[mapped]), voxel=0.1)
    write_map(folder / "map", build)
    prior_map = read_map(folder / "map")
    started = time.perf_counter()
    described = describe_submaps(prior_map, config)
    describe_s = time.perf_counter() - started
    held = {"fixes": 0, "wrong": 0, "seconds": [], "errors": [], "stages": []}
    for i in held_out:
        step = Localizer(prior_map, described, config).step(scans[i], stamps[i] * 1e-9)
        held["seconds"].append(step.timings["total"])
        if step.accepted:
            rotation, translation = transform_errors(step.pose, poses[i])
            held["fixes"] += 1
            held["wrong"] += int(translation > WRONG[0] or rotation > WRONG[1])
            held["errors"].append(translation)
            held["stages"].append(step.timings)
    started = time.perf_counter()
    localizer = Localizer(prior_map, described, config, LocalizeConfig(check_asynchronous=True))
    setup_s = time.perf_counter() - started
    figures = run_sequence(localizer, scans, list(poses), 0.5)
    figures.update(describe_s=describe_s, setup_s=setup_s, submaps=len(described.submaps), held=held,
                   held_out=len(held_out))
    return figures


def stage_text(stages: list[dict]) -> str:
    """Median seconds of each stage of the global fixes."""
    names = [name for name in ("describe", "rank", "register", "rivals", "tracking", "total") if any(name in s for s in stages)]
    return ", ".join(f"{name} {np.median([s.get(name, 0.0) for s in stages]):.2f}" for name in names) or "-"


def sequence_row(case: str, label: str, figures: dict) -> str:
    first = figures["first_fix"]
    latency = figures["tracking_ms"]
    errors = figures["errors"]
    return (f"| {case} | {label} | {figures['scans']} | {figures['poses']} ({figures['fixes']} fixes) | "
            f"{figures['wrong']} | {'-' if first is None else f'scan {first[0]}, {first[1]:.1f} s'} | "
            f"{percentile(latency, 50):.0f} / {percentile(latency, 95):.0f} / {max(latency, default=float('nan')):.0f} | "
            f"{percentile(errors, 50):.3f} / {percentile(errors, 95):.3f} / {max(errors, default=float('nan')):.3f} | "
            f"{stage_text(figures['fix_stages'])} |")


def table(header: list[str], rows: list[str]) -> list[str]:
    """A Markdown table: its ``header`` cells and its ``rows`` (each already ``| a | b |``)."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *rows, ""]


def held_row(descriptor: str, walk: dict) -> str:
    held = walk["held"]
    return (f"| {descriptor} | {held['fixes']} of {walk['held_out']} | {held['wrong']} | "
            f"{percentile(held['errors'], 50):.3f} / {max(held['errors'], default=float('nan')):.3f} | "
            f"{percentile(held['seconds'], 50):.1f} / {max(held['seconds']):.1f} | {stage_text(held['stages'])} |")


def markdown(results: dict) -> str:
    cases = [(descriptor, case, figures) for descriptor, by_case in results.items() for case, figures in by_case.items()]
    kidnapped = [(descriptor, figures["kidnaps"]) for descriptor, case, figures in cases if case == "street"]
    lines = ["# Localisation in a prior map", "",
             f"`{' '.join(['.venv/bin/python bench/localize.py', *sys.argv[1:]])}` "
             f"({time.strftime('%Y-%m-%d', time.gmtime())}, one torch thread, the 2 shared cores: read the times as "
             "upper figures). `dbenet` is the shipped outdoor model, `fpfh` the peer's FPFH + RANSAC global step, "
             "both with the same place ranking, gates and tracking; docs/LOCALIZATION.md reads the figures.", "",
             "## Scans in order (one Localizer, the check on its worker)", ""]
    lines += table(["case", "descriptor", "scans", "poses", "wrong fixes", "first fix (wall)",
                    "tracking latency p50 / p95 / max (ms)", "error p50 / p95 / max (m)", "global fix stages, median (s)"],
                   [sequence_row(case, descriptor, figures) for descriptor, case, figures in cases])
    lines += ["## Setup", ""] + table(["case", "descriptor", "submaps", "describe (s)", "Localizer() (s)"], [
        f"| {case} | {descriptor} | {figures['submaps']} | {figures['describe_s']:.1f} | {figures['setup_s']:.2f} |"
        for descriptor, case, figures in cases])
    lines += ["## Kidnaps on the street (3 scans from the start, then carried to scans K..K+2)", ""] + table(
        ["descriptor", "K: scans until relocalised (- : not within 3), wrong fixes"],
        [f"| {descriptor} | " + ", ".join(f"{k}: {'-' if after is None else after}, {wrong}" for k, after, wrong in rows)
         + " |" for descriptor, rows in kidnapped])
    lines += ["## The walk's held-out scans, each from an unknown pose (a new Localizer)", ""] + table(
        ["descriptor", "fixes", "wrong", "error p50 / max (m)", "time per scan p50 / max (s)",
         "stages of the fixes, median (s)"],
        [held_row(descriptor, figures) for descriptor, case, figures in cases if case == "walk"])
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--descriptors", nargs="*", default=["dbenet", "fpfh"], choices=["dbenet", "fpfh"])
    parser.add_argument("--cases", nargs="*", default=["street", "walk"], choices=["street", "walk"])
    parser.add_argument("--kidnaps", type=int, nargs="*", default=[8, 12, 16, 20], help="street scans kidnapped to")
    parser.add_argument("--out", type=Path, help="write the Markdown here")
    options = parser.parse_args()
    torch.set_num_threads(1)
    results: dict[str, dict[str, dict]] = {}
    with tempfile.TemporaryDirectory(prefix="localize_") as folder:
        for descriptor in options.descriptors:
            results[descriptor] = {}
            if "street" in options.cases:
                results[descriptor]["street"] = street_case(Path(folder), descriptor, options.kidnaps)
                print(f"{descriptor} street done", file=sys.stderr, flush=True)
            if "walk" in options.cases and WALK.is_dir():
                results[descriptor]["walk"] = walk_case(Path(folder), descriptor)
                print(f"{descriptor} walk done", file=sys.stderr, flush=True)
    text = markdown(results)
    print(text)
    if options.out:
        options.out.write_text(text)


if __name__ == "__main__":
    main()
