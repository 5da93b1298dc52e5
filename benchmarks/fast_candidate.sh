#!/usr/bin/env bash
# A finished recipe run through the fast artifact's chain, in one command (the chain each fast try ran by hand,
# BENCHMARKS "The fast artifact, fourth try"): the crowd profile without TTA in 20 interleaved rounds, the candidate's
# int8 and fp32 graphs timed beside the earlier fast bundles (SIDE); a bundle without TTA; the robot-crop benchmark
# on the validation faces against the previous fast bundle's (AGAINST) and the bundle rewritten at the crop policy
# its validation faces chose; the bundle's evaluation; the paired PublicTest tests (REFS) and the `fer` peer; then
# issue 19's fast criterion, fixed before any try: int8 PublicTest without TTA >= 69 % and face p95 <= 1 ms in this
# profile on this host. Run it alone on the machine (latency is measured); on an AVX2-only host that is the robot's
# ISA. `current` is never moved: the fast bundle is the crowd profile's choice, not the release.
#   FER2013_DIR=../shared/data/fer2013 RUN=artifacts/fer2013_ens_context60_fast90_kd40 \
#     NAME=fer_vgg_w48.fer2013.pruned30.ens3kd.context60.pruned12.kd25.px40 \
#     BUNDLE=fer2013_w48p30p12_ens3_context60_fast90kd_px40 AGAINST=docs/bench/robot_fast90kd_all.json \
#     SIDE="models/release/fer2013_w48p30p12_ens3_context60_fast90kd models/release/fer2013_w48p30p25_ens3_context60_fastkd" \
#     REFS="models/release/fer2013_w48p30p12_ens3_context60_fast90kd@none models/release/current@flip" \
#     bash benchmarks/fast_candidate.sh
# TAG (default: BUNDLE without its fer2013_ prefix) names the docs/bench outputs; OUT (default reports/$TAG) the
# profile. PER_CLASS (default 1000: all faces) is bench_robot.py's --per-class; AGAINST must come from a run with
# the same PER_CLASS. The ensemble card (flip) is always a paired reference. Exit 0 when the criterion holds, 1 when
# it does not, >1 on an error.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
: "${FER2013_DIR:?set FER2013_DIR to the FER2013 folder}" "${RUN:?}" "${NAME:?}" "${BUNDLE:?}" \
  "${AGAINST:?the bench_robot.py --json-out of the previous fast bundle}"
TAG=${TAG:-${BUNDLE#fer2013_}}
OUT=${OUT:-reports/$TAG}
B=models/release/$BUNDLE
INT8=$RUN/int8/$NAME.int8.onnx
for f in "$INT8" "$RUN/onnx/$NAME.onnx" "$AGAINST" ${SIDE:-}; do
  [ -e "$f" ] || { echo "fast_candidate: $f does not exist (is the run finished? nox -s distill -- --recipe ...)" >&2; exit 2; }
done
mkdir -p "$OUT"
source benchmarks/host.sh
source benchmarks/chain.sh
host_txt "$OUT/host.txt"

# the teacher its lineage names (a committed reference) is found under --search: the gate's paired drop needs it
$PY -m profiles.run "$INT8" "$RUN/onnx/$NAME.onnx" ${SIDE:-} --search models/reference --data "$FER2013_DIR" \
  --profile profiles/tiago_pp_crowd.toml --tta none --rounds 20 --out "$OUT/profile"
bundle_at_chosen_crop "$OUT/profile/profile.json" "$NAME.int8@none" "$B" "$TAG" "${PER_CLASS:-1000}" "$AGAINST"
$PY -m profiles.evaluate "$B" --data "$FER2013_DIR" --tta auto,none | tee "$OUT/evaluate.txt"
$PY benchmarks/bench_paired.py --data "$FER2013_DIR" --candidate "$B@none" \
  --ref models/reference/teachers3.fer2013.ensemble.json@flip \
  $(for r in ${REFS:-}; do printf -- '--ref %s ' "$r"; done) \
  --json-out "docs/bench/paired_$TAG.json" --md-out "docs/bench/paired_$TAG.md"
$PY benchmarks/bench_peers.py --against "$B" --against-tta none --profile profiles/tiago_pp_crowd.toml \
  --json-out "docs/bench/peers_$TAG.json" --md-out "docs/bench/peers_$TAG.md"
# the criterion, read from the profile's own record of the candidate's int8 graph
$PY - "$OUT/profile/profile.json" "$NAME.int8" <<'EOF'
import json, sys
rep = json.load(open(sys.argv[1]))
rec = next(a for a in rep["artifacts"] if a["name"] == sys.argv[2] and a["tta"] == "none")
acc, p95 = rec["accuracy"]["accuracy"], rec["latency"]["face"]["p95_ms"]
ok = acc >= 0.69 and p95 <= 1.0
print(f"fast_candidate: {sys.argv[2]} int8, no TTA: PublicTest {acc:.2%} (>= 69 %: {'yes' if acc >= 0.69 else 'no'}), "
      f"face p95 {p95:.2f} ms on {rep['host'].get('cpu')} (<= 1 ms: {'yes' if p95 <= 1.0 else 'no'}): "
      f"criterion {'holds' if ok else 'does not hold'}")
sys.exit(0 if ok else 1)
EOF
