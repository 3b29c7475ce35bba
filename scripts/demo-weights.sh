#!/usr/bin/env bash
# Makes the demo weights in weights/ again: simulated training data, a training run, fp16
# conversion, and the held-out evaluation against the best constant (weights/README.md).
# Usage: scripts/demo-weights.sh [WORKDIR] [--eval-only]   (needs `ereformer` on PATH; about 85 min
# on 2 cores; --eval-only makes the data and evaluates the shipped weights, a few minutes)
set -euo pipefail
work="${1:-demo-work}"
root="$(cd "$(dirname "$0")/.." && pwd)"
mkdir -p "$work" && cd "$work"

# 8 training sequences (seeds 0-7) and one held-out sequence (seed 1000), 20 s each, 128x96.
ereformer simulate -o train --sequences 8 --seed 0 --resolution 128x96 --duration 20 -q
ereformer simulate -o heldout.mcap --seed 1000 --resolution 128x96 --duration 20 -q

# Five more held-out streets (seeds 1001-1005), for evaluation only: never used in training,
# validation or any choice of recipe.
for seed in 1001 1002 1003 1004 1005; do
  ereformer simulate -o "heldout-$seed.mcap" --seed "$seed" --resolution 128x96 --duration 20 -q
done

if [ "${2:-}" != "--eval-only" ]; then
# One run on whole 96x128 frames (rescaled by 1-1.2 and cropped back, flipped): embed 24,
# depths 2,2,2,2, heads 1,2,4,8 (4.0 M parameters) from the reference's initialisation;
# 1,300 steps of 2 sequences x 8 bins, one-cycle to 1e-3. The batch's two sequences run on
# the two cores (--threads defaults to one per core).
ereformer train train/seq_000*.mcap --val heldout.mcap -o run \
  --preset tiny --embed-dim 24 --num-heads 1,2,4,8 --init-seed 0 \
  --crop-size 96x128 --scales 1,1.1,1.2 --sequence-length 8 --batch-size 2 --steps 1300 --lr 1e-3 \
  --val-every 260 --checkpoint-every 260 --seed 0 -q

ereformer convert run/step-001300.safetensors "$root/weights/ereformer-demo-sim.safetensors" --dtype f16 --force
fi

# Held-out evaluation, whole 128x96 frames, state carried through the 20 s of each sequence.
for name in heldout heldout-1001 heldout-1002 heldout-1003 heldout-1004 heldout-1005; do
  ereformer infer "$name.mcap" --weights "$root/weights/ereformer-demo-sim.safetensors" -o "$name-depth.mcap" --force -q
  echo "== $name"
  ereformer eval --pred "$name-depth.mcap" --target "$name.mcap" --baseline-from train/seq_000*.mcap
done
