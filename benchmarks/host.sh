# Sourced by the benchmark scripts: host_txt FILE writes (and prints) the host a run's latency comes from, the CPU
# model, the ISA flags that decide ONNX Runtime's int8 kernels (AVX2 only is the robot's ISA; VNNI/AMX are not) and
# the UTC date, so every figure in a run's output folder names its machine.
host_txt() {
  # line 1: "Model name: ..." and, where /proc/cpuinfo has them, vendor / family / model / stepping (a virtual CPU's
  # model name can be as bare as "AMD EPYC", which names no generation)
  { echo "$(lscpu | grep -E '^Model name')$(awk -F': *' '/^vendor_id/{v=$2} /^cpu family/{f=$2}
      /^model[[:space:]]*:/{m=$2} /^stepping/{s=$2} /^$/{exit}
      END{if (f != "" && m != "") printf " (%s family %s model %s stepping %s)", v, f, m, s}' /proc/cpuinfo)"
    grep -o -w -E 'avx2|fma|avx512f|avx512_vnni|avx_vnni|amx_int8' /proc/cpuinfo | sort -u | tr '\n' ' '; echo
    date -u; } | tee "$1"
}
