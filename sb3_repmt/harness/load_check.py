"""Many runs on few cores: the protocol with more workers than cores gives the metrics of one
worker, with no run lost and none run twice, and how much memory that takes.

    python benchmarks/fault_load.py --out runs/fault_load --num-seeds 4 --workers 8

runs ``sb3-repmt reproduce --smoke`` twice (every method, ``--num-seeds`` seeds: 20 runs by
default): with ``--workers 1`` (the reference; ``--reference DIR`` reuses a finished one), then
with ``--workers N``, sampling the memory of the runner's whole process tree (the runner and
its workers) twice a second. It compares every run's evaluations and curves (wall times aside),
checks that each run was done exactly once (one ``done`` line, one entry in ``results.json``)
and writes ``<out>/fault_load.json``: the wall times, the peak memory (the largest sum over the
process tree, the largest single process) and the differences (none expected). Exits 1 when a
run differs, is missing or ran twice.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_repmt import algorithms
from sb3_repmt.harness.protocol import ProtocolConfig, read_json, run_dir

__all__ = ["ProcessTreeMemory", "compare_runs", "main", "run_reproduce"]

# What a run must match in the reference: its evaluations (the curves are compared apart).
_COMPARED = ("source", "id", "ood_before", "ood_after", "evaluations")


def _children() -> dict[int, list[int]]:
    """Every process's children, from ``/proc`` (Linux)."""
    tree: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        parent = int(stat.rsplit(")", 1)[1].split()[1])
        tree.setdefault(parent, []).append(int(entry.name))
    return tree


def _rss_bytes(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class ProcessTreeMemory:
    """Samples the resident memory of process ``pid`` and all its descendants every
    ``interval_s`` seconds in a thread, from ``/proc`` (Linux); ``peak_total`` is the largest
    sum seen, ``peak_process`` the largest single process, in bytes."""

    def __init__(self, pid: int, interval_s: float = 0.5) -> None:
        self.pid, self.interval_s = pid, interval_s
        self.peak_total = self.peak_process = self.peak_processes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def __enter__(self) -> ProcessTreeMemory:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()

    def sample(self) -> None:
        """Take one sample now."""
        tree, todo, pids = _children(), [self.pid], []
        while todo:
            pid = todo.pop()
            pids.append(pid)
            todo.extend(tree.get(pid, []))
        sizes = [_rss_bytes(pid) for pid in pids]
        self.peak_total = max(self.peak_total, sum(sizes))
        self.peak_process = max(self.peak_process, max(sizes, default=0))
        self.peak_processes = max(self.peak_processes, sum(size > 0 for size in sizes))

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.interval_s)


def run_reproduce(
    out: Path, methods: Sequence[str], seeds: int, workers: int
) -> tuple[float, str, ProcessTreeMemory]:
    """``sb3-repmt reproduce --smoke`` in a subprocess; returns its wall time, its stdout and
    the memory of its process tree.

    :raises RuntimeError: if the command fails (with its last lines).
    """
    argv = [sys.executable, "-m", "sb3_repmt", "reproduce", "--out", str(out), "--smoke"]
    argv += ["--methods", *methods, "--num-seeds", str(seeds), "--workers", str(workers)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    started = time.time()
    pipe = subprocess.PIPE
    process = subprocess.Popen(argv, stdout=pipe, stderr=pipe, text=True, env=env)
    with ProcessTreeMemory(process.pid) as memory:
        stdout, stderr = process.communicate()
    if process.returncode != 0:
        tail = "\n".join(stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"{' '.join(argv)} exited with {process.returncode}:\n{tail}")
    return time.time() - started, stdout, memory


def _curve(path: Path) -> list[dict[str, Any]]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]


def compare_runs(
    out: Path, reference: Path, runs: Sequence[tuple[str, int]], stdout: str
) -> list[str]:
    """What differs between the runs of two finished protocol folders, and any run of ``out``
    missing or done more than once (its ``done`` lines in ``stdout``, its entries in
    ``results.json``): one line each, none when all is well."""
    problems = []
    results = read_json(out / "results.json", ("runs", "unfinished"))
    results = results or {"runs": [], "unfinished": []}
    listed = [(r["method"], r["seed"]) for r in results["runs"]]
    if results["unfinished"]:
        problems.append(f"unfinished runs: {results['unfinished']}")
    for method, seed in runs:
        name = f"{method} seed {seed}"
        done = sum(line.startswith(f"done {name}:") for line in stdout.splitlines())
        times = listed.count((method, seed))
        if done != 1 or times != 1:
            problems.append(f"{name}: done {done} time(s), {times} in results.json")
        mine, theirs = run_dir(out, method, seed), run_dir(reference, method, seed)
        metrics = [read_json(folder / "metrics.json") for folder in (mine, theirs)]
        if metrics[0] is None or metrics[1] is None:
            problems.append(
                f"{name}: metrics.json missing in {mine if metrics[0] is None else theirs}"
            )
            continue
        problems += [
            f"{name}: {key} differs"
            for key in _COMPARED
            if metrics[0].get(key) != metrics[1].get(key)
        ]
        for stage in ("pretrain", "finetune"):
            file = f"curve_{stage}.jsonl"
            if _curve(mine / file) != _curve(theirs / file):
                problems.append(f"{name}: {file} differs")
    return problems


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (see the module's documentation); returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder of both protocols")
    parser.add_argument("--methods", nargs="+", default=algorithms.names())
    parser.add_argument("--num-seeds", type=int, default=4, help="seeds per method (default 4)")
    parser.add_argument("--workers", type=int, default=8, help="workers of the loaded run")
    parser.add_argument(
        "--reference", type=Path, help="a finished --workers 1 folder of the same runs to reuse"
    )
    args = parser.parse_args(argv)
    runs = ProtocolConfig.smoke(str(args.out), methods=args.methods, seeds=args.num_seeds).runs()
    report: dict[str, Any] = {"runs": len(runs), "workers": args.workers, "cpus": os.cpu_count()}
    reference = args.reference
    if reference is None:
        reference = args.out / "workers1"
        wall_s, _, memory = run_reproduce(reference, args.methods, args.num_seeds, 1)
        report["reference"] = {"wall_s": wall_s, "peak_total_mb": memory.peak_total / 2**20}
    loaded = args.out / f"workers{args.workers}"
    wall_s, stdout, memory = run_reproduce(loaded, args.methods, args.num_seeds, args.workers)
    report["loaded"] = {
        "wall_s": wall_s,
        "peak_total_mb": memory.peak_total / 2**20,
        "peak_process_mb": memory.peak_process / 2**20,
        "peak_processes": memory.peak_processes,
    }
    report["problems"] = compare_runs(loaded, reference, runs, stdout)
    (args.out / "fault_load.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 1 if report["problems"] else 0
