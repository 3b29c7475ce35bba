#!/usr/bin/env python3
"""Time one recurrent step of the PyTorch port of the EReFormer reference (tools/reference-port).

Random weights, eval mode, torch.no_grad(), fp32, batch 1, a fresh torch.rand input every step,
the recurrent state carried across all steps (reset once before the first warm-up step).
GRViT attention runs in the reference's N x N form.

  python time_step.py --preset swin-t --height 256 --width 336 --threads 2 --warmup 3 --steps 10 [--json]
"""

import argparse
import json
import os
import resource
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ereformer_ref as ref  # noqa: E402


def percentile(xs, p):
    xs = sorted(xs)
    if len(xs) == 1:
        return xs[0]
    k = (len(xs) - 1) * p / 100.0
    lo = int(k)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="swin-t", choices=sorted(ref.PRESETS))
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=336)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    a = ap.parse_args()

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    # img_size = input size: the reference builds its decoder sizes from img_size (quirk 5)
    model = ref.build_preset(a.preset, (a.height, a.width))
    ref.random_init_(model, a.seed)
    model = model.float().eval()
    model.check_input_size(a.height, a.width)
    n_params = sum(p.numel() for p in model.parameters())

    times_ms = []
    states = None
    finite = True
    with torch.no_grad():
        for i in range(a.warmup + a.steps):
            x = torch.rand(1, 3, a.height, a.width)
            t0 = time.perf_counter()
            depth, states = model(x, states)
            dt = (time.perf_counter() - t0) * 1e3
            finite &= bool(torch.isfinite(depth).all()) and all(bool(torch.isfinite(s).all()) for s in states)
            if i >= a.warmup:
                times_ms.append(dt)
            elif not a.json:
                print(f"warmup {i}: {dt:.1f} ms", flush=True)

    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    res = {
        "impl": "pytorch-reference-port (spec-written, GRViT NxN)",
        "preset": a.preset,
        "height": a.height,
        "width": a.width,
        "threads": torch.get_num_threads(),
        "warmup": a.warmup,
        "steps": a.steps,
        "median_ms": statistics.median(times_ms) if times_ms else None,
        "min_ms": min(times_ms) if times_ms else None,
        "p95_ms": percentile(times_ms, 95) if times_ms else None,
        "step_ms": [round(t, 3) for t in times_ms],
        "peak_rss_mb": round(peak_rss_mb, 1),
        "params": n_params,
        "outputs_finite": finite,
        "torch_version": torch.__version__,
    }
    if a.json:
        print(json.dumps(res))
    else:
        print(f"{a.preset} {a.height}x{a.width}, {res['threads']} threads, torch {torch.__version__}, "
              f"{n_params / 1e6:.2f} M params")
        if times_ms:
            print(f"per step over {a.steps} steps (after {a.warmup} warm-up): median {res['median_ms']:.1f} ms, "
                  f"min {res['min_ms']:.1f} ms, p95 {res['p95_ms']:.1f} ms")
        print(f"peak RSS {res['peak_rss_mb']:.1f} MB; outputs finite: {finite}")


if __name__ == "__main__":
    main()
