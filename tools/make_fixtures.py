#!/usr/bin/env python3
"""Writes the parity fixtures under tests/fixtures/<model>/<case>/.

Each case is a seeded random model built by transformers from a small config
(every parameter re-randomised, LayerNorms, layer scales and biases included),
saved with save_pretrained, plus the forward inputs and the expected outputs.

    python tools/make_fixtures.py                   # all committed fixtures
    python tools/make_fixtures.py --model dinov2    # one model
    python tools/make_fixtures.py --full DIR        # full-size DINOv2 case (not committed; see tests)
    python tools/make_fixtures.py --model owlv2 --full DIR   # full-size OWLv2 case
    python tools/make_fixtures.py --model sam2_video   # SAM2.1 video tracking, streamed (tests/fixtures/sam2_video)
    python tools/make_fixtures.py --model sam2_video --full DIR   # full-size hiera-large video case (not committed)
    python tools/make_fixtures.py --model e2e      # end-to-end step fixture (tests/fixtures/e2e)
    python tools/make_fixtures.py --model e2e_track   # end-to-end tracking episodes (tests/fixtures/e2e_track; needs e2e)
    python tools/make_fixtures.py --model pil_resize   # Pillow's view resize on the committed photographs
    python tools/make_fixtures.py --model train    # training loop, scheduler, .pt reader (tests/fixtures/train)
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from fixtures import decoder, dinov2, e2e, e2e_track, interpolate, object_embedding, owlv2, pil_resize, sam2, sam2_video, train  # noqa: E402

MODELS = {
    "decoder": decoder,
    "dinov2": dinov2,
    "e2e": e2e,
    "e2e_track": e2e_track,
    "interpolate": interpolate,
    "object_embedding": object_embedding,
    "owlv2": owlv2,
    "pil_resize": pil_resize,
    "sam2": sam2,
    "sam2_video": sam2_video,
    "train": train,
}
ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests", "fixtures")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=sorted(MODELS), action="append", help="only these models (default: all)")
    ap.add_argument("--out", default=ROOT, help="fixture root (default: tests/fixtures)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--full", metavar="DIR", help="write the full-size DINOv2 case to DIR instead")
    args = ap.parse_args()
    if args.full:
        MODELS[(args.model or ["dinov2"])[0]].make_full(args.full, args.seed)
        return
    for name in args.model or sorted(MODELS):
        MODELS[name].make_all(os.path.join(args.out, name), args.seed)
        print(f"wrote {os.path.join(args.out, name)}")


if __name__ == "__main__":
    main()
