"""benchmarks/finetune_ablation.py: a stopped ablation takes its worker processes with it."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "finetune_ablation.py"


def _children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (Linux /proc)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        children = (task / "children").read_text().split()
        for child in map(int, children):
            found += [child, *_children(child)]
    return found


def _alive(pid: int) -> bool:
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_sigterm_stops_the_workers_and_a_rerun_resumes(smoke, tmp_path):
    out = tmp_path / "ablation"
    command = [
        sys.executable,
        str(SCRIPT),
        "--protocol",
        str(smoke),
        "--out",
        str(out),
        "--methods",
        "repmt_sac",
        "--variants",
        "pretrained",
        "shipped",
        "--workers",
        "1",
    ]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    # The second run (fine-tuning) has started once its folder exists.
    while not (out / "runs" / "repmt_sac_seed0_shipped").is_dir():
        assert process.poll() is None, process.communicate()
        assert time.time() < deadline, "the fine-tuning run did not start"
        time.sleep(0.2)
    workers = _children(process.pid)
    assert workers
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 128 + signal.SIGTERM, err
    assert "interrupted by SIGTERM: 1 of 2 runs finished" in err
    assert "Traceback" not in err
    deadline = time.time() + 20
    while any(map(_alive, workers)) and time.time() < deadline:
        time.sleep(0.2)
    assert not [pid for pid in workers if _alive(pid)], "a worker outlived the ablation"
    # The finished run is kept; the same command runs only the interrupted one.
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [r["variant"] for r in rows] == ["pretrained"]
    finished = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert finished.returncode == 0, finished.stderr
    assert finished.stdout.startswith("1 done, 1 to run")
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [r["variant"] for r in rows] == ["pretrained", "shipped"]
