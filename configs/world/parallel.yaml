# Parallel (NWM) supervision on the embedded world, CPU scale.
base: base.yaml
objective:
  name: parallel
