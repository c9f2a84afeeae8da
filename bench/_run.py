"""Run one command as a child process; print its wall seconds, CPU seconds (user + system) and peak RSS (MiB) as
JSON (used by the benchmarks). CPU seconds are the steadier figure on a machine shared with other jobs."""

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
usage = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_mib": usage.ru_maxrss / 1024}))
