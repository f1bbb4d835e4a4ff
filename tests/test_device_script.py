"""bench/device.sh, the prepared GPU check, run as its CI-sized dry run on the CPU (so it cannot rot)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_device_script_dry_run_writes_its_json_and_table(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path / "unused")}
    env.pop("TISIM_LOOP", None)
    result = subprocess.run(["bash", str(ROOT / "bench" / "device.sh"), "--arch", "cpu", "--out", str(tmp_path)],
                            cwd=ROOT, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = json.loads((tmp_path / "device.json").read_text())
    assert report["arch"] == "cpu" and report["taichi_arch"] == "cpu" and report["dry_run"]
    assert report["tests"]["rc"] == 0 and "passed" in report["tests"]["summary"]
    assert [row["batch"] for row in report["loop"]] == [16]
    assert all(row["plant_steps_per_s"] > 0 and row["gflops"] > 0 for row in report["loop"])
    assert {(row["precision"], row["batch"]) for row in report["solve"]} == {(p, b) for p in ("f64", "f32")
                                                                             for b in (1, 16)}
    assert [row["batch"] for row in report["operator"]] == [1, 16]
    assert all(row["deeponet_light_s"] > 0 and row["taichi_s"] > 0 for row in report["operator"])
    table = (tmp_path / "device.md").read_text()
    assert "## Closed loop" in table and "## Batched kernel solve" in table and "## DeepONet" in table


def test_device_script_refuses_unknown_options(tmp_path):
    result = subprocess.run(["bash", str(ROOT / "bench" / "device.sh"), "--arch", "tpu"], cwd=ROOT,
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 2 and "cuda or cpu" in result.stderr


def test_the_table_says_when_taichi_fell_back_to_the_cpu():
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import device
    finally:
        sys.path.pop(0)
    report = {"date": "today", "arch": "cuda", "taichi_arch": "cpu", "gpu": None, "torch_cuda": False,
              "machine": {}, "loop": [], "solve": [], "operator": []}
    assert "fell back to the CPU" in device.markdown(report)
