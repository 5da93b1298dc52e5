"""ONNX-side stages: torch -> ONNX with a parity check, int8 quantization, the release bundle, shipping."""
