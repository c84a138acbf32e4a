#!/usr/bin/env bash
# The search for an arm that beats both baselines (copy-last, the mean frame) on the metrics that do not
# reward blur (docs/RESULTS.md, "Pushing the best variant"). Three demo runs at quick's budget, one seed:
#   variants  quick's world and base with the AR Forcing levers: evaluation sampler, context noise, L=16
#   vae       quick on a learned 4x8x8 latent (AutoencoderKL trained on the world, 500 steps) with CDiT-M/2
#             (16 tokens per frame, as CDiT-M/8 on 32 px pixels)
#   q8        a twice-as-deep model (CDiT-Q/8, ~1.8x the CPU per step) at quick's CPU budget: 1,400
#             pretraining and 370 fork steps instead of 2,400 and 700 (benchmarks/demo_step_times.py)
# then experiments/variants_table.py over the three summaries. Each run resumes where it stopped.
# Usage: bash experiments/variants.sh (OUT=runs/variants_search ARF=arforcing PYTHON=python to change them).
set -euo pipefail
A=${ARF:-arforcing}
O=${OUT:-runs/variants_search}
$A demo --out "$O/variants" --profile variants --no-progress
$A demo --out "$O/vae" --profile quick --no-progress --set tokenizer.name=learned-vae \
  --set "tokenizer.vae_channels=[16,32,64]" --set tokenizer.vae_steps=500 --set tokenizer.vae_lr=2e-3 \
  --set tokenizer.vae_edge_weight=0.5 --set model.name=CDiT-M/2
$A demo --out "$O/q8" --profile quick --no-progress --set model.name=CDiT-Q/8 --set train.pretrain_steps=1400 \
  --set train.fork_steps=370
${PYTHON:-python} "$(dirname "$0")/variants_table.py" "$O/variants_table.md" variants="$O/variants" vae="$O/vae" \
  q8="$O/q8"
