#!/usr/bin/env python3
"""Puts the checkpoints into weights/ in the layout of docs/DESIGN.md.

    weights/dinov2/    <- facebook/dinov2-with-registers-large
    weights/owlv2/     <- google/owlv2-base-patch16-ensemble (+ tokenizer files)
    weights/sam2/      <- facebook/sam2.1-hiera-large
    weights/decoder/   <- --decoder-pth: a PyTorch reference decoder .pth, converted

Each is a checkpoint directory as Hugging Face `save_pretrained` writes it:
config.json + model.safetensors. Needs internet (or HF_ENDPOINT pointing at a
mirror), `huggingface_hub`, and for conversions `torch` + `safetensors`
(tools/requirements.txt). Files come through
`huggingface_hub.snapshot_download(repo_id, revision=..., local_dir=...,
allow_patterns=[...])`, which skips files already there.

    python tools/fetch_weights.py                        # the three hub models
    python tools/fetch_weights.py --only owlv2 --revision <commit>
    python tools/fetch_weights.py --decoder-pth runs/chair/weights/1000.pth
    python tools/fetch_weights.py --only decoder --decoder-pth 1000.pth   # no download
    python tools/fetch_weights.py --dry-run              # list what would come

Which files come: config.json, the weights, preprocessor/processor configs, and
for OWLv2 the tokenizer (tokenizer.json and/or vocab.json + merges.txt,
tokenizer_config.json, special_tokens_map.json). Weights are taken as
model.safetensors when the repo has it; else as sharded safetensors (merged
into one model.safetensors); else as pytorch_model.bin (or its shards),
converted to model.safetensors with `safetensors.torch.save_file` (tensors and
key names unchanged; the .bin is deleted afterwards). A repo that holds only an
original checkpoint (a SAM2 `.pt`) and no transformers config.json +
weights is reported as such: it needs transformers' conversion script
(src/transformers/models/sam2/convert_sam2_to_hf.py in the transformers
repository), or another revision.

The score decoder is not on the hub. `--decoder-pth` takes a state dict saved
by the PyTorch reference (`torch.save(model.state_dict())`): the decoder's own
keys, or a whole model's with the decoder under `action_decoder.`, with or
without DataParallel's `module.`. It needs the 18 tensors box_fc_layer.{0,2},
fc_layer{1,2,3,4}.0, fc_layer_{x,y,r} (.weight and .bias) with consistent
shapes, and writes weights/decoder/model.safetensors + config.json
{"embed_dim", "pool_size", "box_hidden", "hidden"}: box_hidden, hidden and
pool_size come from the shapes (box_fc_layer.2 is Linear(box_hidden, T*T) and
fc_layer1.0 Linear(2*T*T, hidden) with T = pool_size^2 tokens); embed_dim
(the DINOv2 width the decoder was trained on) leaves no trace in the weights
and comes from --embed-dim (default 1024).

Afterwards every directory is checked: config.json (its model_type) and
model.safetensors (a readable header whose tensors fill the file) must be
there, OWLv2's tokenizer too; the file sizes are printed. Exit status 0 when
every selected checkpoint is in place, 1 otherwise.
"""

import argparse
import json
import os
import struct
import sys

HUB_MODELS = {
    # name: (repo id, accepted config model_types, extra files taken when the repo has them)
    # (the hub's SAM2.1 checkpoints are video models, model_type "sam2_video")
    "dinov2": ("facebook/dinov2-with-registers-large", ("dinov2_with_registers",), ["preprocessor_config.json"]),
    "owlv2": ("google/owlv2-base-patch16-ensemble", ("owlv2",), [
        "preprocessor_config.json", "processor_config.json",
        "tokenizer.json", "vocab.json", "merges.txt", "tokenizer_config.json", "special_tokens_map.json",
        "added_tokens.json",
    ]),
    "sam2": ("facebook/sam2.1-hiera-large", ("sam2_video", "sam2"), ["preprocessor_config.json", "processor_config.json"]),
}
NAMES = [*HUB_MODELS, "decoder"]

DECODER_LAYERS = ["box_fc_layer.0", "box_fc_layer.2", "fc_layer1.0", "fc_layer2.0", "fc_layer3.0", "fc_layer4.0",
                  "fc_layer_x", "fc_layer_y", "fc_layer_r"]
DECODER_KEYS = [f"{layer}.{part}" for layer in DECODER_LAYERS for part in ("weight", "bias")]


class FetchError(Exception):
    """A checkpoint that cannot be put in place; the message says why."""


def human(n):
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1000


# ---------------------------------------------------------------------------
# The hub
# ---------------------------------------------------------------------------

class Hub:
    """The two huggingface_hub calls used here (tests substitute a fake)."""

    def __init__(self, token=None):
        self.token = token

    def list_files(self, repo_id, revision):
        hub = require("huggingface_hub", "downloading")
        return hub.list_repo_files(repo_id, revision=revision, token=self.token)

    def download(self, repo_id, revision, local_dir, allow_patterns):
        hub = require("huggingface_hub", "downloading")
        return hub.snapshot_download(repo_id, revision=revision, local_dir=local_dir,
                                     allow_patterns=allow_patterns, token=self.token)


def require(module, why):
    """Imports a module that only some paths need, with a clear error."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise FetchError(f"{why} needs the Python package {module.split('.')[0]!r} "
                         "(pip install -r tools/requirements.txt huggingface_hub)") from None


def hub_call(what, repo_id, fn, *args):
    try:
        return fn(*args)
    except FetchError:
        raise
    except Exception as e:  # huggingface_hub's errors: not found, gated, offline, HTTP
        raise FetchError(f"{repo_id}: {what} failed: {type(e).__name__}: {e}\n"
                         "  (needs internet, or HF_ENDPOINT set to a mirror; a gated repo needs HF_TOKEN or --token)"
                         ) from e


def plan(name, files):
    """(files to download, how the weights come: safetensors|sharded-safetensors|bin|sharded-bin)."""
    repo_id, _, extras = HUB_MODELS[name]
    files = set(files)
    if "model.safetensors" in files:
        kind, weights = "safetensors", ["model.safetensors"]
    elif "model.safetensors.index.json" in files:
        kind = "sharded-safetensors"
        weights = ["model.safetensors.index.json"] + sorted(
            f for f in files if f.startswith("model-") and f.endswith(".safetensors"))
    elif "pytorch_model.bin" in files:
        kind, weights = "bin", ["pytorch_model.bin"]
    elif "pytorch_model.bin.index.json" in files:
        kind = "sharded-bin"
        weights = ["pytorch_model.bin.index.json"] + sorted(
            f for f in files if f.startswith("pytorch_model-") and f.endswith(".bin"))
    else:
        kind, weights = None, []
    if kind is None or "config.json" not in files:
        originals = sorted(f for f in files if f.endswith((".pt", ".pth", ".ckpt")))
        found = ", ".join(sorted(files)) or "no files"
        if originals:
            raise FetchError(
                f"{repo_id}: the repo holds only original checkpoint(s) {', '.join(originals)}, no transformers "
                f"config.json + model.safetensors (it has: {found}). lastmeter loads transformers checkpoints: "
                "convert with transformers' src/transformers/models/sam2/convert_sam2_to_hf.py, or pass a "
                "--revision that has them.")
        missing = "config.json" if kind is not None else "model.safetensors / pytorch_model.bin"
        raise FetchError(f"{repo_id}: no {missing} in the repo (it has: {found})")
    if name == "owlv2" and "tokenizer.json" not in files and not {"vocab.json", "merges.txt"} <= files:
        raise FetchError(f"{repo_id}: no tokenizer (tokenizer.json, or vocab.json + merges.txt) in the repo")
    return ["config.json", *weights, *[f for f in extras if f in files]], kind


# ---------------------------------------------------------------------------
# Conversions
# ---------------------------------------------------------------------------

def unshare(state_dict):
    """Contiguous tensors, each with its own storage (save_file refuses tensors
    that share memory, e.g. tied weights)."""
    seen = set()
    out = {}
    for key, tensor in state_dict.items():
        tensor = tensor.contiguous()
        storage = tensor.untyped_storage().data_ptr()
        if tensor.numel() and storage in seen:
            tensor = tensor.clone()
        else:
            seen.add(storage)
        out[key] = tensor
    return out


def torch_load(path):
    torch = require("torch", f"reading {path}")
    if not os.path.isfile(path):
        raise FetchError(f"{path}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        if "Weights only load failed" in str(e):
            raise FetchError(f"{path}: not a plain PyTorch state dict (torch.load(weights_only=True) refuses it: "
                             "not a torch.save file, or a pickled model or other objects; save "
                             "model.state_dict() and convert that)") from e
        raise FetchError(f"{path}: cannot load as a PyTorch state dict: {type(e).__name__}: {e}") from e


def save_safetensors(state_dict, path):
    save_file = require("safetensors.torch", "writing model.safetensors").save_file
    tmp = path + ".partial"
    save_file(unshare(state_dict), tmp, metadata={"format": "pt"})
    os.replace(tmp, path)


def to_single_safetensors(directory, kind, files):
    """Turns the downloaded weights of `kind` into one model.safetensors."""
    if kind == "safetensors":
        return
    target = os.path.join(directory, "model.safetensors")
    sources = [os.path.join(directory, f) for f in files if f.endswith((".bin", ".safetensors"))]
    state_dict = {}
    for source in sources:
        if source.endswith(".safetensors"):
            part = require("safetensors.torch", "merging shards").load_file(source)
        else:
            part = torch_load(source)
        overlap = state_dict.keys() & part.keys()
        if overlap:
            raise FetchError(f"{source}: tensors also in another shard: {sorted(overlap)[:5]}")
        state_dict.update(part)
    print(f"  converting {', '.join(os.path.basename(s) for s in sources)} -> model.safetensors "
          f"({len(state_dict)} tensors)")
    save_safetensors(state_dict, target)
    for f in files:
        if f.endswith((".bin", ".index.json")) or (f.startswith("model-") and f.endswith(".safetensors")):
            os.remove(os.path.join(directory, f))


def strip_module(key):
    """Drops DataParallel's `module.` components."""
    return ".".join(part for part in key.split(".") if part != "module")


def decoder_state_dict(obj, source):
    """The decoder's 18 tensors out of a loaded .pth (see the module docstring)."""
    torch = require("torch", "converting the decoder")
    for wrapper in ("state_dict", "model_state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(wrapper), dict):
            obj = obj[wrapper]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise FetchError(f"{source}: not a state dict of tensors (found {type(obj).__name__})")
    sd = {strip_module(k): v for k, v in obj.items()}
    if any(k.startswith("action_decoder.") for k in sd):
        sd = {k[len("action_decoder."):]: v for k, v in sd.items() if k.startswith("action_decoder.")}
    missing = [k for k in DECODER_KEYS if k not in sd]
    if missing:
        sample = ", ".join(sorted(sd)[:8]) + (" ..." if len(sd) > 8 else "")
        raise FetchError(f"{source}: not a score decoder: missing {', '.join(missing)} (found {len(sd)} keys: {sample})")
    extra = sorted(set(sd) - set(DECODER_KEYS))
    if extra:
        print(f"  ignoring {len(extra)} decoder keys that are not part of the score decoder: {', '.join(extra[:8])}")
    return {k: sd[k] for k in DECODER_KEYS}


def decoder_config(sd, source, embed_dim):
    """config.json from the shapes; every shape is checked against it."""
    def shape(key):
        return tuple(sd[key].shape)

    w0, w2, w1 = shape("box_fc_layer.0.weight"), shape("box_fc_layer.2.weight"), shape("fc_layer1.0.weight")
    if len(w0) != 2 or len(w2) != 2 or len(w1) != 2:
        raise FetchError(f"{source}: box_fc_layer.0/2 and fc_layer1.0 weights must be 2-d, found {w0}, {w2}, {w1}")
    box_hidden, t2, hidden = w0[0], w2[0], w1[0]
    pool_size = round(t2 ** 0.25)
    if pool_size < 1 or pool_size ** 4 != t2:
        raise FetchError(f"{source}: box_fc_layer.2.weight is {w2}: its {t2} outputs are not T*T with "
                         "T = pool_size^2 tokens")
    expected = {
        "box_fc_layer.0.weight": (box_hidden, 8), "box_fc_layer.0.bias": (box_hidden,),
        "box_fc_layer.2.weight": (t2, box_hidden), "box_fc_layer.2.bias": (t2,),
        "fc_layer1.0.weight": (hidden, 2 * t2), "fc_layer1.0.bias": (hidden,),
    }
    for layer in ("fc_layer2.0", "fc_layer3.0", "fc_layer4.0"):
        expected[f"{layer}.weight"], expected[f"{layer}.bias"] = (hidden, hidden), (hidden,)
    for layer in ("fc_layer_x", "fc_layer_y", "fc_layer_r"):
        expected[f"{layer}.weight"], expected[f"{layer}.bias"] = (3, hidden), (3,)
    wrong = [f"{k}: expected {list(v)}, found {list(shape(k))}" for k, v in expected.items() if shape(k) != v]
    if wrong:
        raise FetchError(f"{source}: inconsistent decoder shapes (box_hidden {box_hidden}, pool_size {pool_size}, "
                         f"hidden {hidden}):\n  " + "\n  ".join(wrong))
    return {"embed_dim": embed_dim, "pool_size": pool_size, "box_hidden": box_hidden, "hidden": hidden}


def convert_decoder(pth, out_dir, embed_dim=1024, dry_run=False):
    torch = require("torch", "converting the decoder")
    sd = decoder_state_dict(torch_load(pth), pth)
    config = decoder_config(sd, pth, embed_dim)
    dtypes = {v.dtype for v in sd.values()}
    if not all(d.is_floating_point for d in dtypes):
        raise FetchError(f"{pth}: decoder tensors must be floating point, found {sorted(map(str, dtypes))}")
    if torch.float64 in dtypes:
        sd = {k: v.float() if v.dtype == torch.float64 else v for k, v in sd.items()}
    print(f"decoder: {pth} -> {out_dir}  config {json.dumps(config)}  (embed_dim is --embed-dim's: "
          "the weights do not fix it)")
    if dry_run:
        return
    os.makedirs(out_dir, exist_ok=True)
    save_safetensors(sd, os.path.join(out_dir, "model.safetensors"))
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
        f.write("\n")


# ---------------------------------------------------------------------------
# Checks
# ---------------------------------------------------------------------------

def safetensors_summary(path):
    """(tensor count, dtypes) from the header, which must describe the whole file."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) != 8:
            raise FetchError(f"{path}: too short for a safetensors file ({size} bytes)")
        (n,) = struct.unpack("<Q", head)
        if n > min(size - 8, 100_000_000):
            raise FetchError(f"{path}: not a safetensors file (header length {n}, file {size} bytes)")
        try:
            header = json.loads(f.read(n))
        except ValueError as e:
            raise FetchError(f"{path}: unreadable safetensors header: {e}") from e
    tensors = {k: v for k, v in header.items() if k != "__metadata__"}
    end = max((v["data_offsets"][1] for v in tensors.values()), default=0)
    if 8 + n + end != size:
        raise FetchError(f"{path}: truncated or padded: the header describes {8 + n + end} bytes, the file has {size}")
    return len(tensors), sorted({v["dtype"] for v in tensors.values()})


def verify(name, directory):
    """Checks a checkpoint directory and prints its files; raises FetchError."""
    config_path = os.path.join(directory, "config.json")
    weights_path = os.path.join(directory, "model.safetensors")
    for path in (config_path, weights_path):
        if not os.path.isfile(path):
            raise FetchError(f"{name}: {path} is missing")
    try:
        with open(config_path) as f:
            config = json.load(f)
    except ValueError as e:
        raise FetchError(f"{config_path}: not JSON: {e}") from e
    if name in HUB_MODELS:
        expected = HUB_MODELS[name][1]
        if config.get("model_type") not in expected:
            raise FetchError(f"{config_path}: model_type {config.get('model_type')!r}, expected {' or '.join(map(repr, expected))}")
    else:
        missing = [k for k in ("embed_dim", "pool_size", "box_hidden", "hidden") if not isinstance(config.get(k), int)]
        if missing:
            raise FetchError(f"{config_path}: missing integer fields {missing}")
    if name == "owlv2":
        have = set(os.listdir(directory))
        if "tokenizer.json" not in have and not {"vocab.json", "merges.txt"} <= have:
            raise FetchError(f"{name}: {directory} has no tokenizer (tokenizer.json, or vocab.json + merges.txt)")
    count, dtypes = safetensors_summary(weights_path)
    print(f"{name}: {directory}  ({count} tensors, {'/'.join(dtypes)})")
    total = 0
    for entry in sorted(os.listdir(directory)):
        path = os.path.join(directory, entry)
        if os.path.isfile(path):
            total += os.path.getsize(path)
            print(f"  {entry:<28} {human(os.path.getsize(path)):>10}")
    print(f"  {'total':<28} {human(total):>10}")


# ---------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------

def fetch(name, out, revision, hub, dry_run):
    repo_id = HUB_MODELS[name][0]
    directory = os.path.join(out, name)
    files = hub_call("listing the files", repo_id, hub.list_files, repo_id, revision)
    patterns, kind = plan(name, files)
    at = f"@{revision}" if revision else ""
    print(f"{name}: {repo_id}{at} -> {directory}: {', '.join(patterns)}"
          + ("" if kind == "safetensors" else f"  (weights as {kind}: converted to model.safetensors)"))
    if dry_run:
        return
    if kind != "safetensors" and converted_before(directory):
        # The converted weights are there and the originals were deleted: fetch only the small files.
        print(f"  {directory}/model.safetensors was converted before: kept (delete it to fetch the weights again)")
        patterns = [f for f in patterns if not f.endswith((".bin", ".safetensors", ".index.json"))]
        kind = "safetensors"
    hub_call("downloading", repo_id, hub.download, repo_id, revision, directory, patterns)
    missing = [f for f in patterns if not os.path.isfile(os.path.join(directory, f))]
    if missing:
        raise FetchError(f"{repo_id}: download finished without {', '.join(missing)} in {directory}")
    to_single_safetensors(directory, kind, patterns)
    verify(name, directory)


def converted_before(directory):
    path = os.path.join(directory, "model.safetensors")
    try:
        return os.path.isfile(path) and safetensors_summary(path)[0] > 0
    except FetchError:
        return False


def parse_revisions(values, names):
    """--revision REV (every repo) and/or NAME=REV (that repo; wins), repeatable."""
    revisions, specific = {}, {}
    for value in values or []:
        name, sep, rev = value.partition("=")
        if sep and name in HUB_MODELS:
            specific[name] = rev
        elif sep and name in NAMES:
            raise SystemExit(f"--revision {value}: {name} is not downloaded")
        else:
            revisions.update({n: value for n in names if n in HUB_MODELS})
    return {**revisions, **specific}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="weights", help="weights directory (default: weights)")
    ap.add_argument("--only", action="append", choices=NAMES,
                    help="only this checkpoint, repeatable (default: the three hub models, and the decoder "
                         "when --decoder-pth is given)")
    ap.add_argument("--revision", action="append", metavar="[NAME=]REV",
                    help="a branch, tag or commit: for every repo, or NAME=REV for one (repeatable)")
    ap.add_argument("--decoder-pth", metavar="PATH", help="convert this PyTorch reference decoder into OUT/decoder")
    ap.add_argument("--embed-dim", type=int, default=1024,
                    help="the decoder's embed_dim for its config.json (default 1024, DINOv2-L)")
    ap.add_argument("--token", help="Hugging Face token (default: HF_TOKEN or the cached login)")
    ap.add_argument("--dry-run", action="store_true", help="say what would be fetched and converted; write nothing")
    args = ap.parse_args(argv)

    names = args.only or [*HUB_MODELS, *(["decoder"] if args.decoder_pth else [])]
    if "decoder" in names and not args.decoder_pth:
        ap.error("--only decoder needs --decoder-pth")
    revisions = parse_revisions(args.revision, names)
    hub = Hub(token=args.token)

    failed = []
    for name in dict.fromkeys(names):
        try:
            if name == "decoder":
                out_dir = os.path.join(args.out, "decoder")
                convert_decoder(args.decoder_pth, out_dir, args.embed_dim, args.dry_run)
                if not args.dry_run:
                    verify(name, out_dir)
            else:
                fetch(name, args.out, revisions.get(name), hub, args.dry_run)
        except FetchError as e:
            print(f"error: {e}", file=sys.stderr)
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
