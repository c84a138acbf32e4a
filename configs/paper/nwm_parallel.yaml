# NWM's parallel supervision (the baseline), paper setting: CDiT-XL/2 on RECON, SCAND, TartanDrive and
# SACSoN/HuRoN, SD-VAE latents of 224 px frames, batch 16 per GPU (6 GPUs = 96), AdamW 8e-5, clip 10,
# learned sigma, 1000 diffusion steps, 50k steps from the pretrained NWM checkpoint (appendix table).
#   torchrun --nproc_per_node 6 -m arforcing train --config configs/paper/nwm_parallel.yaml --out runs/paper/nwm \
#       init.path=/path/to/nwm_cdit_xl.pth.tar data.root=/path/to/nwm_data
model:
  name: CDiT-XL/2
  input_size: 28           # 224 px / 8 (SD-VAE)
  in_channels: 4
  context_size: 4          # K
  learn_sigma: true
diffusion:
  diffusion_steps: 1000
  noise_schedule: linear
  parameterization: eps
data:
  root: data/nwm
  datasets: [recon, scand, tartan_drive, sacson]
  split: train
  splits: ""               # "" = <root>/data_splits; or NWM's checkout `data_splits` folder
  image_size: 224
  tokenizer: sd-vae        # stabilityai/sd-vae-ft-ema, latents x 0.18215
  latent_cache: ""         # set to a folder of latent caches (<dir>/<dataset>) to skip on-the-fly encoding
  goals_per_obs: 4
  min_goal: -64
  max_goal: 64
  num_workers: 8
objective:
  name: parallel
optim:
  lr: 8.0e-5
  weight_decay: 0.0
  betas: [0.9, 0.999]
  grad_clip: 10.0
  warmup_steps: 0
  grad_accum: 1
ema:
  decay: 0.9999
init:
  kind: nwm                # the pretrained NWM XL checkpoint: its EMA weights start model and EMA
  path: checkpoints/nwm/cdit_xl.pth.tar
train:
  seed: 0
  batch_size: 16           # per GPU
  max_steps: 50000
  precision: auto          # bf16 autocast on CUDA
  distributed: auto        # DDP under torchrun; distributed=fsdp shards the 1B-parameter model
checkpoint:
  every: 1000
  keep_every: 10000
