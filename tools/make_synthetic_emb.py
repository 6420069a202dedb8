#!/usr/bin/env python3
"""A synthetic embeddings directory of the paper's size, for measuring
`lastmeter train`'s memory (not committed: ~8 GB).

715 trajectories (the paper's count) of 4..20 steps (seeded; mean 12), each
step a [1024, 16, 16] f32 embedding (1 MiB, as DINOv2-L's object embedding)
with a zeroed background, random boxes and labels, in lastmeter's layout
(`goal.safetensors`, `NNN/steps.safetensors`, `NNN/actions.csv`), written with
numpy only.

    python tools/make_synthetic_emb.py OUT [--trajectories 715] [--seed 0]
"""

import argparse
import json
import os
import struct

import numpy as np


def write_safetensors(path, tensors):
    """tensors: list of (name, float32 array); the safetensors layout, header padded to 8 bytes."""
    header, offset = {}, 0
    for name, a in tensors:
        header[name] = {"dtype": "F32", "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    tmp = path + ".partial"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for _, a in tensors:
            f.write(np.ascontiguousarray(a, dtype="<f4").tobytes())
    os.replace(tmp, path)


def embedding(rng, n, c=1024):
    e = rng.standard_normal((n, c, 16, 16), dtype=np.float32)
    e += rng.standard_normal((1, c, 1, 1), dtype=np.float32)
    keep = np.zeros((n, 1, 16, 16), dtype=np.float32)
    for i in range(n):
        y, x = rng.integers(0, 6, 2)
        keep[i, :, y:y + 10, x:x + 10] = 1.0
    return e * keep


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--trajectories", type=int, default=715)
    ap.add_argument("--min-steps", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "target_object.txt"), "w") as f:
        f.write("chair\n")
    write_safetensors(os.path.join(args.out, "goal.safetensors"),
                      [("goal_box", np.array([600, 200, 790, 470], dtype=np.float32)), ("goal_embedding", embedding(rng, 1)[0])])
    steps = 0
    for t in range(args.trajectories):
        s = int(rng.integers(args.min_steps, args.max_steps + 1))
        d = os.path.join(args.out, f"{t:03d}")
        os.makedirs(d, exist_ok=True)
        x1 = rng.integers(0, 1700, s)
        y1 = rng.integers(0, 400, s)
        boxes = np.stack([x1, y1, x1 + rng.integers(20, 220, s), y1 + rng.integers(20, 240, s)], axis=1).astype(np.float32)
        write_safetensors(os.path.join(d, "steps.safetensors"), [("boxes", boxes), ("embeddings", embedding(rng, s))])
        actions = rng.integers(0, 3, (s, 3))
        with open(os.path.join(d, "actions.csv"), "w") as f:
            f.writelines(f"{a} {b} {c}\n" for a, b, c in actions)
        steps += s
    print(f"{args.out}: {args.trajectories} trajectories, {steps} steps, {steps * 1024 * 256 * 4 / 2**30:.2f} GiB of embeddings")


if __name__ == "__main__":
    main()
