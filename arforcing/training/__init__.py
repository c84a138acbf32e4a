"""Training: one loop (`trainer.Trainer`), the schedules as plug-ins (`objectives`: parallel, ar_forcing).

config.py (arforcing.config) types the run; build.py / data.py turn a config into model, diffusion,
dataset and tokenizer; distributed.py wraps for torchrun (DDP / FSDP2); checkpoint.py, batches.py,
ema.py and logging.py hold the state that makes a resumed run continue bit for bit. See docs/training.md.
"""
