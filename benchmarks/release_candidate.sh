#!/usr/bin/env bash
# A finished recipe run through the release, in one command: profile (tiago_pp, flip; tiago_pp_crowd, flip,none),
# a bundle, the robot-crop benchmark on the validation faces against the current release, the bundle rewritten at
# the crop policy its validation faces chose, the release rule (benchmarks/release_rule.py: ahead on those crops,
# within one SE on validation, through both gates; --promote moves `current` only when it holds), then what is
# reported and never chosen on: the paired PublicTest tests and the evaluation of the bundle. Run it alone on the
# machine (latency is measured); on an AVX2-only host the latency is the robot's ISA.
#   FER2013_DIR=../shared/data/fer2013 RUN=artifacts/fer2013_ens_context_long \
#     NAME=fer_vgg_w48.fer2013.pruned30.ens3kd.context60 BUNDLE=fer2013_w48p30_ens3_context60 \
#     REF=models/reference/fer_vgg_w48.fer2013.pruned30.ens3kd.context AGAINST=docs/bench/robot_context.json \
#     bash benchmarks/release_candidate.sh
# TAG (default: BUNDLE without its fer2013_ prefix) names the docs/bench outputs; OUT (default reports/$TAG) the
# profiles. PROMOTE=0 applies the rule without moving `current`. The previous bundles are kept. PER_CLASS (default
# 100) is bench_robot.py's --per-class: faces per emotion in the robot-crop benchmark, on the validation slice and on
# the test faces; 1000 takes all of them (2,834 / 3,589). AGAINST must come from a run with the same PER_CLASS.
# TTA (default flip) is the candidate's operating point: the first profile, the bundle, its gate and its paired tests
# are taken in that mode (TTA=none: a bundle without TTA, whose crowd gate is its none record; with flip the crowd
# profile's gate may pass on either mode, as before; the crowd profile measures flip and none either way).
# REFS adds paired references (space-separated PATH[@TTA]) to the fixed ones: current, the ensemble, fer2013_w48p30.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
: "${FER2013_DIR:?set FER2013_DIR to the FER2013 folder}" "${RUN:?}" "${NAME:?}" "${BUNDLE:?}" "${REF:?}" \
  "${AGAINST:?the bench_robot.py --json-out of the current release}"
TAG=${TAG:-${BUNDLE#fer2013_}}
TTA=${TTA:-flip}
case "$TTA" in flip|none) ;; *) echo "release_candidate: TTA=$TTA: give flip or none" >&2; exit 2;; esac
OUT=${OUT:-reports/$TAG}
B=models/release/$BUNDLE
INT8=$RUN/int8/$NAME.int8.onnx
# the final checkpoint's record: a prune chain's (pruned/) when the run has one, else the distilled student's
STUDENT=$RUN/pruned/$NAME.safetensors.artifact.json
[ -e "$STUDENT" ] || STUDENT=$RUN/student/$NAME.safetensors.artifact.json
for f in "$INT8" "$RUN/onnx/$NAME.onnx" "$STUDENT" "$REF.safetensors.artifact.json" "$AGAINST"; do
  [ -e "$f" ] || { echo "release_candidate: $f does not exist (is the run finished? nox -s distill -- --recipe ...)" >&2; exit 2; }
done
PREV=$(readlink models/release/current)
mkdir -p "$OUT"
source benchmarks/host.sh
source benchmarks/chain.sh
host_txt "$OUT/host.txt"

# the teacher its lineage names (a committed reference) is found under --search and measured beside it
$PY -m profiles.run "$INT8" "$RUN/onnx/$NAME.onnx" \
  --search models/reference --data "$FER2013_DIR" --tta "$TTA" --out "$OUT/profile_$TTA"
# with the lineage's teacher again: the gate's paired drop vs teacher needs it
$PY -m profiles.run "$INT8" --search models/reference --data "$FER2013_DIR" --profile profiles/tiago_pp_crowd.toml \
  --tta flip,none --out "$OUT/crowd"
bundle_at_chosen_crop "$OUT/profile_$TTA/profile.json" "$NAME.int8@$TTA" "$B" "$TAG" "${PER_CLASS:-100}" "$AGAINST"
set +e
$PY benchmarks/release_rule.py --bundle "$B" --robot "docs/bench/robot_$TAG.json" --val-record "$STUDENT" \
  --val-against "$REF.safetensors.artifact.json" --gate "$OUT/profile_$TTA/profile.json" \
  --gate "$OUT/crowd/profile.json$([ "$TTA" = none ] && echo @none)" --md-out "docs/bench/release_rule_$TAG.md" \
  --json-out "docs/bench/release_rule_$TAG.json" $([ "${PROMOTE:-1}" = 1 ] && echo --promote)
RULE=$?
set -e
[ $RULE -le 1 ] || exit $RULE
$PY benchmarks/bench_paired.py --data "$FER2013_DIR" --candidate "$B@$TTA" --ref "models/release/$PREV@flip" \
  --ref models/reference/teachers3.fer2013.ensemble.json@flip --ref models/release/fer2013_w48p30@flip \
  $(for r in ${REFS:-}; do printf -- '--ref %s ' "$r"; done) \
  --json-out "docs/bench/paired_$TAG.json" --md-out "docs/bench/paired_$TAG.md"
$PY -m profiles.evaluate "$B" --data "$FER2013_DIR" --tta auto,none | tee "$OUT/evaluate.txt"
echo "release_candidate: rule $([ $RULE = 0 ] && echo holds || echo 'does not hold'); current -> $(readlink models/release/current)"
exit $RULE
