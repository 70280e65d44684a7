"""Show that two commits give bit-identical results in the panda benchmark, the fine-tuning
ablation and the command line's ``finetune`` / ``evaluate`` (the protocol itself:
``check_same_results.py``).

    python benchmarks/check_same_smokes.py --old REV [--new HEAD] [--out runs/same_smokes]

For each commit, in a detached ``git worktree`` (removed at the end) and a subprocess with
``PYTHONPATH=<worktree>:<worktree>/envs`` (the worktree's packages, not the installed ones), at
smoke budgets:

1. ``benchmarks/panda_transfer.py`` with its four methods of 2026-12-23, seed 0;
2. ``sb3-repmt reproduce --smoke`` of RepMT-SAC and SAC, seed 0, then
   ``benchmarks/finetune_ablation.py`` on it (variants ``shipped`` and ``trained_awac``);
3. ``sb3-repmt finetune`` of that RepMT-SAC model and ``sb3-repmt evaluate`` of the result.

Then every number is compared exactly: the panda runs' ``result.json`` and the ablation's
``results.jsonl`` (wall times and versions left out), the evaluate metrics, and every tensor of
the fine-tuned model's ``policy.pth``. Prints one line per part and ``SAME`` (exit 0) or
``DIFFERENT`` (exit 1). Each commit's own command forms are used (the seed list is ``--seeds 0,``
at both).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any

IGNORED = {"wall_s", "versions", "timings", "out", "protocol", "merged_from", "path"}
PANDA = [
    *("--methods", "repmt_sac", "repmt_sac_trained", "sac", "tqc", "--seeds", "0"),
    *("--pretrain-steps", "1200", "--finetune-steps", "600", "--learning-starts", "200"),
    *("--finetune-learning-starts", "200", "--pretrain-eval-every", "600"),
    *("--finetune-eval-every", "300", "--suite-size", "3"),
]


def _strip(data: Any) -> Any:
    """``data`` without the keys of :data:`IGNORED` (wall times, versions, paths), at any depth."""
    if isinstance(data, dict):
        return {k: _strip(v) for k, v in data.items() if k not in IGNORED}
    if isinstance(data, list):
        return [_strip(v) for v in data]
    return data


def _run(tree: Path, args: list[str], log: Path) -> None:
    env = {**os.environ, "PYTHONPATH": f"{tree}:{tree / 'envs'}", "OMP_NUM_THREADS": "1"}
    with log.open("a") as out:
        out.write(f"$ {' '.join(args)}\n")
        out.flush()
        done = subprocess.run(args, cwd=tree, env=env, stdout=out, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise SystemExit(f"check_same_smokes.py: {' '.join(args)} failed at {tree}: see {log}")


def commands(python: str, out: Path) -> list[list[str]]:
    """The smoke commands of one commit, in order, writing into ``out``."""
    protocol, tuned = out / "protocol", out / "cli_finetuned.zip"
    model = protocol / "runs" / "repmt_sac_seed0" / "pretrained.zip"
    cli = [python, "-m", "sb3_repmt"]
    reproduce = ["--smoke", "--out", str(protocol), "--methods", "repmt_sac", "sac"]
    ablation = ["--protocol", str(protocol), "--out", str(out / "ablation")]
    variants = ["--methods", "repmt_sac", "sac", "--variants", "shipped", "trained_awac"]
    finetune = [str(model), "--task-set", "ood", "-n", "600", "--learning-starts", "200"]
    evaluate = [str(tuned), "--task-set", "ood", "--json", str(out / "cli_eval.json")]
    return [
        [python, "benchmarks/panda_transfer.py", "--out", str(out / "panda"), *PANDA],
        [*cli, "reproduce", *reproduce, "--seeds", "0,", "--workers", "1"],
        [python, "benchmarks/finetune_ablation.py", *ablation, *variants, "--workers", "1"],
        [*cli, "finetune", *finetune, "--output", str(tuned)],
        [*cli, "evaluate", *evaluate],
    ]


def run_commit(repo: Path, rev: str, out: Path) -> None:
    """Every smoke of one commit, into ``out`` (a worktree of ``rev``, removed at the end)."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    tree = Path(tempfile.mkdtemp(prefix="same_smokes_"))
    add = ["git", "-C", str(repo), "worktree", "add", "--detach", str(tree), rev]
    subprocess.run(add, check=True, capture_output=True)
    try:
        for command in commands(sys.executable, out):
            _run(tree, command, out / "log.txt")
    finally:
        remove = ["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)]
        subprocess.run(remove, capture_output=True)


def _tensors(path: Path) -> dict[str, Any]:
    """The tensors of a model zip's ``policy.pth``."""
    import torch

    with zipfile.ZipFile(path) as archive:
        return torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)


def compare(old: Path, new: Path) -> dict[str, bool]:
    """Part -> whether both commits gave the same numbers."""
    same = {}
    panda = sorted(p.relative_to(old) for p in (old / "panda" / "runs").glob("*/result.json"))
    same["panda_transfer"] = bool(panda) and all(
        _strip(json.loads((old / p).read_text())) == _strip(json.loads((new / p).read_text()))
        for p in panda
    )
    lines = [
        [
            _strip(json.loads(line))
            for line in (d / "ablation" / "results.jsonl").read_text().splitlines()
        ]
        for d in (old, new)
    ]
    same["finetune_ablation"] = bool(lines[0]) and lines[0] == lines[1]
    import torch

    a, b = _tensors(old / "cli_finetuned.zip"), _tensors(new / "cli_finetuned.zip")
    same["cli finetune"] = a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    metrics = [_strip(json.loads((d / "cli_eval.json").read_text())) for d in (old, new)]
    same["cli evaluate"] = metrics[0]["metrics"] == metrics[1]["metrics"]
    return same


def main(argv: list[str] | None = None, repository: str | Path = ".") -> int:
    """The command line (see the module's docstring); ``repository``: a folder of the git
    repository whose commits are compared."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--old", required=True, help="the commit to compare against")
    parser.add_argument("--new", default="HEAD", help="the commit checked (default HEAD)")
    parser.add_argument("--out", default="runs/same_smokes", help="results folder")
    args = parser.parse_args(argv)
    repo = Path(repository).resolve()
    out = Path(args.out).resolve()
    for name, rev in (("old", args.old), ("new", args.new)):
        run_commit(repo, rev, out / name)
    same = compare(out / "old", out / "new")
    for part, equal in same.items():
        print(f"{part:<20} {'same' if equal else 'DIFFERENT'}")
    print("SAME" if all(same.values()) else "DIFFERENT")
    return 0 if all(same.values()) else 1
