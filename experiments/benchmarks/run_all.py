"""Every benchmark in sequence (never two at once), and the performance issue's table from the run.

    python experiments/benchmarks/run_all.py                    # all, into out/bench_all
    python experiments/benchmarks/run_all.py --only smpl,synth  # some (the table keeps the rows they fill)
    python experiments/benchmarks/run_all.py --table-only       # the table again from the last run's files

Each benchmark runs as its own process (`python experiments/benchmarks/bench_<name>.py ... --out
OUT/<name>`), so that none shares the cores, the allocator or XLA's thread pool with another;
its output goes to OUT/<name>/log.txt and its figures to OUT/<name>/results.json. Then the
table: for every hot path, the peer's figure and ours from the same benchmark run, the ratio,
the floor and whether it is met. `OUT/results.json` holds the rows, the machine (CPU model,
cores, jax, torch) and the date; `OUT/table.md` the table as Markdown (the README's Benchmarks
section shows one).

Ratios are ours / peer for times (lower is better: `<=` floors) and ours / peer for rates
(higher is better: `>=` floors). For the network rows, the last column is bench_roofline's bound:
our network's FLOPs at XLA's own matmul peak, and at the machine's (the faster of XLA's and torch's
2048^3 product), over the peer's time measured beside them: the best ratio reachable with XLA's
kernels, and with any. A floor below the first is out of reach for XLA's CPU convolutions. A row whose benchmark did not run, or whose peer is not
installed (torch, timm, smplx), is printed as such, not left out.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# name -> the arguments its script takes besides --out
BENCHES = {
    "smpl": ["--model", "random"],
    "synth": [],
    "render": [],
    "compile": [],
    "models": ["--skip-default-jit"],
    "predict": ["--cases", "paper"],
    "roofline": [],
}

# the rows whose floor bench_roofline bounds: row path prefix -> its case
ROOFLINE = {"`predict`, paper config, batch 1": "predict_b1", "`predict`, paper config, batch 8": "predict_b8",
            "HRNet-W32 256^2, batch 1": "hrnet_b1", "HRNet-W32 256^2, batch 8": "hrnet_b8",
            "regressor train step, batch 64": "regressor_b64"}


def _get(d, *path):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def rows(results: dict) -> list[dict]:
    """The issue's table from the benchmarks' results.json (a dict name -> parsed file)."""
    out = []

    def row(path, bench, unit, ours, peer, peer_name, floor, op):
        r = dict(path=path, benchmark=bench, unit=unit, ours=ours, peer=peer, peer_name=peer_name,
                 floor=floor, op=op, ratio=None, met=None)
        if ours is not None and peer:
            r["ratio"] = ours / peer
            r["met"] = bool(r["ratio"] <= floor) if op == "<=" else bool(r["ratio"] >= floor)
        elif ours is not None and peer_name is None:  # an absolute floor (a rate)
            r["met"] = bool(ours >= floor) if op == ">=" else bool(ours <= floor)
        out.append(r)

    p = results.get("predict", {})
    for b, floor in ((1, 0.85), (8, 0.9)):
        row(f"`predict`, paper config, batch {b}", "bench_predict", "ms",
            _ms(_get(p, "jax_predict", f"paper_b{b}")), _ms(_get(p, "pytorch", f"sum_b{b}")),
            "timm hrnet_w32 x 2 + resnet18", floor, "<=")
    m = results.get("models", {})
    for b, floor in ((1, 0.8), (8, 0.85)):
        row(f"HRNet-W32 256^2, batch {b}", "bench_models", "ms", _ms(_get(m, "patient_jax.xla.jit", f"hrnet_w32_b{b}")),
            _ms(_get(m, "pytorch", f"hrnet_w32_b{b}")), "timm hrnet_w32, channels_last", floor, "<=")
    row("regressor train step, batch 64", "bench_models", "ms",
        _ms(_get(m, "patient_jax.xla.jit", "regressor_step_b64")),
        _ms(_get(m, "pytorch", "regressor_step_b64")), "torch + timm resnet18", 0.9, "<=")
    s = results.get("smpl", {})
    for case, label, floor in (("forward@256", "SMPL forward, batch 256", 4.0),
                               ("fwd+bwd@256", "SMPL forward + backward, batch 256", 3.0)):
        row(label, "bench_smpl", "samples/s", _get(s, "results", case, "ours_samples_per_s"),
            _get(s, "results", case, "smplx_samples_per_s"), "smplx", floor, ">=")
    row("SMPL joints only, batch 4096 (data generation)", "bench_smpl", "samples/s",
        _get(s, "results", "joints@4096", "ours_samples_per_s"), None, None, 1.2e6, ">=")
    out[-1]["baseline"] = _get(s, "results", "joints@4096", "scan_chain_samples_per_s")
    out[-1]["baseline_name"] = "the lax.scan chain"
    y = results.get("synth", {})
    row("pairs with 64x64x14 heatmaps, batch 256", "bench_synth", "pairs/s",
        _get(y, "with heatmaps", "pairs_per_s"), None, None, 12000, ">=")
    out[-1]["baseline"] = _get(y, "with heatmaps", "baseline_loop_pairs_per_s")
    out[-1]["baseline_name"] = "a per-example loop"
    r = results.get("render", {})
    row("RGB-D scene render, 424x512 depth + 576x1024 RGB", "bench_render", "frames/s",
        _get(r, "frames_per_s_batched"), None, None, 20.0, ">=")
    out[-1]["baseline"] = _get(r, "trimesh_frames_per_s")
    out[-1]["baseline_name"] = "trimesh ray casting"
    c = results.get("compile", {})
    for case, label in (("chain_forward_compile_s", "kinematic chain compile"),
                        ("chain_gradient_compile_s", "kinematic chain gradient compile")):
        row(label, "bench_compile", "s", _get(c, case, "new"), _get(c, case, "scan"), "the lax.scan chain", 1.2, "<=")
    rl = results.get("roofline", {})
    for r in out:
        case = ROOFLINE.get(r["path"])
        r["bound_xla"] = _get(rl, "cases", case, "xla_best_ratio") if case else None
        r["bound_peak"] = _get(rl, "cases", case, "best_ratio") if case else None
    return out


def _ms(seconds):
    return None if seconds is None else 1e3 * seconds


def _fmt(x, unit):
    if x is None:
        return "-"
    if unit in ("ms", "s"):
        return f"{x:,.1f} {unit}" if unit == "ms" else f"{x:.2f} s"
    return f"{x:,.0f}/s" if x >= 100 else f"{x:.2g}/s"


def table(rs: list[dict]) -> str:
    lines = ["| path | benchmark | peer | peer's figure | ours | ratio | floor | met | best ratio at XLA's / the machine's matmul peak |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rs:
        peer_name = r["peer_name"] or (f"({r['baseline_name']})" if r.get("baseline_name") else "")
        peer_fig = r["peer"] if r["peer_name"] else r.get("baseline")
        if r["peer_name"]:
            ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}x"
            floor = f"{r['op']} {r['floor']}x"
        else:
            base = r.get("baseline")
            ratio = "-" if (r["ours"] is None or not base) else f"({r['ours'] / base:.1f}x)"
            floor = f"{r['op']} {_fmt(r['floor'], r['unit'])}"
        met = {True: "met", False: "not met", None: "not run" if r["ours"] is None else "no peer"}[r["met"]]
        bx, bp = r.get("bound_xla"), r.get("bound_peak")
        bound = "" if bx is None and bp is None else " / ".join("-" if b is None else f"{b:.2f}x" for b in (bx, bp))
        lines.append(f"| {r['path']} | {r['benchmark']} | {peer_name} | {_fmt(peer_fig, r['unit'])} | "
                     f"{_fmt(r['ours'], r['unit'])} | {ratio} | {floor} | {met} | {bound} |")
    return "\n".join(lines)


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "date": datetime.date.today().isoformat()}
    from importlib import metadata
    for mod in ("jax", "torch", "timm", "smplx"):
        try:
            info[mod] = metadata.version(mod)
        except metadata.PackageNotFoundError:
            info[mod] = None
    try:
        info["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                        cwd=HERE).stdout.strip() or None
    except OSError:
        info["commit"] = None
    return info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/bench_all"))
    p.add_argument("--only", default="", help=f"comma-separated, of {', '.join(BENCHES)}")
    p.add_argument("--table-only", action="store_true", help="no runs: the table from OUT's results")
    args = p.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(BENCHES)
    bad = [n for n in names if n not in BENCHES]
    if bad:
        p.error(f"--only: unknown {bad}; choose from {', '.join(BENCHES)}")
    args.out.mkdir(parents=True, exist_ok=True)
    walls = {}
    if not args.table_only:
        for n in names:
            d = args.out / n
            d.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, str(HERE / f"bench_{n}.py"), *BENCHES[n], "--out", str(d)]
            print(f"[run_all] {' '.join(cmd[1:])}", flush=True)
            t0 = time.perf_counter()
            with open(d / "log.txt", "w") as log:
                rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
            walls[n] = time.perf_counter() - t0
            print(f"[run_all] {n}: exit {rc}, {walls[n]:.0f} s (log: {d / 'log.txt'})", flush=True)
    results = {}
    for n in BENCHES:
        f = args.out / n / "results.json"
        if f.is_file():
            try:
                results[n] = json.loads(f.read_text())
            except json.JSONDecodeError as e:
                print(f"[run_all] {f}: not JSON ({e}); its rows are left empty", file=sys.stderr)
    rs = rows(results)
    info = machine()
    prev = args.out / "results.json"
    if args.table_only and prev.is_file():  # the machine, date and commit of the run that made the figures
        try:
            info = json.loads(prev.read_text()).get("machine", info)
            walls = json.loads(prev.read_text()).get("wall_s", walls)
        except json.JSONDecodeError:
            pass
    md = table(rs)
    header = (f"Machine: {info['cpu']}, {info['cores']} cores; jax {info['jax']}, torch {info['torch']}, "
              f"timm {info['timm']}, smplx {info['smplx']}; {info['date']}, commit {info['commit']}.")
    print("\n" + header + "\n\n" + md)
    (args.out / "table.md").write_text(header + "\n\n" + md + "\n")
    (args.out / "results.json").write_text(json.dumps({"machine": info, "rows": rs, "wall_s": walls}, indent=2))
    print(f"\nwrote {args.out / 'results.json'} and {args.out / 'table.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
