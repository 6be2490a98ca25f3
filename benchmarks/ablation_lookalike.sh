#!/usr/bin/env bash
# The ablation of docs/results.md ("Learning from a handful of samples"): every lever of
# the lookalike questioner and of self-replay, one `owdl experiment` per row, scored on
# the VALIDATION session (a training session no robot of the run trains on), never on the
# test session. Prints one table: stage-3 top-1 % (mean over the 6 students) per T.
#
#   bash benchmarks/ablation_lookalike.sh [OUT_DIR]        # ≈ 80 min on the 2-core box
#
# The last column is the student's own classes at stage 3, T = 10 (stage 0: 86.5 %).
#
# The rows of the levers that were measured, kept off and then taken out of the learner
# (own views in self-replay, and the own-class levers avoid_own_classes, own_view_anchor,
# own_class_weight; docs/results.md) run from commit cd1b81e, whose copy of this script
# still has them (rows look-ownviews and own-*):
#   git worktree add ../owdl-levers cd1b81e && cd ../owdl-levers && bash setup.sh \
#     && bash benchmarks/ablation_lookalike.sh
#
# Variants that differ only in a questioner parameter are copies of protocols/lookalike.py
# with that default changed (the experiment passes no per-scheme parameters):
#   best.py     spread = 0   (the T best per class, near-duplicates skipped)
#   nocap.py    spread_pool = 0 (spread over the best half with no cap)
#   noprior.py  no `prior` parameter: uniform affinity, built-in rank prior
set -euo pipefail
cd "$(dirname "$0")/.."
OWDL=${OWDL:-.venv/bin/owdl}
OUT=${1:-results/ablation-lookalike}
V="$OUT/variants"
mkdir -p "$V"
sed 's/"spread": 0.5/"spread": 0.0/; s/^NAME = "lookalike"/NAME = "lookalike-best"/' protocols/lookalike.py > "$V/best.py"
sed 's/"spread_pool": 40/"spread_pool": 0/; s/^NAME = "lookalike"/NAME = "lookalike-nocap"/' protocols/lookalike.py > "$V/nocap.py"
sed 's/"prior": ""/"prior_off": ""/; s/str(p\["prior"\])/str(p["prior_off"])/; s/^NAME = "lookalike"/NAME = "lookalike-noprior"/' \
    protocols/lookalike.py > "$V/noprior.py"
# The rows are issue 9's pipeline: one bought question per class repeated by balance, and
# reciprocal-rank soft targets (issue 22's copies and sharp rank targets turned off; the
# "Every teacher kind at T = 1" section of docs/results.md measures those).
ISSUE9='augment_per_class = 0
rank_power = 1.0'
PAPER='self_replay_questioner = "rr"
lr = 0.003
batch_size = 256'

row() {  # row NAME SCHEMES LEARNING-TOML-LINES
    local name=$1 schemes=$2 learning=$3
    cat > "$OUT/$name.toml" <<EOF
[experiment]
schemes = [$schemes]
t_values = [1, 2, 5, 10]
eval_session = "validation"
upper_bound = false
[experiment.learning]
$ISSUE9
$learning
EOF
    "$OWDL" experiment --config "$OUT/$name.toml" --no-plots --no-progress --out "$OUT/$name" > "$OUT/$name.log"
}

row paper '"entropy", "replay"' "$PAPER"
row look-paper "\"$V/best.py\"" "$PAPER"
row look-rr '"lookalike"' 'self_replay_questioner = "rr"'
row look-sr-oldlr "\"$V/best.py\"" "self_replay_questioner = \"$V/best.py\"
lr = 0.003
batch_size = 256"
row look-sr "\"$V/best.py\"" "self_replay_questioner = \"$V/best.py\""
row look-nocap "\"$V/nocap.py\"" "self_replay_questioner = \"$V/best.py\""
row look-spread '"lookalike"' "self_replay_questioner = \"$V/best.py\""
row look-defaults '"lookalike"' ''
row look-noprior "\"$V/noprior.py\"" "self_replay_questioner = \"$V/noprior.py\""
row look-sr200 "\"$V/best.py\"" "self_replay_questioner = \"$V/best.py\"
self_replay_per_class = 200"
row others-sr-oldlr '"entropy", "replay"' "self_replay_questioner = \"$V/best.py\"
lr = 0.003
batch_size = 256"
row others-defaults '"entropy", "replay"' ''

.venv/bin/python - "$OUT" <<'EOF'
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
print(f"{'row':<18} {'scheme':<26} {'T=1':>6} {'T=2':>6} {'T=5':>6} {'T=10':>6} {'own T=10':>9}")
for res in sorted(out.glob("*/results.json")):
    d = json.loads(res.read_text())
    for scheme in d["config"]["schemes"]:
        cells = []
        for t in (1, 2, 5, 10):
            s = [r for r in d["summary"] if r["scheme"] == scheme and r["T"] == t and r["stage"] == 3]
            cells.append(f"{100 * s[0]['top1_mean']:6.1f}" if s else "     —")
        s = [r for r in d["summary"] if r["scheme"] == scheme and r["T"] == 10 and r["stage"] == 3]
        cells.append(f"{100 * s[0]['acc_s0_mean']:9.1f}" if s and s[0].get("acc_s0_mean") is not None
                     else "        —")
        print(f"{res.parent.name:<18} {Path(scheme).stem:<26} " + " ".join(cells))
EOF
