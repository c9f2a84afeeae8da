"""Run one command as a child process; print its wall seconds and peak RSS (MiB) as JSON (used by the benchmarks)."""

import json
import resource
import subprocess
import sys
import time

t0 = time.perf_counter()
proc = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
wall = time.perf_counter() - t0
if proc.returncode != 0:
    sys.exit(f"command failed ({proc.returncode}): {' '.join(sys.argv[1:])}\n{proc.stderr}")
print(json.dumps({"wall_s": wall, "peak_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))
