"""How fast this machine runs Python right now, as one number: the median time of a fixed piece
of pure-Python work (dict updates and integer arithmetic, as a web request's framework code is).
The machines here are shared, and one request's CPU time has differed by 2x between hours of the
same day for the same code (docs/study.md, "Load"); the web benchmarks print this probe before
and after their run, so a figure can be set beside another hour's. Also `tree_cpu_s`, the CPU
time of a process tree (a server, its workers, a PostgreSQL cluster), which they report too.

    python benchmarks/machine.py            # prints {"python_probe_ms": ..., "load_average": [...]}
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path


def _work() -> int:
    d: dict[int, int] = {}
    for i in range(200_000):
        k = i % 1000
        d[k] = d.get(k, 0) + (i * 7 >> 2)
    return len(d)


def python_probe_ms(repeats: int = 7) -> float:
    """The median of `repeats` timings of the same work, in ms (about 20-40 ms each here)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        _work()
        times.append(time.perf_counter() - t)
    return round(1000 * statistics.median(times), 1)


def tree_cpu_s(pids: list[int]) -> tuple[float, float]:
    """CPU seconds (user, system) used so far by these processes and their descendants, those
    still running and those that ended and were waited for (Linux /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                f = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            # ppid; utime + cutime, stime + cstime (c: children already waited for)
            stats[int(d.name)] = (int(f[1]), (int(f[11]) + int(f[13])) / tick, (int(f[12]) + int(f[14])) / tick)
    keep = set(pids)
    for pid, (ppid, _, _) in sorted(stats.items()):
        if ppid in keep:
            keep.add(pid)
    return (sum(u for pid, (_, u, _) in stats.items() if pid in keep),
            sum(k for pid, (_, _, k) in stats.items() if pid in keep))


if __name__ == "__main__":
    print(json.dumps({"python_probe_ms": python_probe_ms(),
                      "load_average": [round(x, 2) for x in os.getloadavg()]}))
