# Ablation (pretraining initialisation): AR Forcing from a randomly initialised CDiT-XL/2.
base: ar_forcing.yaml
init:
  kind: scratch
  path: ""
