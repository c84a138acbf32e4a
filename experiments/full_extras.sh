#!/usr/bin/env bash
# Extra evaluations over the trained runs of `arforcing demo --out runs/full --profile full` (seed 0):
# AR Forcing and Self Forcing each under the other's sampler, 16 s open-loop planning (the paper's Self
# Forcing table) and pooled paired differences against AR Forcing L=8 (the demo's summary pairs every
# arm with continued parallel only). Settings match the demo's
# evaluation (seed 0, the same observations and noise). Usage: bash experiments/full_extras.sh
# (DEMO=runs/full EXTRA=runs/full_extra ARF=arforcing PYTHON=python PLAN16_PAIRS=6 CLOSED_EPISODES=10 to change
# them; ONLY=closed10 runs the 10-episode closed loop and its pairs alone, ONLY=extras all the rest).
set -euo pipefail
A=${ARF:-arforcing}
D=${DEMO:-runs/full}
X=${EXTRA:-runs/full_extra}
ENVS=${ENVS:-"world_office world_warehouse world_garden world_heldout"}
TRAIN=world_office,world_warehouse,world_garden
visual() {  # run name, out name, sampler, steps
  for env in $ENVS; do
    mf=(); [ "$env" = world_heldout ] && mf=(--mean-frame-from "$TRAIN")
    $A eval visual --checkpoint "$D/runs/$1" --data "$D/data" --dataset "$env" --out "$X/$2" --mode rollout --fps 4 \
      --horizons 1,2,4,8,16 --metrics psnr,ssim --baselines copy_last,mean_frame "${mf[@]}" --seed 0 --index generate \
      --max-samples 16 --batch-size 16 --clip-denoised --sampler "$3" --steps "$4" --world-metrics "$D/world_metrics" \
      --threads 1 --video-samples 0 --no-progress
  done
}
plan16() {  # run name, out name, sampler, steps
  for env in $ENVS; do
    $A eval plan --checkpoint "$D/runs/$1" --data "$D/data" --dataset "$env" --out "$X/plan16_$2" --cost latent \
      --candidates 32 --elites 4 --repeats 1 --iters 1 --sampler "$3" --steps "$4" --clip-denoised --seed 0 \
      --horizons 16 --limit "${PLAN16_PAIRS:-6}" --threads 1 --no-progress
  done
}
P="${PYTHON:-python} $(dirname "$0")/pooled_pairs.py"
if [ "${ONLY:-}" != closed10 ]; then
  visual ar_L8_s0 ar_L8_renoise renoise trailing4
  visual self_forcing_L8_s0 self_forcing_ddim ddim trailing2
  plan16 parallel_s0 parallel ddim trailing2
  plan16 ar_L8_s0 ar_L8 ddim trailing2
  plan16 self_forcing_L8_s0 self_forcing renoise trailing4
  echo "samplers and 16 s planning done"
  # pooled paired differences with the demo's statistics (seed 0)
  $P "$X/pairs_vs_ar_L8.json" ar_L8="$D/eval/ar_L8_s0" ar_scratch_L8="$D/eval/ar_scratch_L8_s0" ar_L4="$D/eval/ar_L4_s0" \
    ar_L16="$D/eval/ar_L16_s0" ar_L8_sampler="$D/eval/ar_L8_sampler_s0" self_forcing_L8="$D/eval/self_forcing_L8_s0" \
    ar_L8_renoise="$X/ar_L8_renoise" self_forcing_ddim="$X/self_forcing_ddim"
  $P "$X/pairs_sf_vs_ar_renoise.json" ar_L8_renoise="$X/ar_L8_renoise" self_forcing_L8="$D/eval/self_forcing_L8_s0"
  $P "$X/pairs_plan16.json" ar_L8="$X/plan16_ar_L8" parallel="$X/plan16_parallel" self_forcing="$X/plan16_self_forcing"
fi
[ "${ONLY:-}" = extras ] && exit 0
# closed loop with 10 episodes per environment, goal distance and seed (the demo's settings otherwise):
# continued parallel and AR Forcing L=8, 3 seeds
for arm in parallel ar_L8; do
  for s in 0 1 2; do
    for env in $ENVS; do
      $A eval closed-loop --checkpoint "$D/runs/${arm}_s$s" --data "$D/data" --dataset "$env" --out "$X/closed10/${arm}_s$s" \
        --cost latent --candidates 32 --elites 4 --repeats 1 --iters 1 --sampler ddim --steps trailing2 --clip-denoised \
        --seed "$s" --goals 2,4 --episodes "${CLOSED_EPISODES:-10}" --execute 4 --budget-factor 2.0 --threads 1 --no-progress
    done
  done
done
echo "closed loop (10 episodes) done"
# pooled over the 3 seeds (the demo's statistics)
C="$X/closed10"
$P "$X/pairs_closed10.json" parallel="$C/parallel_s0" parallel@1="$C/parallel_s1" parallel@2="$C/parallel_s2" \
  ar_L8="$C/ar_L8_s0" ar_L8@1="$C/ar_L8_s1" ar_L8@2="$C/ar_L8_s2"
echo "pooled pairs done: $X/pairs_*.json"
