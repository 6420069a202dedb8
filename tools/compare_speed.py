#!/usr/bin/env python3
"""lastmeter vs PyTorch on this machine, same work, one command, one table.

    python tools/compare_speed.py [--rounds 2] [--runs 3] [--threads N] [--case dinov2 ...]
                                  [--lastmeter target/release/lastmeter] [--precision f32]
                                  [--save [--host NAME]]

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

--save records the run as bench/runs/<YYYY-MM-DD>-<host>/ (see
bench/runs/README.md): command.txt (this command line, then one comment line
per process it ran), raw.jsonl (every JSON line of both sides as it came, in
the order run: per round, per case, PyTorch's then lastmeter's) and table.md
(the table printed). <host> is --host, or else the CPU's model name from
/proc/cpuinfo without vendor and marketing words (at most three words), then
the machine's node name (platform.node() up to the first dot), lowercase,
joined by "-": e.g. "AMD EPYC 7B13 64-Core Processor" on node "build1" ->
epyc-7b13-build1. When that directory already holds a run, -2, -3, ... is
appended. raw.jsonl and command.txt are written as the run goes, table.md at
the end: a directory without table.md is a run that stopped early.
"""

import argparse
import datetime
import json
import os
import platform
import re
import shlex
import statistics
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASES = ["dinov2", "owlv2", "owlv2_text", "sam2_image", "sam2_decoder", "sam2_track", "decoder", "step"]
LABELS = {
    "dinov2": "DINOv2 ViT-L/14-reg4, 1 view 476x476",
    "owlv2": "OWLv2-B/16 vision tower + heads at 960",
    "owlv2_text": "OWLv2-B/16 text tower, 1 prompt",
    "sam2_image": "SAM2.1 Hiera-L image encoder at 1024",
    "sam2_decoder": "SAM2.1 prompt encoder + mask decoder, 1 box",
    "sam2_track": "SAM2.1 video model, 1 tracked frame, memory bank full",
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


# Words of a CPU model name that say nothing about the machine (vendor, marketing).
HOST_DROP = {"amd", "intel", "processor", "cpu", "core", "with", "radeon", "graphics", "genuine", "authentic"}


def host_name():
    """Short lowercase machine name: the CPU model's first three telling words, then the node name."""
    model = cpu_model().lower()
    model = re.sub(r"\((r|tm)\)|@.*$|\b\d+-core\b", " ", model)
    words = [w for w in re.split(r"[^a-z0-9]+", model) if w and w not in HOST_DROP and w != "unknown"][:3]
    node = re.sub(r"[^a-z0-9]+", "-", platform.node().split(".")[0].lower()).strip("-")
    parts = (words or [re.sub(r"[^a-z0-9]+", "-", platform.machine().lower()).strip("-") or "cpu"]) + ([node] if node else [])
    return "-".join(parts)


def save_dir(host):
    """bench/runs/<date>-<host>/, or with -2, -3, ... when that one already holds a run."""
    base = os.path.join(ROOT, "bench", "runs", f"{datetime.date.today()}-{host}")
    d, n = base, 1
    while os.path.exists(os.path.join(d, "command.txt")) or os.path.exists(os.path.join(d, "raw.jsonl")):
        n += 1
        d = f"{base}-{n}"
    os.makedirs(d, exist_ok=True)
    return d


class Recorder:
    """What --save keeps: the command line, each process run and its JSON lines, as they come."""

    def __init__(self, directory):
        self.dir = directory
        with open(os.path.join(directory, "command.txt"), "w") as f:
            f.write(shlex.join([os.path.basename(sys.executable)] + sys.argv) + "\n")
        open(os.path.join(directory, "raw.jsonl"), "w").close()

    def process(self, cmd, json_lines):
        with open(os.path.join(self.dir, "command.txt"), "a") as f:
            f.write("# " + shlex.join(cmd) + "\n")
        with open(os.path.join(self.dir, "raw.jsonl"), "a") as f:
            for line in json_lines:
                f.write(line + "\n")

    def table(self, text):
        with open(os.path.join(self.dir, "table.md"), "w") as f:
            f.write(text)


def run_json(cmd, env=None, recorder=None):
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        sys.exit(f"compare_speed: {' '.join(cmd)} failed ({out.returncode}):\n{out.stderr[-2000:]}")
    lines = [l for l in out.stdout.splitlines() if l.startswith("{")]
    if not lines:
        sys.exit(f"compare_speed: no JSON from {' '.join(cmd)}:\n{out.stdout[-2000:]}")
    if recorder:
        recorder.process(cmd, lines)
    return json.loads(lines[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lastmeter", default=os.path.join(ROOT, "target", "release", "lastmeter"))
    ap.add_argument("--python", default=sys.executable, help="the interpreter with torch + transformers")
    ap.add_argument("--case", action="append", choices=CASES, help="repeatable; default: all")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3, help="timed iterations per process (at least MIN_RUNS for the fast cases)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--precision", default="f32", help="lastmeter's --precision (f32 is what PyTorch runs here)")
    ap.add_argument("--json-out", help="also write every measurement here")
    ap.add_argument("--save", action="store_true",
                    help="record the run in bench/runs/<YYYY-MM-DD>-<host>/: command.txt, raw.jsonl, table.md")
    ap.add_argument("--host", help="the <host> part of --save's directory (default: from the CPU model and node name, "
                    "e.g. epyc-7b13-build1; see above)")
    args = ap.parse_args()
    if not os.path.isfile(args.lastmeter):
        sys.exit(f"compare_speed: {args.lastmeter} not found: build it first (cargo build --release)")
    recorder = None
    if args.save:
        host = args.host or host_name()
        if not re.fullmatch(r"[a-z0-9][a-z0-9.-]*", host):
            sys.exit(f"compare_speed: --host {host!r}: lowercase letters, digits, '.' and '-' only")
        recorder = Recorder(save_dir(host))
        print(f"compare_speed: recording in {os.path.relpath(recorder.dir, ROOT)}", file=sys.stderr, flush=True)
    cases = args.case or CASES
    results = {c: {"torch": [], "lastmeter": [], "torch_rss": [], "lastmeter_rss": []} for c in cases}
    torch_version = None
    for r in range(args.rounds):
        for c in cases:
            runs = max(args.runs, MIN_RUNS.get(c, 0))
            t = run_json([args.python, "tools/bench_torch.py", c, "--json", "--runs", str(runs),
                          "--warmup", str(args.warmup), "--threads", str(args.threads)], recorder=recorder)
            torch_version = t["torch"]
            lm = run_json([args.lastmeter, "bench", c.replace("_", "-"), "--runs", str(runs), "--warmup",
                           str(args.warmup), "--threads", str(args.threads), "--precision", args.precision],
                          recorder=recorder)
            results[c]["torch"] += t["runs_ms"]
            results[c]["lastmeter"] += lm["runs_ms"]
            results[c]["torch_rss"].append(t["peak_rss_mb"])
            results[c]["lastmeter_rss"].append(lm["peak_rss_mb"])
            print(f"round {r + 1}/{args.rounds} {c}: torch {t['median_ms']:.1f} ms, lastmeter {lm['median_ms']:.1f} ms",
                  file=sys.stderr, flush=True)

    fast = ", ".join(f"{c} {n}" for c, n in MIN_RUNS.items() if c in cases and n > args.runs)
    fast = f" (runs: {fast})" if fast else ""
    fmt = lambda ms: f"{ms / 1000:.2f} s" if ms >= 1000 else f"{ms:.1f} ms"
    table = [f"{cpu_model()}, {args.threads} threads, {datetime.date.today()}, torch {torch_version}, "
             f"lastmeter --precision {args.precision}; {args.rounds} rounds x {args.warmup} warm-up + {args.runs} runs per side"
             f"{fast}, medians", "",
             "| case | PyTorch | lastmeter | ratio | PyTorch peak RSS | lastmeter peak RSS |",
             "|---|---|---|---|---|---|"]
    for c in cases:
        d = results[c]
        tm, lm = statistics.median(d["torch"]), statistics.median(d["lastmeter"])
        table.append(f"| {LABELS[c]} | {fmt(tm)} | {fmt(lm)} | {lm / tm:.2f} | {max(d['torch_rss']):.0f} MB | "
                     f"{max(d['lastmeter_rss']):.0f} MB |")
    print("\n" + table[0] + "\n")
    print("\n".join(table[2:]))
    if recorder:
        recorder.table("\n".join(table) + "\n")
        print(f"\ncompare_speed: saved {os.path.relpath(recorder.dir, ROOT)}/{{command.txt,raw.jsonl,table.md}}",
              file=sys.stderr)
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump({"cpu": cpu_model(), "threads": args.threads, "date": str(datetime.date.today()),
                       "torch": torch_version, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
