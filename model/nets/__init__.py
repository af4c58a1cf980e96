"""Networks: the pair patch embedder, the 2-D position encoding, the AiRLoc policy, the U-Net."""
