"""experiments/benchmarks/run_all.py: the performance table from benchmark results, run as the
script (`--table-only` on made-up results.json files; no benchmark runs)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_rows_ratios_floors_and_missing_benchmarks(tmp_path):
    results = {
        "predict": {"jax_predict": {"paper_b1": 0.30, "paper_b8": 2.7}, "pytorch": {"sum_b1": 0.40, "sum_b8": 2.4}},
        "smpl": {"results": {"forward@256": {"ours_samples_per_s": 8000.0, "smplx_samples_per_s": 2000.0},
                             "joints@4096": {"ours_samples_per_s": 1.5e6, "scan_chain_samples_per_s": 5e5}}},
        "synth": {"with heatmaps": {"pairs_per_s": 9000.0, "baseline_loop_pairs_per_s": 3000.0}},
        "roofline": {"cases": {"predict_b8": {"xla_best_ratio": 0.95, "best_ratio": 0.71}}},
    }
    for name, r in results.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(r))
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "benchmarks" / "run_all.py"), "--table-only",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    rows = {r["path"]: r for r in json.loads((tmp_path / "results.json").read_text())["rows"]}
    b1, b8 = rows["`predict`, paper config, batch 1"], rows["`predict`, paper config, batch 8"]
    assert abs(b1["ratio"] - 0.75) < 1e-12 and b1["met"] is True  # 300 / 400 ms <= 0.85
    assert abs(b8["ratio"] - 2.7 / 2.4) < 1e-12 and b8["met"] is False
    assert b8["bound_xla"] == 0.95 and b8["bound_peak"] == 0.71 and b1["bound_xla"] is None
    fwd = rows["SMPL forward, batch 256"]
    assert fwd["ratio"] == 4.0 and fwd["met"] is True  # a rate: >= 4x
    assert rows["SMPL joints only, batch 4096 (data generation)"]["met"] is True  # 1.5M >= 1.2M/s
    assert rows["pairs with 64x64x14 heatmaps, batch 256"]["met"] is False  # 9,000 < 12,000/s
    hr = rows["HRNet-W32 256^2, batch 1"]  # bench_models did not run: a row, marked so
    assert hr["ours"] is None and hr["met"] is None
    md = (tmp_path / "table.md").read_text()
    assert "| HRNet-W32 256^2, batch 1 |" in md and "not run" in md and "0.75x" in md
    assert "| 0.95x / 0.71x |" in md
    assert len([line for line in md.splitlines() if line.startswith("| ")]) == 1 + len(rows)
