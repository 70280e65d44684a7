"""Show that two commits give bit-identical protocol results at the shipped defaults.

    python benchmarks/check_same_results.py --old REV [--new HEAD] [--out runs/same_results]
        [--seed 0] [--workers 2]

For each commit: a detached ``git worktree`` of it in a temporary folder (removed at the end,
also on error), and there, in a subprocess with ``PYTHONPATH=<worktree>:<worktree>/envs`` (the
worktree's ``sb3_repmt`` and ``multitask_quad`` are imported, not the editable install: checked
from their ``__file__`` first),

    python -m sb3_repmt reproduce --smoke --out <out>/<old|new>_<commit> --seeds <seed>, \
        --workers N

with the seed in the form that commit's ``reproduce`` takes, read from its ``--help``
(:func:`seed_arguments`): ``--seeds 0,`` is the list [0] wherever ``--seeds`` takes a list (a
bare ``--seeds 0`` meant zero seeds in 1.0 and is refused since ``--num-seeds`` came); the first
protocol commits took only a number of seeds, and there ``--seeds 1`` runs seed 0 (no other seed
runs alone). A folder of that name left by an earlier call is removed first, so that the
protocol does not resume from it.

Then every value is compared exactly: per run (method, seed), read from its run folder
(``metrics.json``, the curves, SB3's training logs), its suites (``source``, ``id``,
``ood_before``, ``ood_after``), learning curves, training logs and recorded settings, and of
``results.json`` the report's ``intervals``, ``controller``, ``hyperparameters`` and
``config``. A value only the new commit has (what it added: episode records, another scoring's
evaluation, the per-task fine-tuning) is counted as added, not compared; one only the old
commit has differs. Wall-clock timings, the versions (platform, package versions) and the keys
that name a folder (``out``, ``conf_dir``, ``merged_from``) are left out
(:data:`IGNORED_KEYS`). The tensors of every ``.pth`` in each run's ``pretrained.zip`` and
``finetuned.zip`` (the policy's parameters in ``policy.pth``, the optimizers' states,
``pytorch_variables.pth``; with ``torch.equal``) and the arrays of ``ood_after_paths.npz`` (the
evaluation trajectories) are compared too.

Prints one row per method and stage (values compared, values that differ, the largest absolute
difference), then ``SAME`` (exit status 0) or ``DIFFERENT`` (1); writes the comparison, with the
first differences of each group, to ``<out>/comparison.json``. A failure to run a commit exits
with status 2.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

# Keys left out at any depth of results.json: wall-clock times, the host's versions, paths, and
# the record of a report rebuilt from a report folder.
IGNORED_KEYS = frozenset(
    {
        "timings",
        "wall_s",
        "wall_s_last_call",
        "versions",
        "out",
        "conf_dir",
        "merged_from",
        "rebuilt",
        "source_versions",
    }
)
# Report keys keyed by method: each method's part is compared in that method's rows.
PER_METHOD_KEYS = ("hyperparameters", "intervals")
GLOBAL = "(all)"
MODEL_FILES = ("pretrained.zip", "finetuned.zip")
PATHS_FILE = "ood_after_paths.npz"
MAX_LISTED = 20  # differences listed per group in comparison.json
PROBE = (
    "import multitask_quad, sb3_repmt; print(sb3_repmt.__file__); print(multitask_quad.__file__)"
)


class Missing:
    """Stands for a value that one side does not have."""

    def __repr__(self) -> str:
        return "<missing>"


MISSING = Missing()


@dataclass
class Group:
    """The comparison of one method, seed (None: not per seed) and stage."""

    method: str
    seed: int | None
    stage: str
    compared: int = 0
    differ: int = 0
    added: int = 0  # values only the new commit has (what it added), not counted as different
    max_abs_diff: float | None = None  # over numeric differences; None: there are none
    differences: list[dict[str, Any]] = field(default_factory=list)

    def record(self, path: str, count: int, differ: int, diff: float | None, note: Any) -> None:
        """Count ``count`` values at ``path``, ``differ`` of them different."""
        self.compared += count
        self.differ += differ
        if differ and diff is not None:
            self.max_abs_diff = diff if self.max_abs_diff is None else max(self.max_abs_diff, diff)
        if differ and len(self.differences) < MAX_LISTED:
            self.differences.append({"path": path, "differ": differ, **note})


def flatten(data: Any, prefix: str = "", ignored: frozenset[str] = frozenset()) -> dict[str, Any]:
    """The leaves of nested dicts and lists by path (``a.b[2].c``), keys in ``ignored`` left out
    at any depth; tensors, arrays and empty dicts and lists are leaves."""
    if isinstance(data, dict | list | tuple) and not data:
        return {prefix: data}
    if isinstance(data, dict):
        leaves: dict[str, Any] = {}
        for key, value in data.items():
            if str(key) not in ignored:
                leaves.update(flatten(value, f"{prefix}.{key}" if prefix else str(key), ignored))
        return leaves
    if isinstance(data, list | tuple):
        leaves = {}
        for i, value in enumerate(data):
            leaves.update(flatten(value, f"{prefix}[{i}]", ignored))
        return leaves
    return {prefix: data}


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _shown(value: Any) -> Any:
    """A scalar as JSON can hold it."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else repr(value)
    return repr(value)


def compare_scalar(group: Group, path: str, old: Any, new: Any) -> None:
    """One value: equal when of the same type and equal (NaN equals NaN)."""
    same = type(old) is type(new) and (
        old == new or (isinstance(old, float) and math.isnan(old) and math.isnan(new))
    )
    diff = abs(new - old) if not same and _is_number(old) and _is_number(new) else None
    group.record(path, 1, 0 if same else 1, diff, {"old": _shown(old), "new": _shown(new)})


def _as_array(value: torch.Tensor | np.ndarray) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def compare_arrays(group: Group, path: str, old: Any, new: Any) -> None:
    """Two tensors or arrays: every element exactly (NaN equals NaN)."""
    if isinstance(old, torch.Tensor) and isinstance(new, torch.Tensor) and torch.equal(old, new):
        group.record(path, old.numel(), 0, None, {})
        return
    a, b = _as_array(old), _as_array(new)
    if a.shape != b.shape or a.dtype != b.dtype:
        note = {"old": f"{a.dtype}{list(a.shape)}", "new": f"{b.dtype}{list(b.shape)}"}
        group.record(path, max(a.size, b.size, 1), max(a.size, b.size, 1), None, note)
        return
    equal = a == b
    if a.dtype.kind in "fc":
        equal |= np.isnan(a) & np.isnan(b)
    differ = int(np.count_nonzero(~equal))
    diff = None
    if differ and a.dtype.kind in "biufc" and a.dtype != bool:
        gaps = np.abs(a.astype(np.float64)[~equal] - b.astype(np.float64)[~equal])
        diff = float(np.nanmax(gaps)) if not np.all(np.isnan(gaps)) else math.inf
    group.record(path, a.size, differ, diff, {"shape": list(a.shape)} if differ else {})


def compare_leaves(group: Group, old: dict[str, Any], new: dict[str, Any]) -> None:
    """Every path of either side: a path only the old side has is one differing value (the new
    commit lost it); one only the new side has is counted as added (e.g. episode records, a
    new evaluation), not as a difference, since it changes none of the old numbers."""
    for path in list(dict.fromkeys([*old, *new])):
        a, b = old.get(path, MISSING), new.get(path, MISSING)
        if a is MISSING:
            group.added += 1
            continue
        if isinstance(a, torch.Tensor | np.ndarray) and isinstance(b, torch.Tensor | np.ndarray):
            compare_arrays(group, path, a, b)
        else:
            compare_scalar(group, path, a, b)


class Groups(dict[tuple[str, int | None, str], Group]):
    """The groups of a comparison, created on first use."""

    def get_group(self, method: str, seed: int | None, stage: str) -> Group:
        """The group of ``(method, seed, stage)``, a new one the first time."""
        key = (method, seed, stage)
        if key not in self:
            self[key] = Group(method, seed, stage)
        return self[key]

    def compare(self, method: str, seed: int | None, stage: str, old: Any, new: Any) -> None:
        """Compare two nested values (ignored keys left out) in one group."""
        leaves = [
            {} if side is MISSING and old is MISSING else flatten(side, stage, IGNORED_KEYS)
            for side in (old, new)
        ]
        compare_leaves(self.get_group(method, seed, stage), *leaves)


def _runs_by_key(results: dict[str, Any]) -> dict[tuple[str, int], dict[str, Any]]:
    return {(run["method"], run["seed"]): run for run in results.get("runs", [])}


def _compare_runs(groups: Groups, old: dict[str, Any], new: dict[str, Any]) -> None:
    old_runs, new_runs = _runs_by_key(old), _runs_by_key(new)
    for method, seed in dict.fromkeys([*old_runs, *new_runs]):
        a, b = old_runs.get((method, seed), {}), new_runs.get((method, seed), {})
        if not a or not b:
            groups.get_group(method, seed, "run").record(
                "run", 1, 1, None, {"old": bool(a), "new": bool(b)}
            )
        for stage in dict.fromkeys([*a, *b]):
            if stage not in ("method", "seed", *IGNORED_KEYS):
                groups.compare(method, seed, stage, a.get(stage, MISSING), b.get(stage, MISSING))


def _compare_report(groups: Groups, old: dict[str, Any], new: dict[str, Any]) -> None:
    """What results.json holds beside its runs."""
    for key in dict.fromkeys([*old, *new]):
        if key == "runs" or key in IGNORED_KEYS:
            continue
        a, b = old.get(key, MISSING), new.get(key, MISSING)
        if key in PER_METHOD_KEYS and isinstance(a, dict) and isinstance(b, dict):
            for method in dict.fromkeys([*a, *b]):
                groups.compare(method, None, key, a.get(method, MISSING), b.get(method, MISSING))
        else:
            groups.compare(GLOBAL, None, key, a, b)


def compare_results(
    old: dict[str, Any], new: dict[str, Any], groups: Groups | None = None
) -> Groups:
    """Compare two ``results.json`` contents value by value (into ``groups`` when given)."""
    groups = Groups() if groups is None else groups
    _compare_runs(groups, old, new)
    _compare_report(groups, old, new)
    return groups


def read_zip_tensors(path: Path) -> dict[str, Any]:
    """Every ``.pth`` of an SB3 model zip (state dicts, optimizers, variables), flattened."""
    leaves: dict[str, Any] = {}
    with zipfile.ZipFile(path) as archive:
        for name in sorted(n for n in archive.namelist() if n.endswith(".pth")):
            data = torch.load(io.BytesIO(archive.read(name)), map_location="cpu", weights_only=True)
            leaves.update(flatten(data, name))
    return leaves


def read_npz(path: Path) -> dict[str, Any]:
    """Every array of an ``.npz`` file, by ``<PATHS_FILE>/<name>``."""
    with np.load(path) as data:
        return {f"{PATHS_FILE}/{key}": data[key] for key in data.files}


def compare_saved_files(groups: Groups, old_out: Path, new_out: Path) -> None:
    """The model zips and evaluation paths of every run folder of either side."""
    names = sorted({p.name for out in (old_out, new_out) for p in (out / "runs").glob("*_seed*")})
    for name in names:
        method, _, seed = name.rpartition("_seed")
        for file, read in [*((m, read_zip_tensors) for m in MODEL_FILES), (PATHS_FILE, read_npz)]:
            paths = [out / "runs" / name / file for out in (old_out, new_out)]
            group = groups.get_group(method, int(seed), file)
            if not all(p.is_file() for p in paths):
                note = {"old": paths[0].is_file(), "new": paths[1].is_file()}
                group.record(file, 1, 1, None, note)
                continue
            compare_leaves(group, read(paths[0]), read(paths[1]))


def table_rows(groups: Groups) -> list[dict[str, Any]]:
    """One row per method and stage, summed over seeds."""
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for group in groups.values():
        row = rows.setdefault(
            (group.method, group.stage),
            {"method": group.method, "stage": group.stage, "compared": 0, "differ": 0},
        )
        row["compared"] += group.compared
        row["differ"] += group.differ
        if group.max_abs_diff is not None:
            row["max_abs_diff"] = max(row.get("max_abs_diff", 0.0), group.max_abs_diff)
    return sorted(rows.values(), key=lambda r: (r["method"] == GLOBAL, r["method"]))


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as aligned text columns."""
    lines = [("method", "stage", "compared", "differ", "max abs diff")]
    for row in rows:
        if not row["differ"]:
            gap = "0"
        else:
            gap = f"{row['max_abs_diff']:.3g}" if "max_abs_diff" in row else "n/a"
        lines.append((row["method"], row["stage"], str(row["compared"]), str(row["differ"]), gap))
    widths = [max(len(line[i]) for line in lines) for i in range(5)]
    text = []
    for line in lines:
        pairs = enumerate(zip(line, widths, strict=True))
        cells = [c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in pairs]
        text.append("  ".join(cells).rstrip())
    return "\n".join(text)


def summary(groups: Groups) -> dict[str, Any]:
    """The comparison as JSON-ready data."""
    rows = table_rows(groups)
    for row in rows:
        if "max_abs_diff" in row and not math.isfinite(row["max_abs_diff"]):
            row["max_abs_diff"] = repr(row["max_abs_diff"])
    return {
        "same": all(g.differ == 0 for g in groups.values()),
        "compared": sum(g.compared for g in groups.values()),
        "differ": sum(g.differ for g in groups.values()),
        "added": sum(g.added for g in groups.values()),
        "ignored_keys": sorted(IGNORED_KEYS),
        "rows": rows,
        "groups": [
            {**g.__dict__, "max_abs_diff": _shown(g.max_abs_diff)}
            for g in groups.values()
            if g.differ
        ],
    }


def git(root: Path, *args: str) -> str:
    """The output of ``git ARGS`` run in ``root`` (a ``RuntimeError`` when it fails)."""
    done = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=False)
    if done.returncode:
        raise RuntimeError(f"git {' '.join(args)} failed: {done.stderr.strip()}")
    return done.stdout.strip()


@contextmanager
def worktree(root: Path, commit: str, path: Path) -> Iterator[Path]:
    """A detached worktree of ``commit`` at ``path``, removed on exit however it is left."""
    git(root, "worktree", "add", "--detach", str(path), commit)
    try:
        yield path
    finally:
        try:
            git(root, "worktree", "remove", "--force", str(path))
        except RuntimeError as error:
            print(f"warning: {error}; removing {path} by hand", file=sys.stderr)
            shutil.rmtree(path, ignore_errors=True)
            git(root, "worktree", "prune")


def worktree_env(tree: Path) -> dict[str, str]:
    """The environment that imports the worktree's packages."""
    return {**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{tree / 'envs'}"}


def check_imports(tree: Path, env: dict[str, str]) -> None:
    """Raise unless ``sb3_repmt`` and ``multitask_quad`` are imported from ``tree``."""
    done = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=tree, env=env, capture_output=True, text=True
    )
    if done.returncode:
        raise RuntimeError(f"importing the worktree's packages failed:\n{done.stderr}")
    for file in done.stdout.split():
        if not Path(file).resolve().is_relative_to(tree.resolve()):
            raise RuntimeError(f"{file} is not in the worktree {tree}: PYTHONPATH is not used")
        print(f"  imports {file}")


def run_command(command: list[str], cwd: Path, env: dict[str, str]) -> None:
    """Run ``command``, its output shown; terminated if this script is stopped."""
    process = subprocess.Popen(command, cwd=cwd, env=env)
    try:
        returncode = process.wait()
    except BaseException:
        process.terminate()
        process.wait()
        raise
    if returncode:
        raise RuntimeError(f"{' '.join(command)} exited with status {returncode}")


def seed_arguments(reproduce_help: str, seed: int) -> list[str]:
    """The arguments that make a commit's ``sb3-repmt reproduce`` run ``seed`` alone, from the
    text of its ``reproduce --help``. Three forms in the history:

    - ``--seeds SEED [SEED ...]`` and ``--num-seeds N`` (the list and the number apart):
      ``--seeds S,`` (a bare ``--seeds S`` is refused there);
    - ``--seeds SEED [SEED ...]`` alone (1.0: a bare number is a number of seeds, ``S,`` the
      list): ``--seeds S,``;
    - ``--seeds SEEDS`` (the first protocol commits: a number of seeds only): ``--seeds 1`` for
      seed 0; another seed cannot run alone.

    :raises RuntimeError: for a seed the commit cannot run alone, or a help without ``--seeds``.
    """
    if "--num-seeds" in reproduce_help or "--seeds SEED [SEED" in reproduce_help:
        return ["--seeds", f"{seed},"]
    if re.search(r"--seeds [A-Z]+\b", reproduce_help):
        if seed == 0:
            return ["--seeds", "1"]
        raise RuntimeError(
            f"this commit's reproduce takes only a number of seeds (--seeds N runs 0..N-1): it "
            f"cannot run seed {seed} alone; give --seed 0"
        )
    raise RuntimeError("this commit's 'reproduce --help' shows no --seeds option")


def reproduce_help(tree: Path, env: dict[str, str]) -> str:
    """The ``reproduce --help`` text of the worktree ``tree``'s ``sb3_repmt``."""
    done = subprocess.run(
        [sys.executable, "-m", "sb3_repmt", "reproduce", "--help"],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
    )
    if done.returncode:
        raise RuntimeError(f"'reproduce --help' failed in {tree}:\n{done.stderr}")
    return done.stdout


def run_commit(root: Path, commit: str, tree: Path, out: Path, args: argparse.Namespace) -> float:
    """The smoke protocol of ``commit`` into ``out``; returns its wall time in s."""
    shutil.rmtree(out, ignore_errors=True)  # a finished folder would be resumed, not rerun
    with worktree(root, commit, tree):
        env = worktree_env(tree)
        check_imports(tree, env)
        seeds = seed_arguments(reproduce_help(tree, env), args.seed)
        command = [sys.executable, "-m", "sb3_repmt", "reproduce", "--smoke", "--out", str(out)]
        command += [*seeds, "--workers", str(args.workers)]
        print(f"  {' '.join(command)}", flush=True)
        start = time.time()
        run_command(command, tree, env)
        return time.time() - start


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The options of ``benchmarks/check_same_results.py``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--old", required=True, help="the commit to compare against")
    parser.add_argument("--new", default="HEAD", help="the commit checked (default HEAD)")
    parser.add_argument("--out", default="runs/same_results", help="results folder")
    parser.add_argument("--seed", type=int, default=0, help="the protocol's seed (default 0)")
    parser.add_argument("--workers", type=int, default=2, help="parallel runs (default 2)")
    return parser.parse_args(argv)


def _raise_exit(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)  # so that the worktrees are removed


def run_both(root: Path, args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """Run the smoke protocol of ``--old`` then ``--new``; what each side is and where."""
    out = Path(args.out).resolve()
    sides = {}
    with tempfile.TemporaryDirectory(prefix="check_same_results_") as tmp:
        for label, rev in (("old", args.old), ("new", args.new)):
            commit = git(root, "rev-parse", "--verify", f"{rev}^{{commit}}")
            folder = out / f"{label}_{commit[:10]}"
            print(f"{label}: {rev} = {commit[:10]} -> {folder}", flush=True)
            wall_s = run_commit(root, commit, Path(tmp) / label, folder, args)
            print(f"{label}: the protocol took {wall_s:.0f} s", flush=True)
            sides[label] = {"rev": rev, "commit": commit, "folder": str(folder), "run_s": wall_s}
    return sides


def folder_results(folder: Path) -> dict[str, Any]:
    """A protocol folder's ``results.json``, its runs read from the run folders instead
    (``metrics.json``, the whole curves and SB3's training logs), as every commit writes them:
    ``results.json`` itself keeps less of each run since the episode records came."""
    from sb3_repmt.harness.report import folder_runs

    results = json.loads((folder / "results.json").read_text())
    runs = folder_runs(folder)
    results["runs"] = [runs[key][1] for key in sorted(runs)]
    return results


def compare_folders(old: Path, new: Path) -> Groups:
    """Compare two protocol folders: their results (:func:`folder_results`), then the saved
    files."""
    groups = compare_results(folder_results(old), folder_results(new))
    compare_saved_files(groups, old, new)
    return groups


def main(argv: list[str] | None = None, repository: Path | None = None) -> int:
    """Run both commits, compare, print the table; returns the exit status (0 same, 1 different,
    2 a commit failed to run).

    :param repository: a folder of the git checkout whose commits are compared (default: the
        working folder's); ``benchmarks/check_same_results.py`` passes its own.
    """
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, _raise_exit)
    start = time.time()
    try:
        folder = Path.cwd() if repository is None else Path(repository)
        root = Path(git(folder, "rev-parse", "--show-toplevel"))
        sides = run_both(root, args)
    except RuntimeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    groups = compare_folders(Path(sides["old"]["folder"]), Path(sides["new"]["folder"]))
    comparison = {**sides, **summary(groups), "total_s": time.time() - start}
    Path(args.out, "comparison.json").write_text(json.dumps(comparison, indent=2) + "\n")
    print(format_table(comparison["rows"]))
    print(
        f"{comparison['compared']} values compared, {comparison['differ']} differ; "
        f"{comparison['added']} only in the new commit (added, not compared)"
    )
    print(f"comparison in {Path(args.out, 'comparison.json')}; took {time.time() - start:.0f} s")
    print("SAME" if comparison["same"] else "DIFFERENT")
    return 0 if comparison["same"] else 1


if __name__ == "__main__":
    sys.exit(main())
