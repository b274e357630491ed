"""Benchmark: torch thread count and OpenMP wait policy for the descriptor network, on a quiet
machine and with one core kept busy by another process.

Each case runs in its own process (the OpenMP policy is read when torch loads): ``compute_features``
of the KITTI scan with the outdoor preset (shipped model, 0.3 m, about 20k voxels), one warm-up, then
the median of ``--repeats``. The reference of each load condition is 1 thread with the default
policy, measured in the same run; ``x ref`` above 1 is slower. The busy core is a Python busy loop
(another process wanting one CPU, as a robot's other nodes do).

    .venv/bin/python bench/threads.py --out docs/benchmarks/threads.md
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from dbenet_core.datasets.paths import shared_data_folder

ROOT = Path(__file__).resolve().parents[1]
SCAN = shared_data_folder() / "kitti" / "seq00_000000_000001" / "000000.bin"
POLICIES = {"default": None, "PASSIVE": "PASSIVE"}
CASE = """
import json, sys, time
import numpy as np, torch
torch.set_num_threads(int(sys.argv[1]))
from dbenet_core.features import compute_features
from dbenet_core.io import read_points
from dbenet_core.presets import preset
config, points = preset("outdoor"), read_points(sys.argv[2])
compute_features(points, config)
seconds = []
for _ in range(int(sys.argv[3])):
    started = time.perf_counter()
    compute_features(points, config)
    seconds.append(time.perf_counter() - started)
print(json.dumps(float(np.median(seconds))))
"""


def run_case(threads: int, policy: str | None, repeats: int) -> float:
    """Median seconds of one case in a fresh process with ``OMP_WAIT_POLICY`` = ``policy`` (None: unset)."""
    environment = {key: value for key, value in os.environ.items() if key != "OMP_WAIT_POLICY"}
    if policy is not None:
        environment["OMP_WAIT_POLICY"] = policy
    environment["PYTHONPATH"] = str(ROOT)
    completed = subprocess.run([sys.executable, "-c", CASE, str(threads), str(SCAN), str(repeats)],
                               capture_output=True, text=True, env=environment, check=True)
    return json.loads(completed.stdout.strip().splitlines()[-1])


def run(repeats: int) -> list[list[str]]:
    rows = []
    for load in ("idle", "one core busy"):
        busy = None
        if load != "idle":
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            time.sleep(1.0)
        try:
            results = {(threads, name): run_case(threads, policy, repeats)
                       for name, policy in POLICIES.items() for threads in (1, 2)}
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
        reference = results[(1, "default")]
        rows += [[load, name, str(threads), f"{seconds:.3f}", f"{seconds / reference:.2f}"]
                 for (threads, name), seconds in results.items()]
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if not SCAN.is_file():
        raise SystemExit(f"the shared KITTI scan is not at {SCAN}")
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows = run(args.repeats)
    header = ["load", "OMP_WAIT_POLICY", "torch threads", "features s", "x ref"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    text = (
        "# Threads benchmark: torch threads and OpenMP wait policy\n\n"
        f"Command: `.venv/bin/python bench/threads.py{' --out ' + str(args.out) if args.out else ''}` "
        f"({started}, {os.cpu_count()} cores shared with other work, load average before the run "
        f"{os.getloadavg()[0]:.1f}).\n\n"
        "`compute_features` of KITTI 000000 (outdoor preset, shipped model), median of "
        f"{args.repeats} runs per case, each case in its own process; `x ref`: time / the 1-thread "
        "default-policy time under the same load.\n\n"
        + "\n".join(lines) + "\n"
    )
    if args.out:
        args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
