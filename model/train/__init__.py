"""Training: embedder pretraining, REINFORCE, the Global classifier, the U-Net."""
