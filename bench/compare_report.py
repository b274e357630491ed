"""Report rendering of bench/compare.py: Markdown sections, ratios, the scaling plot and the
before / after comparison with a baseline run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dbenet_core.evaluation.metrics import KITTI_MAX_RRE_DEG, KITTI_MAX_RTE, PAIR_MAX_ROTATION_DEG, PAIR_MAX_TRANSLATION
from compare_cases import SCALING_JITTER
from compare_common import GICP_DISTANCE


def plot_scaling(rows: list[dict[str, Any]], path: Path) -> None:
    """Latency and peak memory against input points, one line per method, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    figure, (latency, memory) = pyplot.subplots(1, 2, figsize=(10, 4))
    for method in dict.fromkeys(row["method"] for row in rows):
        own = [row for row in rows if row["method"] == method]
        points = [row["input_points"] for row in own]
        latency.semilogy(points, [row["frame_latency_s"] for row in own], marker="o", label=method)
        memory.plot(points, [row["peak_rss_mib"] - row["rss_before_mib"] for row in own], marker="o", label=method)
    latency.set(xlabel="input points per scan", ylabel="odometry-frame latency (s)", title="KITTI 1->0, outdoor preset")
    memory.set(xlabel="input points per scan", ylabel="peak RSS added by the registration (MiB)",
               title="peak memory (one process per case)")
    for axes in (latency, memory):
        axes.grid(True, alpha=0.3)
        axes.legend()
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    pyplot.close(figure)


def table(header: list[str], rows: list[list[Any]]) -> str:
    """A Markdown table; floats with three decimals, None as a dash."""
    def cell(value: Any) -> str:
        if value is None:
            return "-"
        return f"{value:.3f}" if isinstance(value, float) else str(value)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(value) for value in row) + " |" for row in rows]
    return "\n".join(lines)


def percent(rate: float | None) -> str:
    return "-" if rate is None else f"{100.0 * rate:.0f} %"


def slower_sentences(ratios: dict[str, float], reference: str, where: str) -> list[str]:
    """Plain statements of every method faster than the reference (ratio < 1)."""
    faster = sorted((ratio, method) for method, ratio in ratios.items() if method != reference and ratio < 1.0)
    return [f"- {where}: {reference} is **{1.0 / ratio:.1f}x slower** than {method} "
            f"(median per-case ratio {ratio:.3f})." for ratio, method in faster]


def pair_section(outcomes: list[dict[str, Any]], ratios: dict[str, float], reference: str) -> str:
    """Tables of the real pairs (outcomes as :class:`Outcome` dicts): every outcome, the median
    ratios, then the stages of the descriptor methods."""
    reference_seconds = {item["case"]: item["seconds"] for item in outcomes if item["method"] == reference}
    rows = [[item["case"], item["method"], item["seconds"], ratios_of(item, reference_seconds),
             item["rotation_error_deg"], item["translation_error"], yes_no(item["success"]), yes_no(item["accepted"]),
             seed_counts(item)] for item in outcomes]
    described = [item for item in outcomes if item["method"] in ("dbenet", "fpfh")]
    stage_names = list(dict.fromkeys(key for item in described for key in item["stages"]))
    stages = [[item["case"], item["method"]] + [item["stages"].get(name) for name in stage_names] for item in described]
    return "\n\n".join([
        table(["pair", "method", "time s", f"x {reference}", "RE deg", "TE m", "success", "accepted",
               "success / accepted over seeds"], rows),
        f"Median per-pair time ratio to {reference} (below 1: faster than {reference}) and successes:",
        table(["method", f"median time / {reference}", "successes"], [
            [method, ratios.get(method), f"{sum(item['success'] for item in own)} / {len(own)}"]
            for method, own in by_method(outcomes).items()]),
        "Stages (seconds, medians; `features` = both clouds; the network's parts are summed over both clouds):",
        table(["pair", "method"] + stage_names, stages),
    ])


def by_method(outcomes: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Outcome dicts grouped by method, in order of first appearance."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for item in outcomes:
        groups.setdefault(item["method"], []).append(item)
    return groups


def ratios_of(item: dict[str, Any], reference_seconds: dict[str, float]) -> float | None:
    """An outcome's time over the reference's on the same case (None for the identity and where
    the reference did not run)."""
    if item["method"] == "identity" or item["case"] not in reference_seconds:
        return None
    return item["seconds"] / reference_seconds[item["case"]]


def seed_counts(item: dict[str, Any]) -> str | None:
    """``successes / accepted of seeds`` of a descriptor method's outcome (None for the others)."""
    if item.get("seeds") is None:
        return None
    return f"{item['seed_successes']} / {item['seed_accepted']} of {item['seeds']}"


def yes_no(flag: bool | None) -> str | None:
    return None if flag is None else ("yes" if flag else "no")


def drive_section(summaries: dict[str, dict[str, Any]], ratios: dict[str, float], reference: str,
                  stages: dict[str, float]) -> str:
    """Table of the drive: frame times, ratios, success, acceptance, ATE / RPE; then the reference's stages."""
    rows = [[method, item["count"], item["median_s"], item["p95_s"], ratios.get(method), percent(item["success_rate"]),
             percent(item["accepted_rate"]), item.get("ate_rmse"), item.get("rpe_translation_rmse"),
             item.get("rpe_rotation_rmse_deg")] for method, item in summaries.items()]
    header = ["method", "frames", "median frame s", "p95 frame s", f"median x {reference}", "pair success", "accepted",
              "ATE RMSE m", "RPE m/frame", "RPE deg/frame"]
    stage_rows = [[name, value] for name, value in stages.items()]
    return "\n\n".join([table(header, rows), f"Median stages of a {reference} odometry frame (seconds; `features`: "
                        "the new scan's; `total`: `register()` on the features; `frame`: the whole call):",
                        table(["stage", "median s"], stage_rows)])


def scaling_section(rows: list[dict[str, Any]]) -> str:
    """Table of the scaling cases."""
    body = [[row["method"], f"{100 * row['fraction']:.0f} %", row["input_points"], row["keypoints"],
             row["frame_latency_s"], row["latency_s"], row["rss_before_mib"], row["peak_rss_mib"],
             row["peak_rss_mib"] - row["rss_before_mib"]] for row in rows]
    return table(["method", "of the scan", "input points", "source keypoints", "frame latency s", "pair latency s",
                  "RSS before MiB", "peak RSS MiB", "added MiB"], body)


def markdown(report: dict[str, Any], baseline: dict[str, Any] | None = None) -> str:
    """The whole report as Markdown (with a before / after section when ``baseline`` is given)."""
    pair_reference, drive_reference, machine = report["pair_reference"], report["drive_reference"], report["machine"]
    versions = ", ".join(f"{name} {version}" for name, version in report["versions"].items())
    dbenet_line = f"dbenet models: {report['models']}."
    if report["dbenet_missing"] is not None:
        dbenet_line += (f" **Not available**: {report['dbenet_missing']}. Ratios on those cases are taken against "
                        "FPFH when no dbenet model ran in the section, else left out.")
    slower = (slower_sentences(report["pair_ratios"], pair_reference, "real pairs")
              + slower_sentences(report["drive_ratios"], drive_reference, "drive frames"))
    return "\n\n".join([
        "# dbenet against its peers: time and accuracy on 2 CPU cores",
        f"Command: `{report['command']}`",
        f"Machine: {machine['cpu']}, {machine['cores']} CPU cores shared with other work, no GPU, "
        f"{machine['threads']} threads for every method; Python {machine['python']}; {versions}. "
        f"Started {report['started']}, took {report['wall_s']:.0f} s.",
        dbenet_line,
        f"Success: indoor RE < {PAIR_MAX_ROTATION_DEG:g} deg and TE < {PAIR_MAX_TRANSLATION:g} m; KITTI and drive "
        f"pairs RTE < {KITTI_MAX_RTE:g} m and RRE < {KITTI_MAX_RRE_DEG:g} deg (the KITTI criterion). Consecutive scans move about 1 m, so the `identity` row (no registration) already meets the "
        "outdoor criterion: read the errors, ATE and RPE, not only the success rate. Ratios are per pair (per frame "
        f"on the drive) `time / time of the reference` (real pairs: {pair_reference}, drive: {drive_reference}), "
        "then the median; below 1 the method is faster than the reference.",
        "## Where the reference is slower",
        "\n".join(slower) or "- The reference is not slower than any peer here.",
        *(["## Before and after", baseline_section(report, baseline)] if baseline is not None else []),
        "## Real pairs",
        "Pair mode: every method starts from the raw points of both clouds (dbenet / FPFH: `register()` with the "
        "preset's RANSAC; small_gicp: `preprocess_points` of both at the preset voxel + `align`, GICP, correspondences "
        f"within {GICP_DISTANCE['indoor']} m indoor / {GICP_DISTANCE['outdoor']} m outdoor). Runs per pair: "
        f"{report['repeats']} (median); `success / accepted over seeds` repeats the registration with keypoint-sampling "
        f"and RANSAC seeds 0 .. {report['ransac_seeds'] - 1} on the same features. The KITTI reference is the ICP-refined `T_velo1_to_velo0_icp.txt`; the "
        "ground-truth rotations are projected onto SO(3).",
        pair_section(report["pair_outcomes"], report["pair_ratios"], pair_reference),
        f"## Synthetic drive ({report['scans']} scans, seed {report['seed']})",
        "Odometry mode, per frame: dbenet / FPFH `Odometry.register_frame` (one new scan described, the previous "
        "accepted scan's features reused, constant-velocity prior); small_gicp scan-to-scan with the previous scan's "
        "preprocessing reused (identity guess, chained into a trajectory; the 30 deg guess is scored per pair only); "
        "KISS-ICP `register_frame` (scan-to-map, deskew off). ATE after SE(3) alignment; RPE over 1 frame.",
        drive_section(report["drive_summaries"], report["drive_ratios"], drive_reference,
                      report["drive_reference_stages"]),
        "### The node's code path: `replay` over the drive as a rosbag2",
        "The same drive written in the KITTI layout, converted by `kitti2bag` and replayed offline with "
        "`dbenet_ros.replay.replay` (outdoor preset, this run's torch threads; the node's YAML uses 1): bag reading, "
        "PointCloud2 decoding, `Odometry`, and every output message written to a bag. Latency: per frame, from the "
        "decoded cloud to the written outputs.",
        replay_section(report["replay"]),
        "## Scaling of the outdoor pipeline (KITTI 1->0)",
        "Both scans subsampled (seeded) to 25 / 50 % or stacked with a copy jittered by "
        f"{100 * SCALING_JITTER:.0f} cm (200 %). Each case runs in its own subprocess; peak RSS is that process's "
        "peak resident set (`VmHWM`; `ru_maxrss` of a subprocess inherits the parent's peak), imports and model "
        "included; `RSS before` is the peak just before the registration. Frame "
        "latency: the new scan's features + matching + RANSAC (+ refinement), the target's features reused. "
        "One run per case (no warm-up).",
        f"![scaling]({report['plot']})",
        scaling_section(report["scaling"]),
    ]) + "\n"


def replay_section(replays: dict[str, dict[str, Any]]) -> str:
    """Table of the offline replays of the drive bag: per-frame latency and trajectory errors."""
    rows = [[method, item["counts"]["frames"], item["counts"]["accepted"], item["counts"]["rejected"],
             item["latency"]["p50_ms"], item["latency"]["p95_ms"], item["latency"]["max_ms"],
             (item.get("ate_m") or {}).get("rmse"), (item.get("rpe_translation_m") or {}).get("rmse")]
            for method, item in replays.items()]
    return table(["method", "frames", "accepted", "rejected", "latency p50 ms", "latency p95 ms", "latency max ms",
                  "ATE RMSE m", "RPE m/frame"], rows)


def speedup(before: float | None, after: float | None) -> str | None:
    """``before / after`` as ``N.Nx`` (None when either is missing or after is zero)."""
    if before is None or after is None or after <= 0.0:
        return None
    return f"{before / after:.1f}x"


def change(before: Any, after: Any, digits: int = 3) -> str:
    """``before -> after`` with numbers at ``digits`` decimals and ``-`` for a missing value."""
    def text(value: Any) -> str:
        if value is None:
            return "-"
        return f"{value:.{digits}f}" if isinstance(value, float) else str(value)

    return f"{text(before)} -> {text(after)}"


def baseline_section(report: dict[str, Any], baseline: dict[str, Any]) -> str:
    """Before / after tables of the descriptor methods against an earlier run's report: real-pair
    stages and success, drive frame times and ATE, the reference's frame stages and the scaling
    cases; whatever the baseline lacks shows as ``-``."""
    def keyed(outcomes: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
        return {(item["case"], item["method"]): item for item in outcomes if item["method"] in ("dbenet", "fpfh")}

    old = keyed(baseline.get("pair_outcomes", []))
    stage_names = ("features", "matching", "ransac", "refine", "total")
    pair_rows = []
    for key, item in keyed(report["pair_outcomes"]).items():
        before = old.get(key, {})
        errors = [f"{entry['rotation_error_deg']:.2f} / {entry['translation_error']:.3f}" if entry else None
                  for entry in (before, item)]
        pair_rows.append([key[0], key[1]]
                         + [change(before.get("stages", {}).get(name), item["stages"].get(name)) for name in stage_names]
                         + [speedup(before.get("seconds"), item["seconds"]),
                            change(yes_no(before.get("success")), yes_no(item["success"])), change(*errors)])
    old_drive = baseline.get("drive_summaries", {})
    drive_rows = [[method, change(old_drive.get(method, {}).get("median_s"), item["median_s"]),
                   speedup(old_drive.get(method, {}).get("median_s"), item["median_s"]),
                   change(old_drive.get(method, {}).get("p95_s"), item["p95_s"]),
                   change(old_drive.get(method, {}).get("ate_rmse"), item.get("ate_rmse")),
                   change(percent(old_drive.get(method, {}).get("accepted_rate")), percent(item["accepted_rate"]))]
                  for method, item in report["drive_summaries"].items() if method in ("dbenet", "fpfh")]
    old_stages = baseline.get("drive_reference_stages", {})
    stage_rows = [[name, old_stages.get(name), value, speedup(old_stages.get(name), value)]
                  for name, value in report["drive_reference_stages"].items()]
    old_scaling = {(row["method"], row["fraction"]): row for row in baseline.get("scaling", [])}
    scaling_rows = []
    for row in report["scaling"]:
        before = old_scaling.get((row["method"], row["fraction"]), {})
        scaling_rows.append([row["method"], f"{100 * row['fraction']:.0f} %",
                             change(before.get("frame_latency_s"), row["frame_latency_s"]),
                             speedup(before.get("frame_latency_s"), row["frame_latency_s"]),
                             change(before.get("peak_rss_mib"), row["peak_rss_mib"], digits=0)])
    return "\n\n".join([
        f"Baseline: the run of {baseline.get('started', '?')} (`{baseline.get('command', '?')}`), same machine; "
        "`before -> after` in seconds unless marked. Speed-ups are of whole-call times; the machine's load differs "
        "between the runs.",
        "Real pairs (stages in seconds, `features` = both clouds):",
        table(["pair", "method"] + [f"{name} s" for name in stage_names] + ["speed-up", "success", "RE deg / TE m"],
              pair_rows),
        "Drive (odometry frames):",
        table(["method", "median frame s", "speed-up", "p95 frame s", "ATE RMSE m", "accepted"], drive_rows),
        f"Median stages of a {report['drive_reference']} odometry frame:",
        table(["stage", "before s", "after s", "speed-up"], stage_rows),
        "Scaling cases (KITTI 1->0, frame latency s; peak RSS MiB):",
        table(["method", "of the scan", "frame latency s", "speed-up", "peak RSS MiB"], scaling_rows),
    ])
