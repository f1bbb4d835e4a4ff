"""Neural operators (torch): the DeepONet, its checkpoints, and the trainer."""
