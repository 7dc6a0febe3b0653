#!/usr/bin/env bash
# Opt-in: issue 8's resting-block check as an ensemble. A single run of a block resting on the
# floor settles into its own packing of the water around the block's contacts, and its fluid
# force differs from the next run's by several per cent (docs/validation.md), so a 2-3 %
# target needs the mean of several runs. This writes N copies of cases/tetrapod_resting.toml
# (the built-in tetrapod, density 2300, on the floor of a 0.3 x 0.2 m tank under 0.15 m of
# water), each at SPACING and with the block's density changed by k x 1e-5 kg/m^3 (a change
# of roundings only; a body whose contacts stay below the friction limit is not perturbed by
# its friction), runs them one after the other
# and prints each run's mean fluid force over rho0 g V_cad from FROM s to the end, then the
# ensemble's mean, standard deviation and standard error.
#
#   bench/resting_ensemble.sh [SPACING [RUNS [END [FROM [THREADS [DELTA [PACKING]]]]]]]
#
# Defaults: 0.01 m, 6 runs, 4 s, from 1 s, 2 threads (about 2 min a run at 10 mm on 2 cores;
# 0.005 m takes about ten times as long). DELTA and PACKING are the case's density_diffusion
# and packing_correction (default 0.1 and 0.08, the case file's defaults; 0 0 is the study's
# method). Output in out/resting_ensemble_SPACING_delta_DELTA/ (with _packing_PACKING where
# PACKING is not 0).
set -euo pipefail
cd "$(dirname "$0")/.."
spacing=${1:-0.01}
runs=${2:-6}
end=${3:-4.0}
from=${4:-1.0}
threads=${5:-2}
delta=${6:-0.1}
packing=${7:-0.08}
dir=out/resting_ensemble_${spacing}_delta_$delta
if [ "$packing" != 0 ]; then dir=${dir}_packing_$packing; fi
mkdir -p "$dir"
cargo build --release -q -p emps-cli
for k in $(seq 0 $((runs - 1))); do
  density=$(python3 -c "print(2300 + $k * 1e-5)")
  case_file=$dir/run_$k.toml
  # The shipped case with this run's spacing and density.
  sed -e "s/^spacing = .*/spacing = $spacing\ndensity_diffusion = $delta\npacking_correction = $packing/" -e "s/^density = .*/density = $density/" cases/tetrapod_resting.toml > "$case_file"
  ./target/release/emps run "$case_file" -o "$dir/run_$k" --end-time "$end" --threads "$threads" --quiet --force
done
python3 - "$dir" "$runs" "$from" <<'PY'
import csv, json, statistics, sys
folder, runs, start = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
ratios = []
for k in range(runs):
    run = f"{folder}/run_{k}"
    body = json.load(open(f"{run}/summary.json"))["bodies"][0]
    buoyancy = 1000.0 * 9.81 * body["cad_volume"]
    with open(f"{run}/instruments/block.csv") as f:
        rows = csv.reader(f)
        head = next(rows)
        t, fz = head.index("time [s]"), head.index("fz [N]")
        values = [float(r[fz]) for r in rows if float(r[t]) >= start]
    ratio = sum(values) / len(values) / buoyancy
    ratios.append(ratio)
    print(f"run {k}: fluid force up / rho0 g V_cad = {ratio:.4f} ({len(values)} samples)")
if len(ratios) > 1:
    sd = statistics.stdev(ratios)
    print(f"mean {statistics.mean(ratios):.4f}, standard deviation {sd:.4f}, standard error {sd / len(ratios) ** 0.5:.4f}, {len(ratios)} runs")
PY
