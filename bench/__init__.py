"""make bench: latency of the generated kernels against OpenBLAS, ONNX Runtime, PyTorch and the floors
(bench/README.md). bench.py is the command line; the other modules are its parts, one job each."""
