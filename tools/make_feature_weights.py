#!/usr/bin/env python3
"""Writes a weights directory for the simulator whose DINOv2 is wider than the test fixture's.

    python3 tools/make_feature_weights.py OUT [--hidden 256] [--layers 2] [--seed 0]

OUT/dinov2/   a Dinov2WithRegistersModel checkpoint (config.json + model.safetensors, f32) with
              seeded random weights of the test fixture's kind (tests/fixtures/e2e/weights/dinov2:
              weights ~ 1/sqrt(fan_in), LayerNorm gains ~ 1, layer scales ~ 0.5, position
              embeddings ~ 0.5), `--hidden` wide (heads of 64), `--layers` deep;
OUT/decoder/  a tiny random decoder with embed_dim = --hidden (extraction loads a decoder; the
              experiment trains its own at the released size);
OUT/owlv2/, OUT/sam2/  copies of the test fixture's (unused with ground-truth masks).

This is the "feature extractor width" of the simulator's experiment: with no pretrained weights
(the hub is out of reach), a random DINOv2 is a random projection of each 14 x 14 patch plus its
position; a wider one keeps more of the patch. Needs numpy only.
"""

import argparse
import json
import os
import shutil
import struct

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURE = os.path.join(HERE, "..", "tests", "fixtures", "e2e", "weights")


def write_safetensors(path, tensors):
    """Minimal safetensors writer: f32 tensors in insertion order."""
    header, blobs, offset = {}, [], 0
    for name, a in tensors.items():
        a = np.ascontiguousarray(a, dtype="<f4")
        header[name] = {"dtype": "F32", "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        blobs.append(a.tobytes())
        offset += a.nbytes
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path + ".partial", "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)
    os.replace(path + ".partial", path)


def dinov2(rng, d, layers, patch=14, image=518, registers=4):
    g = image // patch
    lin = lambda o, i: rng.normal(0.0, 1.0 / np.sqrt(i), (o, i))
    bias = lambda n: rng.normal(0.0, 0.1, n)
    t = {
        "embeddings.cls_token": rng.normal(0.0, 0.5, (1, 1, d)),
        "embeddings.mask_token": rng.normal(0.0, 0.5, (1, d)),
        "embeddings.register_tokens": rng.normal(0.0, 0.5, (1, registers, d)),
        "embeddings.position_embeddings": rng.normal(0.0, 0.5, (1, 1 + g * g, d)),
        "embeddings.patch_embeddings.projection.weight": rng.normal(0.0, 1.0 / np.sqrt(3 * patch * patch), (d, 3, patch, patch)),
        "embeddings.patch_embeddings.projection.bias": bias(d),
    }
    for i in range(layers):
        p = f"encoder.layer.{i}"
        for n in ("attention.attention.query", "attention.attention.key", "attention.attention.value", "attention.output.dense"):
            t[f"{p}.{n}.weight"] = lin(d, d)
            t[f"{p}.{n}.bias"] = bias(d)
        for n in ("norm1", "norm2"):
            t[f"{p}.{n}.weight"] = 1.0 + rng.normal(0.0, 0.15, d)
            t[f"{p}.{n}.bias"] = bias(d)
        t[f"{p}.layer_scale1.lambda1"] = rng.uniform(0.0, 1.0, d)
        t[f"{p}.layer_scale2.lambda1"] = rng.uniform(0.0, 1.0, d)
        t[f"{p}.mlp.fc1.weight"] = lin(4 * d, d)
        t[f"{p}.mlp.fc1.bias"] = bias(4 * d)
        t[f"{p}.mlp.fc2.weight"] = lin(d, 4 * d)
        t[f"{p}.mlp.fc2.bias"] = bias(d)
    t["layernorm.weight"] = 1.0 + rng.normal(0.0, 0.15, d)
    t["layernorm.bias"] = bias(d)
    return t


def decoder(rng, embed, pool=8, box_hidden=4, hidden=4):
    t2 = pool**4
    t = {}
    for name, i, o in (
        ("box_fc_layer.0", 8, box_hidden),
        ("box_fc_layer.2", box_hidden, t2),
        ("fc_layer1.0", 2 * t2, hidden),
        ("fc_layer2.0", hidden, hidden),
        ("fc_layer3.0", hidden, hidden),
        ("fc_layer4.0", hidden, hidden),
        ("fc_layer_x", hidden, 3),
        ("fc_layer_y", hidden, 3),
        ("fc_layer_r", hidden, 3),
    ):
        k = 1.0 / np.sqrt(i)
        t[f"{name}.weight"] = rng.uniform(-k, k, (o, i))
        t[f"{name}.bias"] = rng.uniform(-k, k, o)
    return t, {"embed_dim": embed, "pool_size": pool, "box_hidden": box_hidden, "hidden": hidden}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out")
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.hidden % 64 and a.hidden > 64:
        ap.error("--hidden must be a multiple of 64 (heads of 64)")
    rng = np.random.default_rng(a.seed)
    os.makedirs(os.path.join(a.out, "dinov2"), exist_ok=True)
    with open(os.path.join(FIXTURE, "dinov2", "config.json")) as f:
        cfg = json.load(f)
    cfg.update({"hidden_size": a.hidden, "num_attention_heads": max(1, a.hidden // 64), "num_hidden_layers": a.layers, "dtype": "float32"})
    cfg["stage_names"] = ["stem"] + [f"stage{i + 1}" for i in range(a.layers)]
    cfg["out_features"], cfg["out_indices"] = [f"stage{a.layers}"], [a.layers]
    with open(os.path.join(a.out, "dinov2", "config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
    write_safetensors(os.path.join(a.out, "dinov2", "model.safetensors"), dinov2(rng, a.hidden, a.layers))
    os.makedirs(os.path.join(a.out, "decoder"), exist_ok=True)
    t, dcfg = decoder(rng, a.hidden)
    with open(os.path.join(a.out, "decoder", "config.json"), "w") as f:
        json.dump(dcfg, f, indent=2)
    write_safetensors(os.path.join(a.out, "decoder", "model.safetensors"), t)
    for m in ("owlv2", "sam2"):
        dst = os.path.join(a.out, m)
        if os.path.exists(dst):
            shutil.rmtree(dst)
        shutil.copytree(os.path.join(FIXTURE, m), dst)
    print(json.dumps({"out": a.out, "hidden": a.hidden, "layers": a.layers, "seed": a.seed}))


if __name__ == "__main__":
    main()
