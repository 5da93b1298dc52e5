#!/usr/bin/env bash
# The accuracy / latency / size / MACs front of every committed student and teacher, as the robot runs them
# (flip TTA), on this host: each reference checkpoint -> ONNX fp32 -> int8 (AVX2 u8s8), then one profile over all
# of them (same process, side by side). Run it alone on the machine; on an AVX2-only host it is the robot's ISA.
#   FER2013_DIR=../shared/data/fer2013 [TTA=flip,none] bash benchmarks/bench_front.sh [OUT=reports/front]
# TTA: the modes every artifact is measured under (default flip, as the robot runs the release; "flip,none" gives
# each artifact both points of the front, about twice the time); the profile goes to OUT/profile_<modes>.
# ROUNDS: interleaved latency rounds (profiles.run --rounds; default 1; 20 on a shared host whose speed drifts).
# FP32=0: the int8 graphs only (what the robot runs; the fp32 twins are exported, quantize needs them, not profiled).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${1:-reports/front}
TTA=${TTA:-flip}
ROUNDS=${ROUNDS:-1}
FP32=${FP32:-1}
A=$OUT/artifacts
: "${FER2013_DIR:?set FER2013_DIR to the FER2013 folder}"
mkdir -p "$A"
source benchmarks/host.sh
host_txt "$OUT/host.txt"
CKPTS=(
  # a student still training is measured once its checkpoint is committed under models/reference/, skipped (and
  # said so) before
  fer_vgg_w48.fer2013.pruned30.ens3kd.context60            # 60 KD epochs over 20 cached augmentations
  fer_vgg_w48.fer2013.pruned30.ens3kd.context60.pruned12.kd25  # fast artifact, fourth try: 12.5 % more, 25 KD epochs
  fer_vgg_w48.fer2013.pruned30.ens3kd.context60.pruned25.kd40  # fast artifact, third try: 25 % more, 40 KD epochs
  fer_vgg_w48.fer2013.pruned30.ens3kd.context60.pruned25       # fast artifact, second try: 25 % more, 2 x 10 recovery
  fer_vgg_w48.fer2013.ens3kd.context                       # the unpruned w48 distilled (264 M MACs)
  fer_vgg_w48.fer2013.ens3kd.context.pruned30              # ... then pruned 30 %: "prune the KD student"
  fer_resnet_w32.fer2013.pruned40.ens3kd.context           # the ResNet family: pruned 40 %, then distilled into
  fer_vgg_w48.fer2013.pruned20.ens3kd.context              # wider: the w48 pruned 20 % (150 M MACs), then distilled into
  fer_vgg_w48.fer2013.pruned30.ens3kd.context.pruned25  # the fast artifact: the context student pruned 25 % more
  fer_vgg_w48.fer2013.pruned30.ens3kd.context  # ensemble-distilled with frame context (release of 2026-12-18)
  fer_vgg_w48.fer2013.pruned30.ens3kd.framed   # ensemble-distilled, robot-framed fine-tune
  fer_vgg_w48.fer2013.pruned30.ens3kd          # ensemble-distilled (release of 2026-12-17 06:05)
  fer_vgg_w48.fer2013.pruned30                 # w48-distilled pruned (release before it)
  fer_vgg_w48.fer2013                          # teacher, 80 epochs
  fer_resnet_w32.fer2013                       # teacher, 55 epochs
  fer_vgg_w32.fer2013                          # reference teacher, 10 epochs
  fer_vgg_w32.kd48.fer2013                     # w32 KD student of the w48
  fer_vgg_w16.fer2013                          # the small student
)
ARTS=()
for c in "${CKPTS[@]}"; do
  if [ ! -f "models/reference/$c.safetensors" ]; then
    echo "bench_front: models/reference/$c.safetensors is not committed yet: not measured" >&2; continue
  fi
  if [ ! -f "$A/$c.int8.onnx" ]; then
    $PY -m export.onnx_export --src "models/reference/$c.safetensors" --out "$A" >/dev/null
    $PY -m export.quantize --src "$A/$c.onnx.artifact.json" --out "$A" >/dev/null
  fi
  [ "$FP32" = 0 ] || ARTS+=("$A/$c.onnx")
  ARTS+=("$A/$c.int8.onnx")
done
$PY -m profiles.run "${ARTS[@]}" models/reference/fer_vgg_w48.fer2013.safetensors --search models/reference \
  --data "$FER2013_DIR" --tta "$TTA" --rounds "$ROUNDS" --out "$OUT/profile_${TTA//,/_}"
