#!/usr/bin/env bash
# The study's pre-processing step: generate the tetrapod block and voxelise it at l0 = 10 mm and
# 5 mm, writing ParaView files and JSON summaries into out/.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
mkdir -p out
emps=target/release/emps
$emps shape tetrapod --output out/tetrapod.stl
for l0 in 10 5; do
  [ "$l0" = 10 ] && spacing=0.01
  [ "$l0" = 5 ] && spacing=0.005
  $emps voxelize out/tetrapod.stl --spacing "$spacing" --output "out/tetrapod_${l0}mm.vtu"
  $emps voxelize out/tetrapod.stl --spacing "$spacing" --json > "out/tetrapod_${l0}mm.json"
done
echo "wrote out/tetrapod.stl, out/tetrapod_10mm.vtu, out/tetrapod_5mm.vtu and their .json summaries"
