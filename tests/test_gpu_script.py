"""The GPU benchmark's smoke test: its command runs end to end on a CPU at tiny size."""

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu.py"


def test_gpu_benchmark_runs_its_tiny_configurations_on_a_cpu(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("gpu_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "gpu.json"
    assert module.main(["--smoke", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["n"], r["batch"]) for r in rows] == [(40, 1), (40, 2)]
    for row in rows:
        assert row["failed"] == 0
        assert row["particle_steps_per_s"] > 0 and row["wall_s"] > 0
        assert row["steps"] == 20 * row["batch"]  # every member ran its 20 steps
    table = capsys.readouterr().out
    assert "M particle-steps/s" in table and "|    40 |   2 |" in table
