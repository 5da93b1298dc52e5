# Sourced by the release-chain scripts (release_candidate.sh, fast_candidate.sh): the steps they share.
# bundle_at_chosen_crop REPORT ARTIFACT BUNDLE TAG PER_CLASS AGAINST — bundle ARTIFACT (NAME@MODE) from the profile
# REPORT into BUNDLE, run the robot-crop benchmark on the validation faces against AGAINST (docs/bench/robot_TAG.*),
# then rewrite the bundle at the crop policy those faces chose. Needs $PY.
bundle_at_chosen_crop() {
  local report=$1 artifact=$2 bundle=$3 tag=$4 per_class=$5 against=$6 margin shift
  $PY -m export.release --report "$report" --artifact "$artifact" --out "$bundle"
  $PY benchmarks/bench_robot.py --model "$bundle" --skip-latency --crop-policy --crop-detector yunet \
    --per-class "$per_class" --select-split val --against "$against" --out "docs/bench/robot_$tag.md" \
    --json-out "docs/bench/robot_$tag.json"
  read -r margin shift < <($PY -c "import json,sys; c=json.load(open(sys.argv[1]))['crop_policy']['against']['select']['chosen']; print(c['margin'], c['shift_y'])" "docs/bench/robot_$tag.json")
  $PY -m export.release --report "$report" --artifact "$artifact" --out "$bundle" \
    --crop-margin "$margin" --crop-shift "$shift"
}
