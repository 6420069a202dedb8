#!/usr/bin/env python3
"""PyTorch baselines for the criterion benches, same machine, same model sizes.

    python tools/bench_torch.py dinov2|decoder [--threads N] [--runs 10]
    python tools/bench_torch.py owlv2        # vision tower + heads at 960
    python tools/bench_torch.py owlv2_text   # text tower, one prompt
    python tools/bench_torch.py sam2_image      # hiera-large image embeddings, 1024x1024
    python tools/bench_torch.py sam2_decoder    # prompt encoder + mask decoder, 1 box

Prints the median and min wall time of a no_grad forward (after warm-up),
f32 on CPU, torch.set_num_threads = cores unless --threads says otherwise.
"""

import argparse
import os
import statistics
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
    import sys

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


def decoder_case():
    import sys

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from fixtures.decoder import ScoreDecoder

    model = ScoreDecoder(embed_dim=1024, pool_size=8, box_hidden=512, hidden=1024).eval()
    cur_b = torch.tensor([[612.0, 233.0, 801.0, 455.0]])
    goal_b = torch.tensor([[580.0, 201.0, 790.0, 470.0]])
    cur_e, goal_e = torch.randn(1, 1024, 16, 16), torch.randn(1, 1024, 16, 16)
    return "decoder released_b1_forward", lambda: model(cur_b, cur_e, goal_b, goal_e)


CASES = {"decoder": decoder_case, "dinov2": dinov2_case, "owlv2": owlv2_case, "owlv2_text": owlv2_text_case,
         "sam2_image": sam2_image_case, "sam2_decoder": sam2_decoder_case}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("case", choices=sorted(CASES))
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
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
    print(f"{name}: torch {torch.__version__}, {args.threads} threads, {args.runs} runs: "
          f"median {statistics.median(times) * 1e3:.1f} ms, min {min(times) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
