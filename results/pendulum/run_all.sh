#!/usr/bin/env bash
# The commands behind results/pendulum.md. Each (task, seed, method) cell is written to
# results/pendulum/<task>/cells/ when done; rerunning resumes where it stopped.
set -euo pipefail
cd "$(dirname "$0")/../.."
SEEDS="40 41 42 43 44 45 46 47 48 49"
python recipes/bc_ccil.py --task pendulum --preset paper --dyn_epochs 50 --seeds $SEEDS \
    --run_dir results/pendulum/pendulum --resume true --progress false
python recipes/bc_ccil.py --task pendulum-wall --preset paper --dyn_epochs 20 --seeds $SEEDS \
    --run_dir results/pendulum/pendulum-wall --resume true --progress false
