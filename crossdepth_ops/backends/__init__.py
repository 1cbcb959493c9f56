"""Backends: torch_ref (pure torch, the oracle), cuda (C++/CUDA extension), warp (Warp)."""
