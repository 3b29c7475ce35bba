#!/usr/bin/env bash
# Makes the demo weights in weights/ again: simulated training data of three sizes, a training
# run in two stages, fp16 conversion, and the held-out evaluation against the best constant
# (weights/README.md).
# Usage: scripts/demo-weights.sh [WORKDIR] [--eval-only]   (needs `ereformer` on PATH; about
# 2 h 15 min on 2 cores, of which the training is under 2 h; --eval-only makes the held-out data
# and evaluates the shipped weights, about 15 minutes)
set -euo pipefail
work="${1:-demo-work}"
root="$(cd "$(dirname "$0")/.." && pwd)"
weights="$root/weights/ereformer-demo-sim.safetensors"
mkdir -p "$work" && cd "$work"

if [ "${2:-}" != "--eval-only" ]; then
# Training data, 20 s a sequence, streets (even seeds) and furnished rooms (odd seeds):
# 8 at 128x96 (seeds 0-7), 4 at 173x130 (seeds 100-103), 4 at DAVIS346's 346x260 (seeds 200-203).
ereformer simulate -o train-small --sequences 8 --seed 0 --scene mixed --resolution 128x96 --duration 20 -q
ereformer simulate -o train-mid --sequences 4 --seed 100 --scene mixed --resolution 173x130 --duration 20 -q
ereformer simulate -o train-large --sequences 4 --seed 200 --scene mixed --duration 20 -q

# Stage 1, from the reference's initialisation: embed 24, depths 2,2,2,2, heads 1,2,4,8
# (4.0 M parameters); 800 steps of 2 sequences x 8 bins on whole frames of 128x96 and 173x130
# (each sequence at its own size, rescaled by 1-1.2 and cropped back, flipped), one-cycle to
# 1e-3. The small sizes are cheap steps that teach what does not depend on the size.
ereformer train train-small/*.mcap train-mid/*.mcap -o stage1 \
  --preset tiny --embed-dim 24 --num-heads 1,2,4,8 --init-seed 0 \
  --crop-size whole --sequence-length 8 --batch-size 2 --steps 800 --lr 1e-3 \
  --checkpoint-every 50 --seed 0 -q

# Stage 2, from stage 1's last weights: 1,000 steps of 2 sequences x 4 bins on whole frames of
# 346x260 (the four large sequences) and 128x96 (a street and a room of the small ones, so the
# small size is kept), one-cycle to 3e-4, the prediction head (its 3x3 convolution at 1/4 scale
# and the two at full resolution) frozen: learnt in stage 1, and a 346x260 step a quarter cheaper.
ereformer train train-large/*.mcap train-small/seq_0000.mcap train-small/seq_0001.mcap -o stage2 \
  --weights stage1/step-000800.safetensors --freeze head.,conv2d0. \
  --crop-size whole --sequence-length 4 --batch-size 2 --steps 1000 --lr 3e-4 \
  --checkpoint-every 50 --seed 1 -q

ereformer convert stage2/step-001000.safetensors "$weights" --dtype f16 --force
fi

# Held-out sequences, 10 s each, seeds used for nothing else: three streets and three rooms at
# 346x260 and three streets at 128x96, each evaluated whole at its own size with the state carried
# through, against the best constant prediction on the same frames (the sequence's own mean log
# depth, --baseline-from the sequence itself).
held=()
for seed in 424242 6002 6004; do
  ereformer simulate -o "street346-$seed.mcap" --scene street --seed "$seed" --duration 10 -q
  held+=("street346-$seed")
done
for seed in 6001 6003 6005; do
  ereformer simulate -o "room346-$seed.mcap" --scene room --seed "$seed" --duration 10 -q
  held+=("room346-$seed")
done
for seed in 6006 6008 6010; do
  ereformer simulate -o "street128-$seed.mcap" --scene street --seed "$seed" --resolution 128x96 --duration 10 -q
  held+=("street128-$seed")
done
for name in "${held[@]}"; do
  ereformer infer "$name.mcap" --weights "$weights" -o "$name-depth.mcap" --force -q
  echo "== $name"
  ereformer eval --pred "$name-depth.mcap" --target "$name.mcap" --baseline-from "$name.mcap"
done
