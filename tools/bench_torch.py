#!/usr/bin/env python3
"""PyTorch baselines for the criterion benches, same machine, same model sizes.

    python tools/bench_torch.py dinov2|decoder [--threads N] [--runs 10]
    python tools/bench_torch.py owlv2        # vision tower + heads at 960
    python tools/bench_torch.py owlv2_text   # text tower, one prompt
    python tools/bench_torch.py sam2_image      # hiera-large image embeddings, 1024x1024
    python tools/bench_torch.py sam2_decoder    # prompt encoder + mask decoder, 1 box
    python tools/bench_torch.py attention_owlv2 # SDPA alone on benches/attention.rs's shapes
    python tools/bench_torch.py gemm_dinov2_fc1 # one linear layer on benches/gemm.rs's shapes
    python tools/bench_torch.py step_reference  # the whole step as the reference runs it (goal every step)
    python tools/bench_torch.py step_cached     # the whole step with the goal computed once

The step cases run tools/fixtures/e2e.py's TorchPipeline (docs/DESIGN.md section 2 with
transformers models) at the real sizes with random weights on the bundled
photographs (tests/fixtures/e2e/views), and print one run's per-stage times
before the timed runs (as benches/step.rs does).

Prints the median and min wall time of a no_grad forward (after warm-up),
f32 on CPU, torch.set_num_threads = cores unless --threads says otherwise.
"""

import argparse
import os
import statistics
import sys
import time

import torch


def dinov2_case():
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    cfg = Dinov2WithRegistersConfig(
        hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, patch_size=14, image_size=518,
        num_register_tokens=4, layer_norm_eps=1e-6,
    )
    model = Dinov2WithRegistersModel(cfg).eval()
    x = torch.randn(1, 3, 476, 476)
    return "dinov2 vitl14_reg4_476_forward", lambda: model(pixel_values=x)


def _owlv2_base():
    from transformers import Owlv2Config, Owlv2ForObjectDetection

    cfg = Owlv2Config(text_config={}, vision_config=dict(image_size=960, patch_size=16))
    model = Owlv2ForObjectDetection(cfg).eval()
    # "a photo of a chair", padded to 16 tokens with "!" (id 0), as OWLv2's processor does.
    ids = torch.tensor([[49406, 320, 1125, 539, 320, 4269, 49407] + [0] * 9])
    mask = (torch.arange(16) < 7).long()[None]
    return model, ids, mask


def owlv2_case():
    """Vision tower + heads on one 960x960 image, text embeddings computed once (as benches/owlv2.rs)."""
    model, ids, mask = _owlv2_base()
    x = torch.randn(1, 3, 960, 960)
    with torch.no_grad():
        query_embeds = model.owlv2.get_text_features(input_ids=ids, attention_mask=mask).pooler_output
        query_embeds = query_embeds / torch.linalg.norm(query_embeds, dim=-1, keepdim=True)
    query_mask = ids[None, :, 0] > 0

    def run():
        feature_map = model.image_embedder(pixel_values=x)[0]
        b, h, w, d = feature_map.shape
        feats = feature_map.reshape(b, h * w, d)
        logits = model.class_predictor(feats, query_embeds[None], query_mask)[0]
        return logits, model.box_predictor(feats, feature_map), model.objectness_predictor(feats)

    return "owlv2 base16_960_vision_heads", run


def owlv2_text_case():
    """The text tower (+ projection) on one 16-token prompt."""
    model, ids, mask = _owlv2_base()
    return "owlv2 base16_text_one_prompt", lambda: model.owlv2.get_text_features(input_ids=ids, attention_mask=mask)


def _sam2_large():
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from fixtures.sam2 import hiera_large_config
    from transformers import Sam2Model

    cfg = hiera_large_config()
    cfg._attn_implementation = "sdpa"
    return Sam2Model(cfg).eval()


def sam2_image_case():
    model = _sam2_large()
    x = torch.randn(1, 3, 1024, 1024)
    return "sam2 hiera_large_1024_image_embeddings", lambda: model.get_image_embeddings(x)


def sam2_decoder_case():
    model = _sam2_large()
    with torch.no_grad():
        emb = model.get_image_embeddings(torch.randn(1, 3, 1024, 1024))
    boxes = torch.tensor([[[212.0, 310.5, 640.0, 902.0]]])
    return (
        "sam2 hiera_large_prompt_and_mask_decoder_1_box",
        lambda: model(image_embeddings=emb, input_boxes=boxes, multimask_output=False),
    )


def sam2_track_case():
    """One tracked frame of Sam2VideoModel (streaming) with the memory bank full: image
    encoder, memory attention, SAM head, memory encoder (what `lastmeter bench sam2-track` runs)."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from fixtures.sam2 import hiera_large_config
    from fixtures.sam2_video import make_processor
    from transformers import Sam2VideoConfig, Sam2VideoModel

    image_cfg = hiera_large_config()
    cfg = Sam2VideoConfig(vision_config=image_cfg.vision_config.to_dict(), prompt_encoder_config=image_cfg.prompt_encoder_config.to_dict(),
                          mask_decoder_config=image_cfg.mask_decoder_config.to_dict())
    cfg._attn_implementation = "sdpa"
    model = Sam2VideoModel(cfg).eval()
    processor = make_processor(1024)
    session = processor.init_video_session(inference_device="cpu", dtype=torch.float32)
    processor.add_inputs_to_inference_session(session, frame_idx=0, obj_ids=1, input_boxes=[[[212.0, 310.5, 640.0, 902.0]]],
                                              original_size=(1024, 1024))
    x = torch.randn(3, 1024, 1024)
    fill = max(cfg.num_maskmem, cfg.max_object_pointers_in_encoder)
    with torch.no_grad():
        for _ in range(fill):
            model(inference_session=session, frame=x)
    return "sam2 hiera_large_video_tracked_frame_full_bank", lambda: model(inference_session=session, frame=x)


def decoder_case():
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from fixtures.decoder import ScoreDecoder

    model = ScoreDecoder(embed_dim=1024, pool_size=8, box_hidden=512, hidden=1024).eval()
    cur_b = torch.tensor([[612.0, 233.0, 801.0, 455.0]])
    goal_b = torch.tensor([[580.0, 201.0, 790.0, 470.0]])
    cur_e, goal_e = torch.randn(1, 1024, 16, 16), torch.randn(1, 1024, 16, 16)
    return "decoder released_b1_forward", lambda: model(cur_b, cur_e, goal_b, goal_e)


# benches/attention.rs's shapes: (batch, heads, tokens, head_dim).
ATTENTION_SHAPES = {"dinov2": (1, 16, 1161, 64), "owlv2": (1, 12, 3601, 64),
                    "sam2_global": (1, 8, 4096, 72), "sam2_window": (1024, 2, 64, 72)}


def _attention_case(shape):
    def case():
        b, h, n, hd = ATTENTION_SHAPES[shape]
        # From one fused [B, N, 3D] projection, as the models' attention reads it.
        qkv = torch.randn(b, n, 3, h, hd).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        sdpa = torch.nn.functional.scaled_dot_product_attention
        return f"attention {shape} sdpa", lambda: sdpa(q, k, v).transpose(1, 2).reshape(b, n, h * hd)
    return case


# benches/gemm.rs's shapes: (tokens m, inputs k, outputs n).
GEMM_SHAPES = {"dinov2_fc1": (1161, 1024, 4096), "dinov2_fc2": (1161, 4096, 1024), "dinov2_qkv": (1161, 1024, 3072),
               "owlv2_fc1": (3601, 768, 3072), "owlv2_fc2": (3601, 3072, 768),
               "hiera_s1_fc1": (65536, 144, 576), "hiera_s1_fc2": (65536, 576, 144),
               "hiera_s3_fc1": (4096, 576, 2304), "hiera_s3_fc2": (4096, 2304, 576), "hiera_s3_qkv": (4096, 576, 1728)}


def _gemm_case(shape):
    def case():
        m, k, n = GEMM_SHAPES[shape]
        # The weight as nn.Linear holds it, [n, k]; no bias (the Rust bench has no epilogue).
        a, w = torch.randn(m, k), torch.randn(n, k)
        return f"gemm {shape} {m}x{k}x{n} linear", lambda: torch.nn.functional.linear(a, w)
    return case


def _real_pipeline():
    """TorchPipeline at the real sizes (random init), with the committed CLIP tokenizer files."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from transformers import (Dinov2WithRegistersConfig, Dinov2WithRegistersModel, Owlv2ImageProcessor,
                              Owlv2Processor, Sam2ImageProcessor, Sam2Model, Sam2Processor)
    from fixtures.decoder import ScoreDecoder
    from fixtures.e2e import TorchPipeline, load_gz_tokenizer

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    # Seeded: the random detector's detections (how many boxes the post-processing and its
    # pairwise box merging see) must be the same from run to run.
    torch.manual_seed(0)
    dinov2 = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(
        hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, patch_size=14, image_size=518,
        num_register_tokens=4, layer_norm_eps=1e-6))
    owlv2, _, _ = _owlv2_base()
    sam2 = _sam2_large()
    decoder = ScoreDecoder(embed_dim=1024, pool_size=8, box_hidden=512, hidden=1024)
    tokenizer = load_gz_tokenizer(os.path.join(root, "tests", "fixtures", "owlv2", "tokenizer"))
    owl_proc = Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": 960, "width": 960}), tokenizer=tokenizer)
    sam_proc = Sam2Processor(image_processor=Sam2ImageProcessor(size={"height": 1024, "width": 1024}))
    pipe = TorchPipeline(dinov2.eval(), owlv2.eval(), owl_proc, sam2.eval(), sam_proc, decoder.eval())
    views = os.path.join(root, "tests", "fixtures", "e2e", "views")
    goal = TorchPipeline.load_views(os.path.join(views, "goal"))
    current = TorchPipeline.load_views(os.path.join(views, "moved"))
    return pipe, goal, current


def _stage_timer(pipe):
    """Wraps the pipeline's stages to record their wall times (ms) into the returned dict."""
    times = {}
    for name in ("detect", "segment", "encode"):
        inner = getattr(pipe, name)

        def timed(*a, _inner=inner, _name=name, **k):
            t = time.perf_counter()
            out = _inner(*a, **k)
            times[_name] = times.get(_name, 0.0) + (time.perf_counter() - t) * 1e3
            return out

        setattr(pipe, name, timed)
    return times


def _step_case(cached):
    pipe, goal, current = _real_pipeline()
    prompt = pipe.prepare_prompt("chair")
    times = _stage_timer(pipe)
    with torch.no_grad():
        goal_obs = pipe.observe(goal, prompt)
        print(f"goal stages (ms): { {k: round(v, 1) for k, v in times.items()} }, {len(goal_obs['scores'])} detections")
        times.clear()
        res = pipe.step(goal_obs, pipe.observe(current, prompt))
        print(f"current stages (ms): { {k: round(v, 1) for k, v in times.items()} }, action {res['action']}")
    if cached:
        return "step real_size_warm_current_only", lambda: pipe.step(goal_obs, pipe.observe(current, prompt))
    return "step real_size_reference_goal_and_current", lambda: pipe.step(pipe.observe(goal, prompt), pipe.observe(current, prompt))


def step_reference_case():
    return _step_case(cached=False)


def step_cached_case():
    return _step_case(cached=True)


CASES = {"decoder": decoder_case, "dinov2": dinov2_case, "owlv2": owlv2_case, "owlv2_text": owlv2_text_case,
         "sam2_image": sam2_image_case, "sam2_decoder": sam2_decoder_case, "sam2_track": sam2_track_case,
         "step_reference": step_reference_case, "step_cached": step_cached_case,
         # `lastmeter bench step`'s name for the warm step.
         "step": step_cached_case,
         **{f"attention_{a}": _attention_case(a) for a in ATTENTION_SHAPES},
         **{f"gemm_{g}": _gemm_case(g) for g in GEMM_SHAPES}}


def peak_rss_mb():
    """VmHWM of this process (Linux), MiB."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("case", choices=sorted(CASES))
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="one JSON line (what tools/compare_speed.py reads)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    name, fn = CASES[args.case]()
    times = []
    with torch.no_grad():
        for _ in range(args.warmup):
            fn()
        for _ in range(args.runs):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
    if args.json:
        import json
        print(json.dumps({"case": args.case, "name": name, "torch": torch.__version__, "threads": args.threads,
                          "runs_ms": [t * 1e3 for t in times], "median_ms": statistics.median(times) * 1e3,
                          "min_ms": min(times) * 1e3, "peak_rss_mb": peak_rss_mb()}))
        return
    print(f"{name}: torch {torch.__version__}, {args.threads} threads, {args.runs} runs: "
          f"median {statistics.median(times) * 1e3:.1f} ms, min {min(times) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
