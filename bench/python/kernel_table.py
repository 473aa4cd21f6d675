"""Where a training step's time goes, read from Chrome traces (bench-gpu --trace for ours,
torch_step.py / torch_tokenizer_step.py --trace for PyTorch's), side by side.

usage: python3 kernel_table.py [--steps 3] [--top 15] NAME=TRACE.json ...

On a GPU trace it sums each kernel's time on the device, by kind (matrix products, attention,
normalisation, the loss's softmax, the optimiser, copies and casts, reductions, other
elementwise kernels, Triton's fused kernels), per step; on a CPU trace (no kernels) it sums
the top-level operators the host ran, by name. Then the wall time a step and, on a GPU, the
share of it a kernel ran (well below 100 %: the GPU waits for the host's launches), the peak of
the allocator, and the costliest entries of each trace. On a GPU, last, where the GPU waited:
each stretch with no kernel running is charged to the host's top-level operator (per thread)
that launched the kernel ending it, the launch being what the GPU waited for.
"""
import bisect
import argparse
import collections
import json

KINDS = [  # first match wins, on the lower-cased kernel name
    ("attention", ("flash", "fmha", "attention", "sdpa")),
    ("matrix products", ("gemm", "cutlass", "xmma", "nvjet", "cublas", "matmul", "splitk")),
    ("normalisation", ("layer_norm", "layernorm", "group_norm", "groupnorm", "batch_norm")),
    ("softmax and loss", ("softmax", "nll", "cross_entropy", "gather")),
    ("optimiser", ("adam", "multi_tensor", "foreach")),
    ("Triton (fused)", ("triton",)),
    ("copies and casts", ("copy", "cast", "catarray", "cat_", "memcpy", "memset", "transpose", "permute")),
    ("reductions", ("reduce", "norm_kernel", "sum")),
    ("elementwise", ("elementwise", "vectorized", "unrolled", "pointwise", "fill")),
]


def kind(name):
    low = name.lower()
    return next((k for k, keys in KINDS if any(key in low for key in keys)), "other")


def events(path):
    with open(path) as f:
        trace = json.load(f)
    return [e for e in trace["traceEvents"] if e.get("ph") == "X" and "dur" in e]


def kernels(evs):
    return [e for e in evs if e.get("cat") in ("kernel", "gpu_memcpy", "gpu_memset")]


def top_level_ops(evs):
    """The host's operators not inside another operator of the same thread."""
    ops = sorted((e for e in evs if e.get("cat") == "cpu_op"), key=lambda e: (e["tid"], e["ts"], -e["dur"]))
    out, end = [], {}
    for e in ops:
        if e["ts"] >= end.get(e["tid"], -1):
            out.append(e)
            end[e["tid"]] = e["ts"] + e["dur"]
    return out


def launching_ops(evs):
    """Kernel correlation id → the top-level operator whose thread launched it then."""
    by_tid = collections.defaultdict(list)
    for op in top_level_ops(evs):
        by_tid[op["tid"]].append(op)
    starts = {tid: [op["ts"] for op in ops] for tid, ops in by_tid.items()}
    out = {}
    for e in evs:
        if e.get("cat") not in ("cuda_runtime", "cuda_driver") or "correlation" not in e.get("args", {}):
            continue
        ops = by_tid.get(e["tid"], [])
        i = bisect.bisect_right(starts.get(e["tid"], []), e["ts"]) - 1
        if i >= 0 and e["ts"] <= ops[i]["ts"] + ops[i]["dur"]:
            out[e["args"]["correlation"]] = ops[i]["name"]
    return out


def idle_by_launcher(evs, steps, min_us=5.0):
    """(idle ms a step, stretches a step, {operator: idle ms a step}): the stretches of at least
    `min_us` with no kernel on the GPU, each charged to what launched the kernel ending it."""
    ks = sorted(kernels(evs), key=lambda e: e["ts"])
    launcher = launching_ops(evs)
    charged, total, count, busy_until = collections.defaultdict(float), 0.0, 0, None
    for k in ks:
        if busy_until is not None and k["ts"] - busy_until >= min_us:
            gap = (k["ts"] - busy_until) / 1e3 / steps
            total, count = total + gap, count + 1 / steps
            charged[launcher.get(k.get("args", {}).get("correlation"), "(no host operator)")] += gap
        end = k["ts"] + k["dur"]
        busy_until = end if busy_until is None else max(busy_until, end)
    return total, count, charged


def memory_peak_mb(path, on_gpu):
    """The most bytes the traced steps held at once on the device, above what was held when
    the trace began (torch's allocator events; the trace starts between two steps)."""
    with open(path) as f:
        trace = json.load(f)
    device_type = 1 if on_gpu else 0
    mem = sorted((e for e in trace["traceEvents"] if e.get("name") == "[memory]" and e["args"].get("Device Type") == device_type), key=lambda e: e["ts"])
    if not mem:
        return None
    held_at_start = mem[0]["args"]["Total Allocated"] - mem[0]["args"]["Bytes"]
    return (max(e["args"]["Total Allocated"] for e in mem) - held_at_start) / 2**20


def span_ms(path):
    """From the first operator or kernel to the end of the last: the traced steps' wall time."""
    evs = [e for e in events(path) if e.get("cat") in ("cpu_op", "kernel", "gpu_memcpy", "gpu_memset")]
    return (max(e["ts"] + e["dur"] for e in evs) - min(e["ts"] for e in evs)) / 1e3


def summarise(path, steps):
    evs = events(path)
    ks = kernels(evs)
    on_gpu = bool(ks)
    rows = ks if on_gpu else top_level_ops(evs)
    by_kind, by_name = collections.defaultdict(lambda: [0.0, 0]), collections.defaultdict(lambda: [0.0, 0])
    for e in rows:
        group = kind(e["name"]) if on_gpu else e["name"]
        for table, key in ((by_kind, group), (by_name, e["name"])):
            table[key][0] += e["dur"] / 1e3 / steps  # µs → ms a step
            table[key][1] += 1 / steps
    return on_gpu, by_kind, by_name


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=3, help="steps each trace holds")
    p.add_argument("--top", type=int, default=15)
    p.add_argument("traces", nargs="+", help="NAME=PATH")
    args = p.parse_args()
    runs = [(t.split("=", 1)[0], summarise(t.split("=", 1)[1], args.steps)) for t in args.traces]
    gpu = {on for _, (on, _, _) in runs}
    assert len(gpu) == 1, "GPU and CPU traces mixed"
    unit = "kernel ms a step (kernels)" if gpu.pop() else "top-level host operators, ms a step (calls)"
    names = [n for n, _ in runs]
    print(f"| {'kind' if runs[0][1][0] else 'operator'} | " + " | ".join(f"{n}: {unit}" for n in names) + " |")
    print("|---|" + "---|" * len(names))
    groups = sorted({g for _, (_, k, _) in runs for g in k}, key=lambda g: -max(k.get(g, [0])[0] for _, (_, k, _) in runs))
    for g in groups[: max(args.top, len(KINDS) + 1)]:
        print(f"| {g} | " + " | ".join(f"{k[g][0]:.2f} ({k[g][1]:.0f})" if g in k else "-" for _, (_, k, _) in runs) + " |")
    print("| **total** | " + " | ".join(f"**{sum(v[0] for v in k.values()):.2f}** ({sum(v[1] for v in k.values()):.0f})" for _, (_, k, _) in runs) + " |")
    spans = [span_ms(t.split("=", 1)[1]) / args.steps for t in args.traces]
    print("| wall ms a step, first event to last | " + " | ".join(f"{w:.2f}" for w in spans) + " |")
    if runs[0][1][0]:
        busy = [sum(v[0] for v in k.values()) / w for (_, (_, k, _)), w in zip(runs, spans)]
        print("| GPU busy share (kernel time / wall) | " + " | ".join(f"{b:.0%}" for b in busy) + " |")
    peaks = [memory_peak_mb(t.split("=", 1)[1], on) for t, (_, (on, _, _)) in zip(args.traces, runs)]
    print("| peak MiB allocated above the start | " + " | ".join("-" if p is None else f"{p:.0f}" for p in peaks) + " |")
    for name, (_, _, by_name) in runs:
        print(f"\n{name}: the {args.top} costliest, ms a step (count)")
        for n, (ms, count) in sorted(by_name.items(), key=lambda kv: -kv[1][0])[: args.top]:
            print(f"  {ms:8.2f} ({count:4.0f})  {n[:140]}")
    if not runs[0][1][0]:
        return
    for (name, _), t in zip(runs, args.traces):
        idle, stretches, charged = idle_by_launcher(events(t.split("=", 1)[1]), args.steps)
        print(f"\n{name}: the GPU idle {idle:.2f} ms a step ({stretches:.0f} stretches of 5 µs or more), by the operator whose launch ended them")
        for op, ms in sorted(charged.items(), key=lambda kv: -kv[1])[: args.top]:
            print(f"  {ms:8.2f}  {op[:140]}")


if __name__ == "__main__":
    main()
