"""Game rules (grid), the Gymnasium environment and the batched training environment."""
