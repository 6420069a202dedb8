#!/usr/bin/env python3
"""Soak test of `lastmeter serve` (Python standard library only).

Drives one server for N control steps with a mix of good requests (steps on view
directories, path lists and base64 images, resets, new goals) and bad ones: every
error kind the protocol has (malformed JSON, a non-object, bytes that are not
UTF-8, no or unknown `cmd`, a missing or empty prompt, missing, miscounted or
mistyped views, missing files and directories, a device file, bad base64, corrupt
and truncated images, an image header claiming 100000 x 100000 pixels, a request
line above the server's 64 MiB limit, step before set_goal). Every bad request
must get an error reply (`"ok": false`, the message expected, its `id` echoed
where it could be parsed) and the next good request must be served. Then clients
that go away mid-request, each on a server of its own: input cut off inside a
request line, stdout closed before the reply, SIGTERM while a step runs; each
server must exit 0 without a partial line.

Reports (text, or one JSON line with --json): RSS and open file descriptors of
the server at start (models loaded), after warm-up and at the end, the RSS
growth after warm-up, p50/p99/max step latency (request written to reply read),
counts, and failures. Exit status 0 when there are no failures.

    python3 tools/soak.py --lastmeter target/release/lastmeter --steps 10000
"""

import argparse
import base64
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
E2E = os.path.join(ROOT, "tests", "fixtures", "e2e")
MAX_REQUEST_BYTES = 64 << 20  # src/serve.rs MAX_REQUEST_BYTES


def rss_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return -1


def open_fds(pid):
    return len(os.listdir(f"/proc/{pid}/fd"))


def view_files(views_root, name):
    d = os.path.join(views_root, name)
    return [os.path.join(d, f) for f in sorted(os.listdir(d)) if f.split(".")[0] in "0123"]


def b64(path):
    with open(path, "rb") as f:
        return base64.b64encode(f.read()).decode()


def png_claiming(width, height):
    import struct
    import zlib

    def chunk(kind, data):
        c = kind + data
        return struct.pack(">I", len(data)) + c + struct.pack(">I", zlib.crc32(c) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


class Server:
    def __init__(self, lastmeter, weights, extra=()):
        self.stderr = tempfile.TemporaryFile()
        self.p = subprocess.Popen(
            [lastmeter, "serve", "--weights", weights, *extra],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.stderr,
        )

    def send_raw(self, data):
        self.p.stdin.write(data + b"\n")
        self.p.stdin.flush()
        line = self.p.stdout.readline()
        if not line:
            raise RuntimeError("the server closed its output; stderr:\n" + self.stderr_text())
        if not line.endswith(b"\n"):
            raise RuntimeError(f"partial reply line: {line[:200]!r}")
        return json.loads(line)

    def send(self, req):
        return self.send_raw(json.dumps(req).encode())

    def stderr_text(self):
        self.stderr.seek(0)
        return self.stderr.read().decode(errors="replace")[-4000:]


def bad_requests(views_root, tmp):
    """(name, raw request bytes, expected substring of the error, id or None)."""
    moved = view_files(views_root, "moved")
    with open(moved[0], "rb") as f:
        png = f.read()
    empty_dir = os.path.join(tmp, "empty")
    os.makedirs(empty_dir, exist_ok=True)
    ambiguous = os.path.join(tmp, "ambiguous")
    os.makedirs(ambiguous, exist_ok=True)
    for name in ["0.png", "0.jpg"]:
        with open(os.path.join(ambiguous, name), "wb") as f:
            f.write(png)
    rnd = random.Random(1)
    garbage = bytes(rnd.randrange(256) for _ in range(2000))
    huge = base64.b64encode(png_claiming(100000, 100000)).decode()
    oversized = b'{"id": "big", "cmd": "step", "views": ["' + b"A" * (MAX_REQUEST_BYTES + 1) + b'"]}'

    def j(name, req, expect):
        return (name, json.dumps(req).encode(), expect, req.get("id"))

    return [
        ("invalid_json", b'{"id": 7, "cmd": "step", "views": ', "invalid JSON", None),
        ("not_an_object", b"[1, 2, 3]", "JSON object", None),
        ("not_utf8", b'{"id": 8, "cmd": "st\xff\xfep"}', "not UTF-8", None),
        j("no_cmd", {"id": 9}, '"cmd"'),
        j("cmd_not_a_string", {"id": 10, "cmd": 5}, '"cmd"'),
        j("unknown_cmd", {"id": 11, "cmd": "fly"}, "unknown cmd"),
        j("set_goal_without_prompt", {"id": 12, "cmd": "set_goal", "views": moved}, "prompt"),
        j("empty_prompt", {"id": 13, "cmd": "set_goal", "views": moved, "prompt": "  "}, "prompt is empty"),
        j("no_views", {"id": 14, "cmd": "step"}, '"views"'),
        j("three_views", {"id": 15, "cmd": "step", "views": moved[:3]}, "expected 4"),
        j("views_a_number", {"id": 16, "cmd": "step", "views": 42}, "must be a directory"),
        j("view_items_numbers", {"id": 17, "cmd": "step", "views": [1, 2, 3, 4]}, "expected a path"),
        j("missing_dir", {"id": 18, "cmd": "step", "views": "/nonexistent/views"}, "not a directory"),
        j("dir_without_views", {"id": 19, "cmd": "step", "views": empty_dir}, "view 0 is missing"),
        j("ambiguous_view", {"id": 20, "cmd": "step", "views": ambiguous}, "ambiguous"),
        j("missing_file", {"id": 21, "cmd": "step", "views": ["/nonexistent/0.png"] + moved[1:]}, "No such file"),
        j("device_file", {"id": 22, "cmd": "step", "views": ["/dev/zero"] + moved[1:]}, "not a regular file"),
        j("bad_base64", {"id": 23, "cmd": "step", "views": [{"base64": "%%%"}] + moved[1:]}, "invalid base64"),
        j("corrupt_image", {"id": 24, "cmd": "step", "views": [{"base64": base64.b64encode(garbage).decode()}] + moved[1:]}, "cannot decode"),
        j("truncated_png", {"id": 25, "cmd": "step", "views": [{"base64": base64.b64encode(png[: len(png) // 2]).decode()}] + moved[1:]}, "cannot decode"),
        j("png_claiming_100000x100000", {"id": 26, "cmd": "step", "views": [{"base64": huge}] * 4}, "too large"),
        ("request_over_64_mib", oversized, "more than the limit", None),
    ]


def good_requests(views_root):
    """Step requests in four forms, cycled."""
    forms = []
    for name in ["moved", "goal", "rescaled"]:
        forms.append(("dir", os.path.join(views_root, name)))
    forms.append(("paths", view_files(views_root, "moved")))
    forms.append(("base64", [{"base64": b64(p)} for p in view_files(views_root, "goal")]))
    forms.append(("base64", [{"base64": b64(p)} for p in view_files(views_root, "rescaled")]))
    return forms


def percentile(sorted_values, q):
    if not sorted_values:
        return None
    return sorted_values[min(len(sorted_values) - 1, int(q * (len(sorted_values) - 1) + 0.5))]


def disconnect_cases(lastmeter, weights, views_root, failures):
    """Clients that go away mid-request, each against a server of its own; returns how many ran."""
    goal = os.path.join(views_root, "goal")
    moved = os.path.join(views_root, "moved")
    n = 0

    def finish(s, name, expect_stdout_empty=True, timeout=120):
        try:
            code = s.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            s.p.kill()
            failures.append(f"{name}: the server did not exit")
            return
        err = s.stderr_text()
        if code != 0:
            failures.append(f"{name}: exit {code}: {err}")
        if "panicked" in err or "internal error" in err:
            failures.append(f"{name}: panic: {err}")

    # 1. Input cut off inside a request line: not served, exit 0, nothing on stdout.
    for _ in range(2):
        s = Server(lastmeter, weights)
        s.p.stdin.write(b'{"id": 1, "cmd": "set_goal", "prompt": "chair", "views": "' + goal.encode())
        s.p.stdin.close()
        out = s.p.stdout.read()
        finish(s, "cut-off request")
        if out:
            failures.append(f"cut-off request: the server wrote {out[:200]!r}")
        n += 1
    # 2. Stdout closed before the reply: the server ends quietly.
    for _ in range(2):
        s = Server(lastmeter, weights)
        s.p.stdout.close()
        try:
            s.p.stdin.write(json.dumps({"id": 1, "cmd": "set_goal", "prompt": "chair", "views": goal}).encode() + b"\n")
            s.p.stdin.flush()
        except BrokenPipeError:
            pass
        finish(s, "closed stdout")
        n += 1
    # 3. SIGTERM while a step runs: whole replies only, exit 0.
    for _ in range(2):
        s = Server(lastmeter, weights)
        r = s.send({"id": 1, "cmd": "set_goal", "prompt": "chair", "views": goal})
        if not r.get("ok"):
            failures.append(f"signal: set_goal failed: {r}")
        out = []
        reader = threading.Thread(target=lambda: out.append(s.p.stdout.read()))
        reader.start()

        def write_steps():
            try:
                for i in range(200):
                    s.p.stdin.write(json.dumps({"id": i, "cmd": "step", "views": moved}).encode() + b"\n")
                    s.p.stdin.flush()
            except (BrokenPipeError, ValueError):
                pass

        writer = threading.Thread(target=write_steps)
        writer.start()
        time.sleep(0.3)
        s.p.send_signal(signal.SIGTERM)
        finish(s, "SIGTERM mid-step")
        reader.join()
        writer.join()
        data = out[0] if out else b""
        if data and not data.endswith(b"\n"):
            failures.append(f"SIGTERM mid-step: partial reply {data[-200:]!r}")
        for line in data.splitlines():
            try:
                json.loads(line)
            except ValueError:
                failures.append(f"SIGTERM mid-step: not a whole reply: {line[:200]!r}")
        n += 1
    return n


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lastmeter", required=True, help="the lastmeter binary")
    ap.add_argument("--weights", default=os.path.join(E2E, "weights"), help="weights directory (default: the e2e fixture's small models)")
    ap.add_argument("--views", default=os.path.join(E2E, "views"), help="directory with view sets goal/, moved/, rescaled/")
    ap.add_argument("--steps", type=int, default=200, help="good step requests")
    ap.add_argument("--bad-every", type=int, default=4, help="one bad request after every N good steps")
    ap.add_argument("--warmup", type=int, default=None, help="steps before the warm-up RSS (default: max(20, steps/10))")
    ap.add_argument("--max-seconds", type=float, default=None, help="stop the steps after this long (the report says how many ran)")
    ap.add_argument("--no-disconnects", action="store_true", help="skip the clients that go away mid-request")
    ap.add_argument("--json", action="store_true", help="print the report as one JSON line")
    args = ap.parse_args()
    warmup = args.warmup if args.warmup is not None else max(20, args.steps // 10)
    failures = []
    tmp = tempfile.mkdtemp(prefix="lastmeter-soak-")
    bad = bad_requests(args.views, tmp)
    good = good_requests(args.views)
    goal_dir = os.path.join(args.views, "goal")

    t_start = time.time()
    s = Server(args.lastmeter, args.weights)
    pid = s.p.pid
    # Step before set_goal (also proves the models are loaded: the reply comes after loading).
    r = s.send({"id": "early", "cmd": "step", "views": os.path.join(args.views, "moved")})
    if r.get("ok") is not False or "set_goal" not in r.get("error", ""):
        failures.append(f"step before set_goal: {r}")
    bad_count, bad_answered = 1, 1 if r.get("ok") is False else 0
    rss_start, fds_start = rss_kib(pid), open_fds(pid)
    r = s.send({"id": "goal", "cmd": "set_goal", "views": goal_dir, "prompt": "chair"})
    # Bad requests whose next request (a good one) was served.
    served_after_bad = 1 if r.get("ok") else 0
    if not r.get("ok"):
        failures.append(f"set_goal: {r}")
    latencies = []
    rss_warm = fds_warm = None
    rss_samples = []
    after_bad = None  # name of the last bad request, until a good one is served
    per_kind = {name: 0 for name, *_ in bad}
    steps_done = 0
    for i in range(args.steps):
        if args.max_seconds is not None and time.time() - t_start > args.max_seconds:
            break
        steps_done += 1
        form, views = good[i % len(good)]
        req = {"id": i, "cmd": "step", "views": views}
        t = time.perf_counter()
        r = s.send(req)
        latencies.append((time.perf_counter() - t) * 1e3)
        if not r.get("ok") or r.get("id") != i or "action" not in r:
            failures.append(f"step {i} ({form}) not served: {str(r)[:300]}")
        elif after_bad is not None:
            served_after_bad += 1
            after_bad = None
        if i + 1 == warmup:
            rss_warm, fds_warm = rss_kib(pid), open_fds(pid)
        if i % 100 == 0:
            rss_samples.append((i, rss_kib(pid), open_fds(pid)))
        # Episode bookkeeping: a reset now and then, a new goal less often.
        if i % 37 == 36:
            r = s.send({"id": f"reset{i}", "cmd": "reset"})
            if not r.get("ok"):
                failures.append(f"reset: {r}")
        if i % 101 == 100:
            r = s.send({"id": f"goal{i}", "cmd": "set_goal", "views": goal_dir, "prompt": "chair"})
            if not r.get("ok"):
                failures.append(f"set_goal {i}: {r}")
        if i % args.bad_every == args.bad_every - 1:
            name, raw, expect, rid = bad[(i // args.bad_every) % len(bad)]
            r = s.send_raw(raw)
            bad_count += 1
            per_kind[name] += 1
            if r.get("ok") is False and expect in r.get("error", "") and r.get("id") == rid:
                bad_answered += 1
            else:
                failures.append(f"bad request {name}: expected an error with {expect!r} and id {rid!r}, got {str(r)[:300]}")
            after_bad = name
    if rss_warm is None:
        rss_warm, fds_warm = rss_kib(pid), open_fds(pid)
    rss_end, fds_end = rss_kib(pid), open_fds(pid)
    r = s.send({"id": "bye", "cmd": "shutdown"})
    if not r.get("ok"):
        failures.append(f"shutdown: {r}")
    elif after_bad is not None:
        served_after_bad += 1
    try:
        code = s.p.wait(timeout=60)
    except subprocess.TimeoutExpired:
        s.p.kill()
        code = "timeout"
    if code != 0:
        failures.append(f"server exit {code}: {s.stderr_text()}")
    elapsed = time.time() - t_start
    disconnects = 0 if args.no_disconnects else disconnect_cases(args.lastmeter, args.weights, args.views, failures)
    lat = sorted(latencies)
    report = {
        "steps": steps_done,
        "steps_asked": args.steps,
        "bad_requests": bad_count,
        "bad_answered": bad_answered,
        "bad_kinds": len([k for k, v in per_kind.items() if v]) + 1,
        "served_after_bad": served_after_bad,
        "warmup_steps": warmup,
        "rss_kib_start": rss_start,
        "rss_kib_warm": rss_warm,
        "rss_kib_end": rss_end,
        "rss_kib_max_sampled": max([r for _, r, _ in rss_samples] + [rss_end]),
        "samples_every_100_steps": [[i, r, f] for i, r, f in rss_samples],
        "rss_growth_after_warmup_pct": round(100.0 * (rss_end - rss_warm) / rss_warm, 3),
        "fds_start": fds_start,
        "fds_warm": fds_warm,
        "fds_end": fds_end,
        "step_ms_p50": round(percentile(lat, 0.5), 2),
        "step_ms_p99": round(percentile(lat, 0.99), 2),
        "step_ms_max": round(lat[-1], 2),
        "elapsed_s": round(elapsed, 1),
        "disconnects": disconnects,
        "failures": failures[:50],
    }
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            print(f"{k}: {v}")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
