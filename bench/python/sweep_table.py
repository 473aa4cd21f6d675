"""The scaling sweep's table and fitted laws as Markdown, from what `bash bench/gpu.sh sweep`
leaves in its output folder: sweep.csv and fit.json (sampo-launch sweep), each size's
<size>_report.json (sampo-eval) and, where sweep-budget chose the budget, budget.json.

usage: python3 bench/python/sweep_table.py OUT_DIR
"""

import csv
import json
import os
import sys

out = sys.argv[1]
rows = list(csv.DictReader(open(os.path.join(out, "sweep.csv"))))
fit = json.load(open(os.path.join(out, "fit.json")))
reports = {r["size"]: json.load(open(os.path.join(out, f"{r['size']}_report.json"))) for r in rows}


def interval(s, digits):
    lo, hi = s["ci90"]
    return f"{s['value']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def score(entry, metric, reduction, digits):
    return interval(entry[metric][reduction], digits)


def fvd(entry):
    f = entry.get("fvd")
    return interval(f["single_sample"], 0) if f else "—"


def scores(entry):
    return [score(entry, "psnr", "first_sample", 2), score(entry, "ssim", "first_sample", 3), score(entry, "lpips", "first_sample", 3),
            f"{entry['psnr']['best_of_n']['value']:.2f}", fvd(entry)]


print("| size | parameters | tokens | training FLOPs | val CE | first-sample PSNR | first-sample SSIM | first-sample LPIPS "
      "| best-of-N PSNR | single-sample FVD | training min |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    cells = [r["size"], f"{int(r['parameters']) / 1e6:.1f} M", f"{int(r['tokens_seen']) / 1e6:.1f} M", f"{float(r['flops']):.2e}",
             f"{float(r['val_ce']):.3f}", *scores(reports[r["size"]]["model"]), f"{float(r['wall_s']) / 60:.1f}"]
    print("| " + " | ".join(cells) + " |")
any_report = next(iter(reports.values()))
for name, key in (("copy-last", "copy_last_frame"), ("tokenizer ceiling", "tokenizer_reconstruction")):
    print("| " + " | ".join([name, "", "", "", "", *scores(any_report["baselines"][key]), ""]) + " |")
print()
samples = any_report["model"]["samples_per_video"]
print(f"Scores: {len(any_report['per_video'])} test videos, {samples} samples each (best-of-N: N = {samples}), "
      f"LPIPS {any_report['metrics']['lpips_net']}, 90 % bootstrap intervals over videos.")
for quantity in ("parameters", "compute"):
    law = fit[quantity]["power_law"]
    lo, hi = law["alpha_ci90"]
    # The exponent as printed is −α, so a loss that rises with x (α < 0) reads right too.
    trend = "falls" if law["alpha"] > 0 else "rises"
    print(f"- validation CE against {quantity}: L = {law['a']:.3g} · x^({-law['alpha']:.4f}), "
          f"α = {law['alpha']:.4f}, standard error {law['alpha_se']:.4f}, 90 % interval [{lo:.4f}, {hi:.4f}]: "
          f"the loss {trend} with {quantity}")
budget = os.path.join(out, "budget.json")
if os.path.exists(budget):
    b = json.load(open(budget))
    rates = ", ".join(f"{s} {v:.0f}" for s, v in b["tokens_per_s"].items())
    print(f"- budget: measured tokens/s {rates}; {b['share_training']:.0%} of {b['seconds']:.0f} s at "
          f"{b['seconds_per_token_all_sizes'] * 1e6:.2f} µs per token for the three sizes together → "
          f"{b['steps']} steps × {b['tokens_per_step']} tokens = {b['tokens']} tokens per size")
