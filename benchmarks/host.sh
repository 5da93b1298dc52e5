# Sourced by the benchmark scripts: host_txt FILE writes (and prints) the host a run's latency comes from, the CPU
# model, the ISA flags that decide ONNX Runtime's int8 kernels (AVX2 only is the robot's ISA; VNNI/AMX are not) and
# the UTC date, so every figure in a run's output folder names its machine.
host_txt() {
  { lscpu | grep -E 'Model name|Vendor ID|CPU family|^Model:|Stepping'
    grep -o -w -E 'avx2|fma|avx512f|avx512_vnni|avx_vnni|amx_int8' /proc/cpuinfo | sort -u | tr '\n' ' '; echo
    date -u; } | tee "$1"
}
