#!/usr/bin/env bash
# The SynthCat ablation of docs/ablation.md (paper Table 2 rows 0-4; DINOv2 key vs value tokens),
# equal seed and budget per run: recipes/synthcat.yaml's pose stage, seeds 0 and 1.
#
#   bash tools/ablation_synthcat.sh            # runs every sweep (resumable), then the tables
#   JOBS=2 bash tools/ablation_synthcat.sh     # two points at once, one torch thread each
#
# The shape stages are trained once per image encoder and shared by every point through the
# content-addressed artifact store; rerunning skips finished points.
set -euo pipefail
GCE=${GCE:-.venv/bin/gce}
JOBS=${JOBS:-1}
SEEDS=${SEEDS:-0,1}
RECIPE=recipes/synthcat.yaml
# the ablation budget: 160 pose steps per run (the demo recipe itself trains 1,600)
BUDGET=(pose.epochs=20 pose.val_every_n_epochs=5)
# points running side by side get one torch thread each (the CPU preset fixes 2 for one run)
if [ "$JOBS" -gt 1 ]; then BUDGET+=(trainer.threads=1); fi
OUT=${OUT:-runs/ablation}
VIT=("~pose.image_encoder" "pose.image_encoder={name: vit_demo, image_size: 112}" "pose.prior.semantic_dim=96")

# Table 2, rows 1-4 (synthcat_parts encoder, gce_key fusion)
"$GCE" sweep "$RECIPE" "${BUDGET[@]}" pose.prior.name=instance_geometry,mean_shape_semantic,mean_shape_geo_semantic,instance_semantic \
  --seeds "$SEEDS" --jobs "$JOBS" --name ablation-priors
# Table 2, row 0: the AG-Pose baseline (no prior, no fusion)
"$GCE" sweep "$RECIPE" "${BUDGET[@]}" pose.prior.name=none "~pose.fusion" "pose.fusion={name: none, feature_dim: 128}" \
  --seeds "$SEEDS" --jobs "$JOBS" --name ablation-row0
# key vs value tokens of the prototype, synthcat_parts encoder (gce_key is row 4 above: reused)
"$GCE" sweep "$RECIPE" "${BUDGET[@]}" pose.fusion.name=gce_key,gce_value --seeds "$SEEDS" --jobs "$JOBS" --name ablation-tokens-parts
# key vs value tokens of the prototype, vit_demo encoder (random frozen ViT, prototypes rebuilt)
"$GCE" sweep "$RECIPE" "${BUDGET[@]}" "${VIT[@]}" pose.fusion.name=gce_key,gce_value --seeds "$SEEDS" --jobs "$JOBS" \
  --name ablation-tokens-vit

mkdir -p "$OUT"
"$GCE" compare runs/sweeps/ablation-row0 runs/sweeps/ablation-priors --out "$OUT/priors"
"$GCE" compare runs/sweeps/ablation-tokens-parts --out "$OUT/tokens-parts"
"$GCE" compare runs/sweeps/ablation-tokens-vit --out "$OUT/tokens-vit"
