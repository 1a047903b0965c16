#!/usr/bin/env bash
# The SynthCat ablation of docs/ablation.md (paper Table 2, rows 0-4): the demo recipe's data,
# network, budget and hyper-parameters (fixed on the validation split with row 4 only), the test
# split enlarged so that a row difference can be resolved, three seeds per row, and a paired,
# scene-clustered bootstrap interval of every row against row 0.
#
#   bash tools/ablation_synthcat.sh            # two points at once, one torch thread each
#   JOBS=1 bash tools/ablation_synthcat.sh     # one point at a time, the recipe's two threads
#
# Resumable: the sweeps skip finished points, and the shape stages are trained once (the seeds
# are the pose stage's) and shared by every point through the content-addressed artifact store.
# Key vs value tokens are not run: with the part oracle both are orthogonal maps of one embedding,
# so the comparison would test nothing (docs/ablation.md#protocol-of-the-table-2-ablation).
set -euo pipefail
GCE=${GCE:-.venv/bin/gce}
JOBS=${JOBS:-2}
SEEDS=${SEEDS:-0,1,2}
TEST_SCENES=${TEST_SCENES:-40}
RECIPE=recipes/synthcat.yaml
DATA=(data.root=data/synthcat-ablation "data.generate.test_scenes=$TEST_SCENES")
# points running side by side get one torch thread each (the CPU preset fixes 2 for one run)
THREADS=()
if [ "$JOBS" -gt 1 ]; then THREADS=(trainer.threads=1); fi
OUT=${OUT:-runs/ablation-table2}
start=$(date +%s)

# row 0: the AG-Pose network (no prior, no fusion), same head, loss and schedule as rows 1-4
"$GCE" sweep "$RECIPE" "${DATA[@]}" "${THREADS[@]}" pose.prior.name=none "~pose.fusion" \
  "pose.fusion={name: none, feature_dim: 128}" --seeds "$SEEDS" --jobs "$JOBS" --name table2-row0
# rows 1-4 (synthcat_parts encoder, gce_key fusion); row 4 is recipes/synthcat.yaml itself
"$GCE" sweep "$RECIPE" "${DATA[@]}" "${THREADS[@]}" \
  pose.prior.name=instance_geometry,mean_shape_semantic,mean_shape_geo_semantic,instance_semantic \
  --seeds "$SEEDS" --jobs "$JOBS" --name table2-rows1-4

mkdir -p "$OUT"
# row 0 is the first row, so the baseline of --ci
"$GCE" compare runs/sweeps/table2-row0 runs/sweeps/table2-rows1-4 --ci --resamples 1000 \
  --out "$OUT" --force
echo "ablation: $(( $(date +%s) - start )) s of wall time in this invocation" | tee -a "$OUT/wall.log"
