#!/usr/bin/env python3
"""lastmeter vs PyTorch on this machine, same work, one command, one table.

    python tools/compare_speed.py [--rounds 2] [--runs 3] [--threads N] [--case dinov2 ...]
                                  [--lastmeter target/release/lastmeter] [--precision f32]

Builds nothing: it runs an already built release binary (`cargo build
--release`) and tools/bench_torch.py (torch + transformers from
tools/requirements.txt) on the same cases: every model at its real size with
seeded random weights on the same input shapes, and the warm control step (goal
cached) on the bundled photographs. Each case is one process per side
(`lastmeter bench CASE` / `bench_torch.py CASE`): models load untimed, then
`--warmup` untimed and `--runs` timed iterations; the two sides alternate case
by case, `--rounds` times, so that both see the same machine state. The table
gives the median over all timed runs of each side, the ratio lastmeter /
PyTorch (below 1: lastmeter is faster) and each side's peak RSS (VmHWM of the
process that ran the case, models included).

The lastmeter step includes pre- and post-processing (image decoding aside);
the PyTorch step is tools/fixtures/e2e.py's TorchPipeline at real sizes, which
also runs its processors. Timings only compare inside one run on a quiet
machine: nothing else heavy may run beside it.
"""

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASES = ["dinov2", "owlv2", "owlv2_text", "sam2_image", "sam2_decoder", "decoder", "step"]
LABELS = {
    "dinov2": "DINOv2 ViT-L/14-reg4, 1 view 476x476",
    "owlv2": "OWLv2-B/16 vision tower + heads at 960",
    "owlv2_text": "OWLv2-B/16 text tower, 1 prompt",
    "sam2_image": "SAM2.1 Hiera-L image encoder at 1024",
    "sam2_decoder": "SAM2.1 prompt encoder + mask decoder, 1 box",
    "decoder": "score decoder, released size, B=1",
    "step": "warm control step (goal cached), 4 views",
}
# Millisecond cases get more timed runs than --runs (a median of 3 runs of 5 ms is noise).
MIN_RUNS = {"owlv2_text": 20, "sam2_decoder": 20, "decoder": 100}


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def run_json(cmd, env=None):
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        sys.exit(f"compare_speed: {' '.join(cmd)} failed ({out.returncode}):\n{out.stderr[-2000:]}")
    lines = [l for l in out.stdout.splitlines() if l.startswith("{")]
    if not lines:
        sys.exit(f"compare_speed: no JSON from {' '.join(cmd)}:\n{out.stdout[-2000:]}")
    return json.loads(lines[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lastmeter", default=os.path.join(ROOT, "target", "release", "lastmeter"))
    ap.add_argument("--python", default=sys.executable, help="the interpreter with torch + transformers")
    ap.add_argument("--case", action="append", choices=CASES, help="repeatable; default: all")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3, help="timed iterations per process (at least MIN_RUNS for the fast cases)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--precision", default="f32", help="lastmeter's --precision (f32 is what PyTorch runs here)")
    ap.add_argument("--json-out", help="also write every measurement here")
    args = ap.parse_args()
    if not os.path.isfile(args.lastmeter):
        sys.exit(f"compare_speed: {args.lastmeter} not found: build it first (cargo build --release)")
    cases = args.case or CASES
    results = {c: {"torch": [], "lastmeter": [], "torch_rss": [], "lastmeter_rss": []} for c in cases}
    torch_version = None
    for r in range(args.rounds):
        for c in cases:
            runs = max(args.runs, MIN_RUNS.get(c, 0))
            t = run_json([args.python, "tools/bench_torch.py", c, "--json", "--runs", str(runs),
                          "--warmup", str(args.warmup), "--threads", str(args.threads)])
            torch_version = t["torch"]
            lm = run_json([args.lastmeter, "bench", c.replace("_", "-"), "--runs", str(runs), "--warmup",
                           str(args.warmup), "--threads", str(args.threads), "--precision", args.precision])
            results[c]["torch"] += t["runs_ms"]
            results[c]["lastmeter"] += lm["runs_ms"]
            results[c]["torch_rss"].append(t["peak_rss_mb"])
            results[c]["lastmeter_rss"].append(lm["peak_rss_mb"])
            print(f"round {r + 1}/{args.rounds} {c}: torch {t['median_ms']:.1f} ms, lastmeter {lm['median_ms']:.1f} ms",
                  file=sys.stderr, flush=True)

    fast = ", ".join(f"{c} {n}" for c, n in MIN_RUNS.items() if c in cases and n > args.runs)
    fast = f" (runs: {fast})" if fast else ""
    fmt = lambda ms: f"{ms / 1000:.2f} s" if ms >= 1000 else f"{ms:.1f} ms"
    print(f"\n{cpu_model()}, {args.threads} threads, {datetime.date.today()}, torch {torch_version}, "
          f"lastmeter --precision {args.precision}; {args.rounds} rounds x {args.warmup} warm-up + {args.runs} runs per side"
          f"{fast}, medians\n")
    print("| case | PyTorch | lastmeter | ratio | PyTorch peak RSS | lastmeter peak RSS |")
    print("|---|---|---|---|---|---|")
    for c in cases:
        d = results[c]
        tm, lm = statistics.median(d["torch"]), statistics.median(d["lastmeter"])
        print(f"| {LABELS[c]} | {fmt(tm)} | {fmt(lm)} | {lm / tm:.2f} | {max(d['torch_rss']):.0f} MB | "
              f"{max(d['lastmeter_rss']):.0f} MB |")
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump({"cpu": cpu_model(), "threads": args.threads, "date": str(datetime.date.today()),
                       "torch": torch_version, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
