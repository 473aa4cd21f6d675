"""The table of `bash bench/gpu.sh cpu`: per batch and backend, the median round's tokens/s and
phases, its ratio to PyTorch's median round, and the range of the per-round ratios (each round
runs every backend back to back, so a round's ratio shares that round's machine speed).

    python3 bench/python/cpu_table.py RESULTS.jsonl THREADS
"""
import json
import statistics
import sys


def median_of(rows, key):
    return statistics.median(r[key] for r in rows)


def main(path, threads):
    rows = [json.loads(line) for line in open(path)]
    print(f"| batch | backend | rounds | tokens/s (median) | step s | forward s | backward s "
          f"| ratio to PyTorch ({threads} threads) | per-round ratios |")
    print("|---|---|---|---|---|---|---|---|---|")
    for batch in sorted({r["batch"] for r in rows}):
        at_batch = [r for r in rows if r["batch"] == batch]
        torch_rows = {r["round"]: r for r in at_batch if r["backend"] == "pytorch"}
        torch_median = median_of(torch_rows.values(), "tokens_per_s")
        for backend in dict.fromkeys(r["backend"] for r in at_batch):
            mine = [r for r in at_batch if r["backend"] == backend]
            ratios = sorted(r["tokens_per_s"] / torch_rows[r["round"]]["tokens_per_s"] for r in mine if r["round"] in torch_rows)
            print(f"| {batch} | {backend} | {len(mine)} | {median_of(mine, 'tokens_per_s'):.0f} | {median_of(mine, 'step_s'):.3f} "
                  f"| {median_of(mine, 'forward_s'):.3f} | {median_of(mine, 'backward_s'):.3f} "
                  f"| {median_of(mine, 'tokens_per_s') / torch_median:.2f} | {ratios[0]:.2f}–{ratios[-1]:.2f} |")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
