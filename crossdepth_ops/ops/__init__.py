"""Op registry and the torch.library custom ops behind the public functions."""
