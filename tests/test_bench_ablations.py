"""bench/ablations.py: the table and figure from kept runs, and its refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from matplotlib.image import imread

ROOT = Path(__file__).resolve().parents[1]


def _entry(variant: str, seed: int, success: dict[int, float]) -> dict:
    return {"variant": variant, "seed": seed, "steps": 4000, "commit": "abc1234", "sets": [], "wall_s": 120.0,
            "success": {str(k): v for k, v in success.items()}, "greedy": {}, "memory": {}, "lo": {}, "hi": {},
            "labels": {}}


def _ablations(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "bench/ablations.py", *args], cwd=ROOT, capture_output=True, text=True)


def test_report_gives_steps_to_threshold_finals_and_tail_means_per_factor_value(tmp_path):
    runs = {
        "default/s0": _entry("default", 0, {1000: 0.2, 2000: 0.9, 3000: 0.8, 4000: 1.0}),
        "default/s1": _entry("default", 1, {1000: 0.0, 2000: 0.5, 3000: 0.7, 4000: 0.6}),
        "k-20/s0": _entry("k-20", 0, {1000: 0.0, 2000: 0.0, 3000: 0.95, 4000: 0.85}),
    }
    keep = tmp_path / "four_rooms.json"
    keep.write_text(json.dumps({"env": "four_rooms", "runs": runs}))
    out = _ablations("--report", "--keep-file", str(keep))
    assert out.returncode == 0, out.stderr
    # default: s0 first at 2k (0.8 the lowest after it), s1 never; finals 1.00 and 0.60
    # (mean 0.80); the last third of 4 checkpoints is the last one: (1.0 + 0.6) / 2
    assert "|  | 5 (default) | 0, 1 | 2k, never | 0.80, - | 1.00, 0.60 | 0.80 | 0.80 |  |" in out.stdout
    assert "|  | 20 | 0 | 3k | 0.85 | 0.85 | 0.85 | 0.85 |  |" in out.stdout
    assert "|  | 10 | not run | - | - | - | - | - |  |" in out.stdout
    assert "| sub-goal every k steps | 1 | not run |" in out.stdout and "5 and 10 best, 1 and 20 worse" in out.stdout
    assert "- k-20/s0 (abc1234, 2 min): 1k:0.00 2k:0.00 3k:0.95 4k:0.85" in out.stdout
    assert (tmp_path / "four_rooms.md").read_text().endswith(out.stdout.split("figure:")[0].rstrip("\n") + "\n")
    assert imread(tmp_path / "four_rooms.png").shape[1] > 1000  # one panel a factor, side by side


def test_unknown_variant_and_an_empty_keep_file_are_refused_by_name(tmp_path):
    out = _ablations("--only", "k-7", "--keep-file", str(tmp_path / "keep.json"))
    assert out.returncode != 0
    assert "--only k-7: unknown variant; accepted: threshold-1, default, threshold-10" in out.stderr
    out = _ablations("--report", "--keep-file", str(tmp_path / "keep.json"))
    assert out.returncode != 0 and f"no finished ablation runs kept in {tmp_path / 'keep.json'}" in out.stderr
    assert not (tmp_path / "keep.json").exists()
