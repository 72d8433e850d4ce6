"""Policy-learning algorithms (MAPPO on TorchRL)."""
