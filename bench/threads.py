"""Benchmark: torch thread count and OpenMP wait policy for the descriptor network, on a quiet
machine and with one core kept busy by another process.

Each case runs in its own process (torch's OpenMP, GNU libgomp, reads its environment when torch
loads): ``compute_features`` of the KITTI scan with the outdoor preset (shipped model, 0.3 m, about
20k voxels), one warm-up, then the median of ``--repeats``. Policies: libgomp's default (a thread
waiting at a barrier spins about 300k iterations, then sleeps), ``OMP_WAIT_POLICY=PASSIVE`` (sleeps
at once) and ``GOMP_SPINCOUNT`` between the two. ``x ref``: time / the 1-thread default-policy time
under the same load; ``busy / idle``: the case's time with one core busy over its own idle time;
``x best idle``: time / the fastest idle case. The busy core is a Python busy loop (another
process wanting one CPU, as a robot's other nodes do), started 1 s before its cases.

    .venv/bin/python bench/threads.py [--repeats 4] [--rounds 2] --out docs/benchmarks/threads.md
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402

SCAN = shared_data_folder() / "kitti" / "seq00_000000_000001" / "000000.bin"
POLICIES = {"default": {}, "PASSIVE": {"OMP_WAIT_POLICY": "PASSIVE"}, "GOMP_SPINCOUNT=10000": {"GOMP_SPINCOUNT": "10000"},
            "GOMP_SPINCOUNT=1000": {"GOMP_SPINCOUNT": "1000"}}
CASES = [(1, "default")] + [(2, name) for name in POLICIES]
"""(torch threads, policy): with one thread no OpenMP thread waits, so the policy cannot matter."""
OPENMP_VARIABLES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
CASE = """
import json, sys, time
import numpy as np, torch
torch.set_num_threads(int(sys.argv[1]))
from dbenet_core.features import compute_features
from dbenet_core.io import read_points
from dbenet_core.presets import preset
config, points = preset("outdoor"), read_points(sys.argv[2])
compute_features(points, config)
seconds, cpu = [], []
for _ in range(int(sys.argv[3])):
    started, cpu_started = time.perf_counter(), time.process_time()
    compute_features(points, config)
    seconds.append(time.perf_counter() - started)
    cpu.append(time.process_time() - cpu_started)
print(json.dumps([float(np.median(seconds)), float(np.median(cpu))]))
"""


@contextlib.contextmanager
def busy_core(active: bool = True) -> Iterator[None]:
    """While ``active``, another process spins on one core (started 1 s before the work)."""
    if not active:
        yield
        return
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    time.sleep(1.0)
    try:
        yield
    finally:
        spinner.kill()
        spinner.wait()


def emit(text: str, out: Path | None) -> None:
    """Print a report, and write it to ``out`` when given."""
    if out:
        out.write_text(text)
    print(text)


def run_case(threads: int, policy: dict[str, str], repeats: int) -> tuple[float, float]:
    """Median wall and CPU seconds (all the process's threads) of one case in a fresh process with
    the OpenMP variables ``policy`` (the others unset)."""
    environment = {key: value for key, value in os.environ.items() if key not in OPENMP_VARIABLES}
    environment.update(policy, PYTHONPATH=str(ROOT))
    completed = subprocess.run([sys.executable, "-c", CASE, str(threads), str(SCAN), str(repeats)],
                               capture_output=True, text=True, env=environment, check=True)
    return json.loads(completed.stdout.strip().splitlines()[-1])


def run(repeats: int, rounds: int) -> list[list[str]]:
    """Table rows: every (load, policy, threads) case with its seconds and ratios. The cases and
    loads take turns, ``rounds`` times, so that a change of the machine's other load falls on
    all of them; each figure is the median over the rounds."""
    runs: dict[tuple[str, int, str], list[tuple[float, float]]] = {}
    for _ in range(rounds):
        for load in ("idle", "one core busy"):
            with busy_core(load != "idle"):
                for threads, name in CASES:
                    runs.setdefault((load, threads, name), []).append(run_case(threads, POLICIES[name], repeats))
                    print(load, name, threads, "threads:", runs[load, threads, name][-1], file=sys.stderr, flush=True)
    results = {key: (statistics.median(w for w, _ in values), statistics.median(c for _, c in values))
               for key, values in runs.items()}
    best_idle = min(seconds for (load, *_), (seconds, _) in results.items() if load == "idle")
    rows = []
    for (load, threads, name), (seconds, cpu) in results.items():
        reference = results[load, 1, "default"][0]
        rows.append([load, name, str(threads), f"{seconds:.3f}", f"{cpu:.3f}", f"{seconds / reference:.2f}",
                     f"{seconds / results['idle', threads, name][0]:.2f}", f"{seconds / best_idle:.2f}"])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=2, help="turns of every case and load")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if not SCAN.is_file():
        raise SystemExit(f"the shared KITTI scan is not at {SCAN}")
    started, load = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), os.getloadavg()[0]
    rows = run(args.repeats, args.rounds)
    header = ["load", "OpenMP policy", "torch threads", "features s", "CPU s", "x ref", "busy / idle", "x best idle"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    text = (
        "# Threads benchmark: torch threads and OpenMP wait policy\n\n"
        f"Command: `.venv/bin/python bench/threads.py --repeats {args.repeats} --rounds {args.rounds}"
        f"{' --out ' + str(args.out) if args.out else ''}` ({started}, {os.cpu_count()} cores shared with other work, "
        f"load average {load:.1f} before the run, {os.getloadavg()[0]:.1f} after).\n\n"
        "`compute_features` of KITTI 000000 (outdoor preset, shipped model), median of "
        f"{args.repeats} runs per case, each case in its own process, {args.rounds} rounds of every case and load "
        "in turn (median over the rounds); `CPU s`: the process's CPU seconds per description (all its threads: "
        "a waiting thread that spins counts); `x ref`: time / the 1-thread "
        "default-policy time under the same load; `busy / idle`: the case's time over its idle time; "
        "`x best idle`: time / the fastest idle case.\n\n"
        + "\n".join(lines) + "\n"
    )
    emit(text, args.out)


if __name__ == "__main__":
    main()
