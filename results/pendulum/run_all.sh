#!/usr/bin/env bash
# The commands behind results/pendulum.md. Each (task, seed, method) cell is written to
# results/pendulum/<task>/cells/ when done; rerunning resumes where it stopped.
# They ran the recipe as of commit 28f099a (its flags); the current recipe (results/table/)
# re-measures both tasks with stronger baselines and more controls.
set -euo pipefail
cd "$(dirname "$0")/../.."
SEEDS="40 41 42 43 44 45 46 47 48 49"
mkdir -p runs && git show 28f099a:recipes/bc_ccil.py > runs/bc_ccil_28f099a.py
python runs/bc_ccil_28f099a.py --task pendulum --preset paper --dyn_epochs 50 --seeds $SEEDS \
    --run_dir results/pendulum/pendulum --resume true --progress false
python runs/bc_ccil_28f099a.py --task pendulum-wall --preset paper --dyn_epochs 20 --seeds $SEEDS \
    --run_dir results/pendulum/pendulum-wall --resume true --progress false
