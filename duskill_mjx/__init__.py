"""duskill_mjx: skill models, diffusion, losses, SAC and the data pipeline."""
