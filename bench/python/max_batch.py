"""The largest batch a training step fits in GPU memory, found by running it: a command with
`{batch}` in it is run at 8, 16, 32, ... clips until it fails (out of memory), then bisected
between the last batch that ran and the first that did not. Each try is a process of its own,
so an out-of-memory error leaves nothing behind for the next.

usage: python3 max_batch.py [--start 8] [--limit 4096] [--label TEXT] -- COMMAND ... {batch} ...
prints one JSON line: the label, the largest batch that ran, the smallest that did not, and
every try.
"""

import argparse
import json
import subprocess
import sys
import time

p = argparse.ArgumentParser()
p.add_argument("--start", type=int, default=8)
p.add_argument("--limit", type=int, default=4096)
p.add_argument("--label", default="")
p.add_argument("command", nargs=argparse.REMAINDER)
args = p.parse_args()
command = args.command[1:] if args.command[:1] == ["--"] else args.command
if not any("{batch}" in c for c in command):
    sys.exit("max_batch.py: the command needs a {batch} placeholder")

tries = []


def fits(batch):
    start = time.perf_counter()
    run = subprocess.run([c.replace("{batch}", str(batch)) for c in command], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    tail = run.stderr.strip().splitlines()[-1:] if run.returncode else []
    tries.append({"batch": batch, "ok": run.returncode == 0, "s": round(time.perf_counter() - start, 1), "error": tail[0][:200] if tail else None})
    return run.returncode == 0


good, bad = 0, None
batch = args.start
while batch <= args.limit:
    if not fits(batch):
        bad = batch
        break
    good, batch = batch, batch * 2
while bad is not None and bad - good > 1:
    mid = (good + bad) // 2
    if fits(mid):
        good = mid
    else:
        bad = mid
print(json.dumps({"label": args.label, "largest_batch": good, "first_failing": bad, "tries": tries}))
