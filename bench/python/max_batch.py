"""The largest batch a training step fits in GPU memory, found by running it: a command with
`{batch}` in it is run once per try, each a process of its own, so an out-of-memory error
leaves nothing behind for the next.

The search starts from a prediction where it can: the command's JSON line reports its peak
memory (`peak_mem_gb`), and the peaks at `--start` and twice that give the memory of one more
sample and of none. The batch that would fill `--capacity-gb` (by default 95 % of the GPU's
memory as nvidia-smi reports it) is tried first, then steps up or down (6 %, then twice the
last step each time) until one try runs and one does not, then bisection. Without peaks (or when the prediction does not hold)
it doubles from `--start` until a try fails. Bisection stops once the first failing batch is
within `--resolution` (a fraction of the largest that ran; 0: exact) of the largest that ran.
`--bracket RAN FAILED` resumes a search that `--time-limit` cut short, from the bracket its
line gave: bisection only, no try outside it.

usage: python3 max_batch.py [--start 8] [--limit 4096] [--resolution 0] [--capacity-gb GB] [--label TEXT] [--time-limit S]
                            [--bracket RAN FAILED] -- COMMAND ... {batch} ...
prints one JSON line: the label, the largest batch that ran, the smallest that did not, the
prediction, whether the search ended (`complete`: false once --time-limit stopped it), and
every try.
"""

import argparse
import json
import math
import subprocess
import sys
import time

p = argparse.ArgumentParser()
p.add_argument("--start", type=int, default=8)
p.add_argument("--limit", type=int, default=4096)
p.add_argument("--resolution", type=float, default=0.0)
p.add_argument("--capacity-gb", type=float)
p.add_argument("--label", default="")
p.add_argument("--time-limit", type=float, help="seconds after which no try starts: the line then gives the bracket so far")
p.add_argument("--bracket", type=int, nargs=2, metavar=("RAN", "FAILED"),
               help="a batch known to run and a larger one known to fail (an earlier search's line): bisect between them")
p.add_argument("command", nargs=argparse.REMAINDER)
args = p.parse_args()
if args.bracket and not 0 <= args.bracket[0] < args.bracket[1]:
    sys.exit(f"max_batch.py: --bracket {args.bracket[0]} {args.bracket[1]}: the batch that ran must be below the one that failed")
command = args.command[1:] if args.command[:1] == ["--"] else args.command
if not any("{batch}" in c for c in command):
    sys.exit("max_batch.py: the command needs a {batch} placeholder")

tries = []
began = time.perf_counter()


class OutOfTime(Exception):
    """--time-limit passed before the search ended."""


def peak_of(stdout):
    """The last JSON line's peak_mem_gb, or None."""
    for line in reversed(stdout.strip().splitlines()):
        try:
            return json.loads(line).get("peak_mem_gb")
        except (ValueError, AttributeError):
            continue
    return None


def why_failed(stderr):
    """A failed try's reason: the message of the last Rust panic (the lines after `panicked at`,
    where torch's out-of-memory error says how much was reserved; the last, since a worker
    thread's panic can come before the main thread's) up to torch's C++ backtrace, else the
    last line."""
    lines = stderr.strip().splitlines() or [""]
    at = next((i for i in reversed(range(len(lines))) if "panicked at" in lines[i]), None)
    message = []
    for line in lines[at + 1:] if at is not None else []:
        if line.startswith(("stack backtrace", "note:")):
            break
        if "Exception raised from" in line:
            message.append(line.split("Exception raised from")[0].strip())
            break
        message.append(line.strip())
    return " ".join(message) if message else lines[-1]


def fits(batch):
    """Runs the command at `batch`; whether it ran."""
    if any(t["batch"] == batch for t in tries):
        return next(t["ok"] for t in tries if t["batch"] == batch)
    if args.time_limit is not None and time.perf_counter() - began > args.time_limit:
        raise OutOfTime
    start = time.perf_counter()
    run = subprocess.run([c.replace("{batch}", str(batch)) for c in command], capture_output=True, text=True)
    tail = [why_failed(run.stderr)] if run.returncode else []
    tries.append({"batch": batch, "ok": run.returncode == 0, "s": round(time.perf_counter() - start, 1),
                  "peak_mem_gb": peak_of(run.stdout) if run.returncode == 0 else None, "error": tail[0][:1200] if tail else None})
    print(f"max_batch.py: {args.label} batch {batch}: {'ran' if run.returncode == 0 else 'failed'}", file=sys.stderr, flush=True)
    return run.returncode == 0


def capacity_gb():
    """--capacity-gb, else 95 % of the first GPU's memory (nvidia-smi's MiB), else None."""
    if args.capacity_gb:
        return args.capacity_gb
    try:
        mib = subprocess.run(["nvidia-smi", "--query-gpu=memory.total", "--format=csv,noheader,nounits"],
                             capture_output=True, text=True, check=True).stdout.split()[0]
        return 0.95 * float(mib) * 2**20 / 1e9
    except (OSError, subprocess.CalledProcessError, IndexError, ValueError):
        return None


def predicted():
    """The batch that fills the capacity by the peaks at --start and twice it, or None."""
    small, large = args.start, 2 * args.start
    if not (fits(small) and fits(large)):
        return None
    p_small, p_large = (next(t["peak_mem_gb"] for t in tries if t["batch"] == b) for b in (small, large))
    capacity = capacity_gb()
    if p_small is None or p_large is None or capacity is None or p_large <= p_small:
        return None
    per_sample = (p_large - p_small) / (large - small)
    return max(large, min(args.limit, int((capacity - (p_small - small * per_sample)) / per_sample)))


def bracket_from(guess):
    """(largest that ran, first that failed or None), stepping from `guess` by 6 %, a step
    twice the last each time the prediction still holds."""
    step = 0.06
    if fits(guess):
        good = guess
        while good < args.limit:
            up = min(args.limit, max(good + 1, math.ceil(good * (1 + step))))
            if not fits(up):
                return good, up
            good, step = up, 2 * step
        return good, None
    bad = guess
    while bad > 1:
        down = min(bad - 1, int(bad / (1 + step)))
        if fits(down):
            return down, bad
        bad, step = down, 2 * step
    return 0, bad


def bracket_by_doubling():
    """(largest that ran, first that failed or None), doubling from --start; the last try is
    --limit itself, so that a limit between two powers is reached."""
    good, batch = 0, min(args.start, args.limit)
    while True:
        if not fits(batch):
            return good, batch
        if batch == args.limit:
            return batch, None
        good, batch = batch, min(batch * 2, args.limit)


guess, complete = None, True
try:
    if args.bracket:
        good, bad = args.bracket
    else:
        guess = predicted()
        good, bad = bracket_from(guess) if guess else bracket_by_doubling()
    while bad is not None and bad - good > max(1, args.resolution * good):
        mid = (good + bad) // 2
        if fits(mid):
            good = mid
        else:
            bad = mid
except OutOfTime:
    complete = False
    known_good, known_bad = args.bracket or (0, None)
    good = max([t["batch"] for t in tries if t["ok"]] + [known_good])
    bad = min([t["batch"] for t in tries if not t["ok"] and t["batch"] > good] + ([known_bad] if known_bad else []), default=None)
print(json.dumps({"label": args.label, "largest_batch": good, "first_failing": bad, "predicted": guess, "complete": complete, "tries": tries}))
