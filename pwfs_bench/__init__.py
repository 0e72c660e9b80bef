"""make bench: latency of the generated kernels against OpenBLAS, ONNX Runtime, PyTorch and the floors
(pwfs_bench/README.md). bench.py is the command line, the other modules its parts, one job each."""
