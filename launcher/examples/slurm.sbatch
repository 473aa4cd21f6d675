#!/bin/bash
# Two nodes × 8 GPUs: one SAMPO worker per GPU. sampo-launch reads SLURM_NTASKS and runs srun.
#SBATCH --job-name=sampo-b
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=48:00:00
set -euo pipefail
./target/release/sampo-launch --config configs/runs/tiny_transformer.toml --max-restarts 3 --timeout 900
