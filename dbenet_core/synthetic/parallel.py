"""Data sets generated in parallel processes and streamed to disk, scene by scene.

Item k of a set (indoor room k, LiDAR sequence k) depends only on (seed, k): the same files come out
whatever the number of workers. Each worker writes its item as soon as it is made (3DMatch FCGF
training or test layout; KITTI odometry layout) and then a marker ``synth.json`` holding the item's
settings; a re-run skips items whose marker matches, so an interrupted set resumes where it stopped.
"""

from __future__ import annotations

import json
import multiprocessing
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.options import check_count

MARKER = "synth.json"
SITE_SENSORS = {"street": ("hdl64", "hdl32", "vlp32", "vlp16"), "industrial": ("os0-64", "os0-64", "hdl32", "vlp16")}


@dataclass
class ItemSummary:
    """What one item of a set produced: its ``name``, the clouds written and their mean point count,
    the pairs written (indoor) and the seconds it took (0 when it was already on disk)."""

    name: str
    clouds: int
    mean_points: float
    pairs: int
    seconds: float
    settings: dict[str, Any]


def _marker_matches(folder: Path, settings: dict[str, Any]) -> bool:
    """Whether ``folder`` holds a finished item made with ``settings``; raises when it holds another one."""
    marker = folder / MARKER
    if not marker.is_file():
        return False
    stored = json.loads(marker.read_text())
    if stored.get("settings") != json.loads(json.dumps(settings)):
        raise SyntheticError(f"{folder} holds a synthetic item made with other settings ({stored.get('settings')}); "
                             "write into an empty folder or repeat the same command")
    return True


def _write_marker(folder: Path, summary: ItemSummary) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MARKER).write_text(json.dumps(asdict(summary), indent=1))


def indoor_item(task: dict[str, Any]) -> ItemSummary:
    """Generate and write indoor room ``task["index"]`` (a worker's job; see :func:`synthesize_indoor`)."""
    from dbenet_core.synthetic.fragments import generate_indoor_scene, scene_name
    from dbenet_core.synthetic.writers import write_threedmatch_test, write_threedmatch_train

    out, seed, index = Path(task["out"]), task["seed"], task["index"]
    name = scene_name(seed, index)
    settings = {"seed": seed, "index": index, "fragments": task["fragments"], "layout": task["layout"], **task["options"]}
    folder = out / "fragments" / name if task["layout"] == "test" else out / "markers" / name
    if _marker_matches(folder, settings):
        return ItemSummary(**{**json.loads((folder / MARKER).read_text()), "seconds": 0.0})
    start = time.perf_counter()
    scene = generate_indoor_scene(name, task["fragments"], seed, stream=index, **task["options"])
    if task["layout"] == "train":
        pairs = len(write_threedmatch_train(scene.fragments, out))
    else:
        pairs = sum(len(write_threedmatch_test(scene.fragments, out, benchmark, allow_empty=True))
                    for benchmark in ("3DMatch", "3DLoMatch"))
    if task.get("preview"):
        from dbenet_core.synthetic.preview import save_fragment_preview

        save_fragment_preview(scene.fragments[0], task["preview"])
    summary = ItemSummary(name, len(scene.fragments), float(np.mean([len(f.points) for f in scene.fragments])), pairs,
                          time.perf_counter() - start, settings)
    _write_marker(folder, summary)
    return summary


def lidar_item(task: dict[str, Any]) -> ItemSummary:
    """Generate and write LiDAR sequence ``task["index"]`` (a worker's job; see :func:`synthesize_lidar`)."""
    from dbenet_core.synthetic.walk import generate_lidar_sequence
    from dbenet_core.synthetic.writers import check_kitti_destination, write_kitti_sequence

    out, seed, index = Path(task["out"]), task["seed"], task["index"]
    name = f"{task['first_sequence'] + index:02d}"
    choice = np.random.default_rng([seed, index, 1])  # the mixed site and sensor of this sequence
    site = task["site"] if task["site"] != "mixed" else str(choice.choice(list(SITE_SENSORS)))
    sensor = task["sensor"] if task["sensor"] != "mixed" else str(choice.choice(SITE_SENSORS[site]))
    settings = {"seed": seed, "index": index, "scans": task["scans"], "site": site, "sensor": sensor, **task["options"]}
    folder = out / "sequences" / name
    if _marker_matches(folder, settings):
        return ItemSummary(**{**json.loads((folder / MARKER).read_text()), "seconds": 0.0})
    check_kitti_destination(out, name)
    start = time.perf_counter()
    drive = generate_lidar_sequence(site, sensor, task["scans"], seed=seed, stream=index, **task["options"])
    write_kitti_sequence(drive, out, name)
    if task.get("preview"):
        from dbenet_core.synthetic.preview import save_scan_preview

        save_scan_preview(drive.scans[0], task["preview"])
    summary = ItemSummary(name, len(drive.scans), float(np.mean([len(s) for s in drive.scans])), 0,
                          time.perf_counter() - start, settings)
    _write_marker(folder, summary)
    return summary


def _quiet_worker() -> None:
    """A worker's tqdm uses a thread lock: its default process lock would leak a semaphore at exit."""
    tqdm.set_lock(threading.RLock())


def run_items(job: Callable[[dict[str, Any]], ItemSummary], tasks: list[dict[str, Any]], workers: int,
              progress: bool = False) -> list[ItemSummary]:
    """Run ``job`` on every task in ``workers`` spawned processes (inline for one); summaries in task order."""
    workers = check_count("workers", workers)
    if workers == 1 or len(tasks) == 1:
        summaries = [job(task) for task in tqdm(tasks, desc="items", unit="item", disable=not progress)]
    else:
        context = multiprocessing.get_context("forkserver")  # workers forked from a clean server that
        context.set_forkserver_preload(["dbenet_core.synthetic.parallel", "dbenet_core.synthetic.walk",
                                        "dbenet_core.synthetic.fragments"])  # has imported these once
        with context.Pool(min(workers, len(tasks)), initializer=_quiet_worker) as pool:
            summaries = list(tqdm(pool.imap_unordered(job, tasks), total=len(tasks), desc="items", unit="item",
                                  disable=not progress))
    order = {task["index"]: position for position, task in enumerate(tasks)}
    return sorted(summaries, key=lambda summary: order[summary.settings["index"]])


def synthesize_indoor(out: Path | str, scenes: int, seed: int = 0, workers: int = 1, fragments: int = 8,
                      layout: str = "train", preview: Path | str | None = None, progress: bool = False,
                      **options) -> list[ItemSummary]:
    """Write ``scenes`` rooms of ``fragments`` fragments each under ``out`` in the 3DMatch ``layout``
    ("train": FCGF npz + pair lists; "test": ply fragments + gt.log / gt.info for 3DMatch and
    3DLoMatch). ``options`` as for :func:`fragments.generate_indoor_scene`."""
    if layout not in ("train", "test"):
        raise SyntheticError(f"layout must be 'train' or 'test', got {layout!r}")
    check_count("fragments", fragments)
    check_count("seed", seed, minimum=0)
    tasks = [{"out": str(out), "seed": seed, "index": k, "fragments": fragments, "layout": layout, "options": options,
              "preview": str(preview) if preview and k == 0 else None} for k in range(check_count("scenes", scenes))]
    return run_items(indoor_item, tasks, workers, progress)


def synthesize_lidar(out: Path | str, sequences: int, seed: int = 0, workers: int = 1, scans: int = 100,
                     site: str = "street", sensor: str = "hdl64", first_sequence: int = 0,
                     preview: Path | str | None = None, progress: bool = False, **options) -> list[ItemSummary]:
    """Write ``sequences`` LiDAR sequences of ``scans`` scans under ``out`` (KITTI odometry layout,
    names ``first_sequence`` onward). ``site``: "street", "industrial" or "mixed"; ``sensor``: a
    :data:`lidar_models.LIDAR_MODELS` key or "mixed" (drawn per sequence from :data:`SITE_SENSORS`).
    ``options``: :class:`SpinningLidar` overrides."""
    from dbenet_core.synthetic.lidar_models import LIDAR_MODELS

    if site not in (*SITE_SENSORS, "mixed"):
        raise SyntheticError(f"unknown site {site!r}; expected one of {[*SITE_SENSORS, 'mixed']}")
    if sensor not in (*LIDAR_MODELS, "mixed"):
        raise SyntheticError(f"unknown LiDAR model {sensor!r}; expected one of {[*LIDAR_MODELS, 'mixed']}")
    check_count("scans", scans)
    check_count("seed", seed, minimum=0)
    tasks = [{"out": str(out), "seed": seed, "index": k, "scans": scans, "site": site, "sensor": sensor,
              "first_sequence": check_count("first_sequence", first_sequence, minimum=0), "options": options,
              "preview": str(preview) if preview and k == 0 else None} for k in range(check_count("sequences", sequences))]
    return run_items(lidar_item, tasks, workers, progress)
