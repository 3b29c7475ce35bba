#!/usr/bin/env bash
# Makes the demo weights in weights/ again: simulated training data, a training run, fp16
# conversion, and the held-out evaluation against the best constant (weights/README.md).
# Usage: scripts/demo-weights.sh [WORKDIR]   (needs `ereformer` on PATH; about 90 min on 2 cores:
# the trainer keeps one core busy)
set -euo pipefail
work="${1:-demo-work}"
root="$(cd "$(dirname "$0")/.." && pwd)"
mkdir -p "$work" && cd "$work"

# 8 training sequences (seeds 0-7) and one held-out sequence (seed 1000), 20 s each, 128x96.
ereformer simulate -o train --sequences 8 --seed 0 --resolution 128x96 --duration 20 -q
ereformer simulate -o heldout.mcap --seed 1000 --resolution 128x96 --duration 20 -q

# Stage 1: embed 24, depths 2,2,2,2, heads 1,2,4,8 (4.0 M parameters), from the reference's
# initialisation; 800 steps of 2 sequences x 8 bins on 64x96 crops, one-cycle to 1e-3.
ereformer train train/seq_000*.mcap --val heldout.mcap -o run \
  --preset tiny --embed-dim 24 --num-heads 1,2,4,8 --init-seed 0 \
  --crop-size 64x96 --sequence-length 8 --batch-size 2 --steps 800 --lr 1e-3 \
  --val-every 100 --checkpoint-every 100 --seed 0 -q

# Stage 2: the same run continued on whole 96x128 frames (rescaled by 1-1.2 and cropped back),
# so that the position embeddings are learnt at the size inference uses.
ereformer train train/seq_000*.mcap --val heldout.mcap -o run-full \
  --weights run/step-000800.safetensors \
  --crop-size 96x128 --scales 1,1.1,1.2 --sequence-length 8 --batch-size 2 --steps 200 --lr 3e-4 \
  --val-every 100 --checkpoint-every 100 --seed 1 -q

# Stage 3: 120 more steps at a third of that learning rate.
ereformer train train/seq_000*.mcap --val heldout.mcap -o run-full2 \
  --weights run-full/step-000200.safetensors \
  --crop-size 96x128 --scales 1,1.1,1.2 --sequence-length 8 --batch-size 2 --steps 120 --lr 1e-4 \
  --val-every 120 --checkpoint-every 120 --seed 2 -q

ereformer convert run-full2/step-000120.safetensors "$root/weights/ereformer-demo-sim.safetensors" --dtype f16 --force

# Held-out evaluation, whole 128x96 frames, state carried through the 20 s.
ereformer infer heldout.mcap --weights "$root/weights/ereformer-demo-sim.safetensors" -o heldout-depth.mcap --force -q
ereformer eval --pred heldout-depth.mcap --target heldout.mcap --baseline-from train/seq_000*.mcap
