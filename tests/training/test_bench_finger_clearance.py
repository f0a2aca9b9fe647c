"""`bench/finger_clearance.py` runs and its two forms agree (its timings are not judged)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_finger_clearance_benchmark_prints_one_line_of_agreeing_forms() -> None:
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "finger_clearance.py"), "--repeats", "1",
         "--rows", "16"],
        capture_output=True, text=True, timeout=300, cwd=ROOT, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    (line,) = done.stdout.strip().splitlines()
    report = json.loads(line)
    assert report["bench"] == "finger_clearance" and report["rows"] == 16
    assert set(report["objects"]) == {"pulley", "bent_pipe", "cinder_block"}
    for figures in report["objects"].values():
        assert figures["max_abs_difference_m"] < 1e-6
        assert figures["dense_median_ms"] > 0.0 and figures["blocked_median_ms"] > 0.0
    bad = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "finger_clearance.py"), "--rows", "0"],
        capture_output=True, text=True, timeout=60, cwd=ROOT, check=False,
    )  # fmt: skip
    assert bad.returncode == 2 and "--rows" in bad.stderr
