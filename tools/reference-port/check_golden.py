#!/usr/bin/env python3
"""Compare the PyTorch port (ereformer_ref.py) with the reference's golden tensors.

Loads shared/golden/tiny.pth.tar, runs every golden file (48x80: 3 steps, 64x96: 2 steps) with the
state carried from step to step (reset before step 0), and compares every tensor the golden file
holds. Tolerance (shared/golden/README.md): max|port - golden| <= 5e-5 * max(1, max|golden|), and
<= 1e-5 for `depth`. Exits 1 if any tensor is outside, or missing.

  python check_golden.py [--golden-dir ../shared/golden] [--threads 1] [--dtype float32|float64]

--golden-dir defaults to shared/golden beside the repository (../shared from its root).
"""

import argparse
import json
import os
import sys

import torch
from safetensors import safe_open
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ereformer_ref as ref  # noqa: E402

GOLDEN_FILES = ["tiny.golden.safetensors", "tiny.golden64x96.safetensors"]


def tolerance(name, golden):
    if name.endswith("depth"):
        return 1e-5
    return 5e-5 * max(1.0, golden.abs().max().item())


def run_file(path, ckpt, dtype, verbose):
    with safe_open(path, "pt") as f:
        meta = f.metadata()
    gold = load_file(path)
    hw = json.loads(meta["input_hw"])
    steps = int(meta["steps"])
    cfg = json.loads(meta["config"])["model"]
    if cfg != ckpt["config"]["model"] and verbose:
        print(f"  (golden config img_size {cfg['img_size']} vs checkpoint {ckpt['config']['model']['img_size']})")
    model = ref.build_from_config(cfg)
    ref.load_reference_state_dict(model, ckpt["state_dict"])
    model = model.to(dtype).eval()

    # the stored relative_position_index buffers must equal the formula of architecture §4.2
    idx = ref._relative_position_index(cfg["window_size"])
    bad_idx = [k for k, v in ckpt["state_dict"].items()
               if k.endswith("relative_position_index") and not torch.equal(v, idx)]

    got = {}
    states = None
    with torch.no_grad():
        for t in range(steps):
            x = gold[f"step{t}.input"].to(dtype)
            taps = {}
            depth, states = model(x, states, taps)
            got[f"step{t}.input"] = x
            for k, v in taps.items():
                if k.startswith("pos_embed_"):
                    got.setdefault(k, v)          # step independent
                else:
                    got[f"step{t}.{k}"] = v

    rows = []
    # forward order (the order the port produced them), then any golden tensor the port lacks
    names = [n for n in got if n in gold] + [n for n in gold if n not in got]
    for name in names:
        g = gold[name].double()
        if name not in got:
            rows.append((name, None, None, None, tolerance(name, g), False))
            continue
        p = got[name].double()
        if p.shape != g.shape:
            rows.append((name, float("inf"), float("inf"), float("inf"), tolerance(name, g), False))
            continue
        err = (p - g).abs()
        max_abs = err.max().item()
        norm_rel = max_abs / max(1.0, g.abs().max().item())
        nz = g.abs() > 0
        elem_rel = (err[nz] / g.abs()[nz]).max().item() if nz.any() else 0.0
        tol = tolerance(name, g)
        rows.append((name, max_abs, norm_rel, elem_rel, tol, max_abs <= tol))
    return rows, bad_idx


# shared/ lies beside the repository root (tools/reference-port/ → ../../../shared).
DEFAULT_GOLDEN = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), os.pardir, os.pardir, os.pardir, "shared", "golden"
)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--golden-dir", default=DEFAULT_GOLDEN)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--quiet", action="store_true", help="print only failures and the summary")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dtype = getattr(torch, a.dtype)

    ckpt_path = os.path.join(a.golden_dir, "tiny.pth.tar")
    try:
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    except Exception:
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    print(f"torch {torch.__version__}, port in {a.dtype}, checkpoint {ckpt_path} "
          f"({len(ckpt['state_dict'])} state-dict entries, strict load)")

    all_ok = True
    n_total = 0
    for fname in GOLDEN_FILES:
        path = os.path.join(a.golden_dir, fname)
        if not os.path.exists(path):
            print(f"\n{fname}: missing, skipped")
            continue
        rows, bad_idx = run_file(path, ckpt, dtype, not a.quiet)
        worst = max((r[2] for r in rows if r[2] is not None), default=0.0)
        n_fail = sum(1 for r in rows if not r[5])
        print(f"\n== {fname}: {len(rows)} tensors, {n_fail} outside tolerance, "
              f"worst max_abs/max(1,max|g|) = {worst:.2e}")
        if bad_idx:
            print(f"  relative_position_index differs from the spec formula in: {bad_idx}")
            all_ok = False
        print(f"  {'tensor':34s} {'max_abs_err':>12s} {'/max(1,|g|)':>12s} {'max_rel_elem':>12s} "
              f"{'tolerance':>10s}  ok")
        for name, max_abs, norm_rel, elem_rel, tol, ok in rows:
            if a.quiet and ok:
                continue
            if max_abs is None:
                print(f"  {name:34s} {'MISSING':>12s} {'':>12s} {'':>12s} {tol:10.2e}  FAIL")
            else:
                print(f"  {name:34s} {max_abs:12.3e} {norm_rel:12.3e} {elem_rel:12.3e} {tol:10.2e}  "
                      f"{'ok' if ok else 'FAIL'}")
        all_ok &= n_fail == 0
        n_total += len(rows)
    print(f"\n{'PASS' if all_ok else 'FAIL'}: {n_total} tensors compared")
    sys.exit(0 if all_ok else 1)


if __name__ == "__main__":
    main()
