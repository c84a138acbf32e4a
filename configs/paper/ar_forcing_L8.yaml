# Ablation (len_traj_pred): AR Forcing with 8 autoregressive steps per sample.
base: ar_forcing.yaml
objective:
  len_traj_pred: 8
