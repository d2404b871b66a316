"""Runs benches/core.rs and benches/core_torch.py interleaved (A B A B ...) for every
configuration and prints medians and ratios (the machine is noisy; medians of alternating runs
compare like with like).

Usage: PYTHONPATH=/path/to/torch python3 benches/compare.py --rust target/release/deps/core-HASH
       [--reps 3] [--seconds 3] [--modes train,forward,controller,infer,meta] [--clock cpu]
       [--input onehot]

`--clock cpu` compares steps per second of each process's CPU time instead of wall time: on a
machine that other work shares, a one-thread step's CPU time is what it costs (caches and memory
bandwidth are still shared, so a quiet machine's wall clock remains the measurement of record).
`--input onehot` runs both on observations shaped like the grid's (2,197 one-hot channels, as the
cpu base's egocentric view) instead of 32 standard normals; PyTorch multiplies them densely.
"""

import argparse
import json
import statistics
import subprocess
import sys


def run(cmd):
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        sys.stderr.write(out.stderr)
        raise SystemExit(f"failed: {' '.join(cmd)}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rust", required=True, help="the built bench binary (cargo bench --no-run)")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--modes", default="train,forward,controller,infer,meta")
    p.add_argument("--configs", default="64:1,64:2,128:1,128:2")
    p.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    p.add_argument("--input", choices=["randn", "onehot"], default="randn")
    a = p.parse_args()
    rate = "steps_per_s" if a.clock == "wall" else "steps_per_cpu_s"
    rows = []
    for mode in a.modes.split(","):
        for cfg in a.configs.split(","):
            d, th = cfg.split(":")
            args = ["--mode", mode, "--d", d, "--threads", th, "--seconds", str(a.seconds), "--input", a.input]
            res = {"tempo": [], "torch": []}
            for _ in range(a.reps):
                res["tempo"].append(run([a.rust, *args]))
                res["torch"].append(run([sys.executable, "benches/core_torch.py", *args]))
            med = {k: statistics.median(r[rate] for r in v) for k, v in res.items()}
            gf = {k: statistics.median(r["gflops"] * r[rate] / r["steps_per_s"] for r in v) for k, v in res.items()}
            mem = {k: max(r["peak_rss_mib"] for r in v) for k, v in res.items()}
            row = (mode, int(d), int(th), med["tempo"], med["torch"], med["tempo"] / med["torch"], gf["tempo"], gf["torch"], mem["tempo"], mem["torch"])
            rows.append(row)
            print("| %s | %d | %d | %.2f | %.2f | %.2f× | %.1f | %.1f | %.0f | %.0f |" % row, flush=True)
            print("   runs tempo:", [r[rate] for r in res["tempo"]], "torch:", [r[rate] for r in res["torch"]], flush=True)


if __name__ == "__main__":
    main()
