"""Backends: torch_ref (pure torch, the oracle), cuda (C++/CUDA extension), triton (Triton
kernels), warp (Warp). Each is a module with the contract of docs/backends.md; the registry
(crossdepth_ops.ops.registry) says which can run a call."""
