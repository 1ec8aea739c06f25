#!/usr/bin/env bash
# One machine with one CUDA GPU, under 10 minutes: install the CUDA extra, then print one table.
#   bash benchmarks/gpu.sh            (from the repository root; the embedded dataset, no network needed)
# Rows: every method at its paper settings for a short timed budget with the 1M-update time extrapolated, each with
# N = 1, 8 and 20 policies in one program; then a 1000-episode evaluation of one policy.
set -euo pipefail
pip install -q -e ".[cuda]"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
python benchmarks/table.py --policies 1 8 20 --scale 10 --eval_episodes 20 --budget_s 450
python benchmarks/throughput.py --method td3_bc --chunk_updates 1000 --chunks 1 --eval_episodes 1000
