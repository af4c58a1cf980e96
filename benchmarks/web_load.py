"""A study launch over real HTTP: N simulated participants arrive within a few seconds and play
the whole study (entry link, consent, instructions, a practice game, every scored game, the end
page), as a browser would (each move followed by the new patch image), paced like people or
flat out. Prints JSON: per-endpoint p50/p95/p99, errors, moves acknowledged vs stored, load,
and `cpu_utilisation`, the share of the cores the run's own processes used.

    python benchmarks/web_load.py [--participants 200] [--arrival-s 10] [--pace 0.5 2.0 | --flat-out]
                                  [--games 12] [--db URL | --postgres] [--workers N] [--agent-worker]
                                  [--max-s 600] [--trace TSV]

It starts `airloc serve` itself (on 127.0.0.1 only, a temporary database and a small generated
dataset) unless --url names a server already running on this machine. Bounded: every
participant stops at --max-s, and the run ends when the last one has.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import aiohttp
import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from machine import python_probe_ms, tree_cpu_s  # noqa: E402  (benchmarks/machine.py, beside this file)

STUDY = "load"


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return round(xs[min(len(xs) - 1, int(q * len(xs)))] * 1000, 1)


def endpoint(method: str, path: str) -> str:
    path = re.sub(r"/api/games/[^/]+", "/api/games/{token}", path)
    path = re.sub(r"/api/img/[^/?]+", "/api/img/{token}", path)
    return f"{method} {path.split('?')[0]}"


class Stats:
    def __init__(self):
        self.lat: dict[str, list[float]] = defaultdict(list)
        self.errors: dict[str, int] = defaultdict(int)
        self.error_samples: list[str] = []
        self.moves_acked = 0
        self.participants_done = 0
        self.participants_stopped = 0
        self.loop_lag: list[float] = []
        self.trace: list[tuple[float, str, float]] = []      # (when, endpoint, latency) for --trace

    def error(self, what: str) -> None:
        self.errors[what] += 1
        if len(self.error_samples) < 20:
            self.error_samples.append(what)


class Reply:
    """What a participant's request got back (status and body, read in full)."""

    def __init__(self, status_code: int, body: bytes):
        self.status_code, self.body = status_code, body

    @property
    def text(self) -> str:
        return self.body.decode("utf-8", "replace")

    def json(self):
        return json.loads(self.body)


async def call(c: aiohttp.ClientSession, st: Stats, method: str, path: str, ok=(200, 204, 303), **kw):
    name = endpoint(method, path)
    t0 = time.perf_counter()
    try:
        async with c.request(method, path, allow_redirects=False, **kw) as resp:
            r = Reply(resp.status, await resp.read())
    except (aiohttp.ClientError, asyncio.TimeoutError) as e:
        st.lat[name].append(time.perf_counter() - t0)
        st.error(f"{name}: {type(e).__name__}")
        return None
    st.lat[name].append(time.perf_counter() - t0)
    st.trace.append((t0, name, st.lat[name][-1]))
    if r.status_code not in ok:
        st.error(f"{name}: {r.status_code} {r.text[:120]}")
        return None
    return r


async def play_game(c, st: Stats, g: dict, pace, deadline: float, rng: random.Random) -> bool:
    r = await call(c, st, "POST", f"/api/games/{g['game']}/start", json={})
    if r is None:
        return False
    g = r.json()
    for path in (g["goal_image"],) + (() if g.get("current_image_data") else (g["current_image"],)):
        await call(c, st, "GET", path)
    while g["status"] == "playing":
        if time.monotonic() > deadline:
            return False
        if pace:
            await asyncio.sleep(rng.uniform(*pace))
        body = {"step": g["moves_made"], "action": rng.randrange(8), "reaction_ms": 900}
        r = await call(c, st, "POST", f"/api/games/{g['game']}/moves", ok=(200, 409), json=body)
        if r is None:
            return False
        if r.status_code == 409:       # time up (slow pacing): the game is over
            st.error(f"POST /api/games/{{token}}/moves: 409 {r.json().get('error')}")
            return True
        g = r.json()
        st.moves_acked += not g.get("repeated")
        if not g.get("current_image_data"):         # as the browser: an inline patch needs no request
            await call(c, st, "GET", g["current_image"])
    return True


async def participant(base: str, i: int, st: Stats, args, start_at: float, deadline: float) -> None:
    rng = random.Random(i)
    await asyncio.sleep(max(0.0, start_at - time.monotonic()))
    pace = None if args.flat_out else tuple(args.pace)
    # One session per participant: its own connection and cookie jar, as one browser. aiohttp,
    # not httpx: on the same 2 cores the generator's own CPU and collector pauses are part of
    # every latency it times. At 200 paced, httpx took 75 s of CPU and paused 55-115 ms every
    # ~9 s to collect its cycles; aiohttp 22 s and no full collection during the run.
    async with aiohttp.ClientSession(base_url=base, timeout=aiohttp.ClientTimeout(total=args.timeout_s),
                                     cookie_jar=aiohttp.CookieJar(unsafe=True)) as c:
        who = f"load-{i:04d}"
        if await call(c, st, "GET", f"/s/{STUDY}?participant={who}", ok=(200,)) is None:
            return
        if await call(c, st, "POST", f"/s/{STUDY}/consent",
                      data={"decision": "accept", "participant": who}, ok=(303,)) is None:
            return
        await call(c, st, "GET", f"/s/{STUDY}/instructions", ok=(200,))
        await call(c, st, "GET", f"/s/{STUDY}/play", ok=(200,))
        r = await call(c, st, "POST", f"/api/s/{STUDY}/practice", json={})
        if r is None or not await play_game(c, st, r.json(), pace, deadline, rng):
            st.participants_stopped += 1
            return
        r = await call(c, st, "POST", f"/api/s/{STUDY}/scored", json={})
        while r is not None and r.json().get("current"):
            if not await play_game(c, st, r.json()["current"], pace, deadline, rng):
                st.participants_stopped += 1
                return
            r = await call(c, st, "GET", f"/api/s/{STUDY}/session")
        if r is not None and r.json()["state"] == "finished":
            await call(c, st, "GET", f"/s/{STUDY}/done", ok=(200,))
            st.participants_done += 1
        else:
            st.participants_stopped += 1


def start_server(args, tmp: Path) -> tuple[subprocess.Popen, str, str]:
    sys.path.insert(0, str(ROOT / "tests"))      # the tests' helpers: a small generated dataset, a study file
    from helpers import build_test_dataset, free_port, study_toml

    ds = build_test_dataset(tmp / "data", sizes=((1520, 1010),) * 6, fractions=(0.34, 0.33, 0.33))
    per = {d: args.games // 4 + (d <= args.games % 4) for d in (1, 2, 3, 4)}
    study = tmp / "load.toml"
    study.write_text(study_toml(ds.path, STUDY, per_difficulty=per, time_limit_s=600))
    db = args.db or f"sqlite:///{tmp / 'load.sqlite'}"
    port = free_port()
    cmd = [sys.executable, "-m", "app.cli", "serve", "--study", str(study), "--db", db, "--host", "127.0.0.1",
           "--port", str(port), "--log-level", "warning"]
    if args.workers > 1:
        cmd += ["--workers", str(args.workers)]
    if args.agent_worker:
        cmd += ["--no-agent-thread"]
    env = {**os.environ, "AIRLOC_RESEARCHER_PASSWORD": "load test password"}
    log = open(tmp / "server.log", "w")          # the server's own messages (tail printed on errors)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log, text=True)
    base = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60:
        try:
            if httpx.get(base + f"/s/{STUDY}", timeout=2).status_code == 200:
                return proc, base, db
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(f"the server did not start: {(tmp / 'server.log').read_text()[-2000:]}")
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not answer within 60 s")


def stored_moves(db: str) -> int:
    from sqlalchemy import create_engine, text

    eng = create_engine(db)
    with eng.connect() as conn:
        n = conn.execute(text("SELECT count(*) FROM moves JOIN plays ON plays.id = moves.play_id "
                              "WHERE plays.actor_kind = 'human'")).scalar()
    eng.dispose()
    return int(n)


async def run(args, base: str) -> tuple[Stats, float]:
    st = Stats()
    t0 = time.monotonic()
    deadline = t0 + args.max_s
    tasks = [participant(base, i, st, args, t0 + args.arrival_s * i / max(1, args.participants - 1), deadline)
             for i in range(args.participants)]
    lag = asyncio.ensure_future(loop_lag(st))
    await asyncio.gather(*tasks)
    lag.cancel()
    return st, time.monotonic() - t0


async def loop_lag(st: Stats) -> None:
    """How late this generator's own event loop wakes up: a latency it adds to every request it times."""
    while True:
        t = time.perf_counter()
        await asyncio.sleep(0.01)
        st.loop_lag.append(time.perf_counter() - t - 0.01)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--participants", type=int, default=200)
    ap.add_argument("--arrival-s", type=float, default=10.0, help="all participants arrive within this time")
    ap.add_argument("--pace", type=float, nargs=2, default=(0.5, 2.0), metavar=("MIN_S", "MAX_S"))
    ap.add_argument("--flat-out", action="store_true", help="no pause between moves")
    ap.add_argument("--games", type=int, default=12, help="scored games per participant")
    ap.add_argument("--db", help="database URL for the server (default: a temporary SQLite file)")
    ap.add_argument("--postgres", action="store_true",
                    help="a throwaway PostgreSQL cluster for the server (tests/pgtest.py: initdb in a temporary "
                         "folder, fsync off), stopped at the end")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--agent-worker", action="store_true", help="agents in a separate `airloc worker`")
    ap.add_argument("--url", help="an already running server on this machine (then --db names its database)")
    ap.add_argument("--max-s", type=float, default=600.0, help="hard bound on the whole run")
    ap.add_argument("--timeout-s", type=float, default=30.0, help="per request")
    ap.add_argument("--trace", type=Path, metavar="TSV", help="write every request (start s, endpoint, ms) here")
    args = ap.parse_args()
    if args.participants > 2000:
        ap.error("at most 2000 participants")
    if args.url and not re.match(r"^https?://(127\.\d+\.\d+\.\d+|localhost|\[::1\])(:\d+)?$", args.url):
        ap.error("--url must be a server on this machine (127.0.0.0/8, localhost or [::1])")

    if args.postgres:
        if args.db or args.url:
            ap.error("--postgres starts its own database: not with --db or --url")
        sys.path.insert(0, str(ROOT / "tests"))
        import pgtest

        args.db = pgtest.new_postgres_database()
        postmaster = pgtest.postmaster_pid()
    else:
        postmaster = None
    probe_before = python_probe_ms()
    with tempfile.TemporaryDirectory() as tmp:
        proc = worker = None
        if args.url:
            base, db = args.url, args.db
        else:
            proc, base, db = start_server(args, Path(tmp))
            if args.agent_worker:
                worker = subprocess.Popen([sys.executable, "-m", "app.cli", "worker", "--db", db],
                                          cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        load_before = os.getloadavg()
        trees = {"server": [proc.pid] if proc is not None else [], "agent_worker": [worker.pid] if worker else [],
                 "database": [postmaster] if postmaster else []}
        cpu_before, own_before = {k: tree_cpu_s(v) for k, v in trees.items() if v}, time.process_time()
        try:
            gc.collect()
            gc.freeze()         # as the server does: full collections then skip what was imported
            st, wall = asyncio.run(run(args, base))
            load_after = os.getloadavg()
            cpu = {k: [a - b for a, b in zip(tree_cpu_s(trees[k]), before)] for k, before in cpu_before.items()}
            client_cpu = time.process_time() - own_before
            t = time.perf_counter()
            try:        # is the server still answering once the participants have gone?
                r = httpx.get(base + "/researcher/login", timeout=30)
                researcher_ms = round((time.perf_counter() - t) * 1000, 1) if r.status_code == 200 else None
            except httpx.HTTPError:
                researcher_ms = None
        finally:
            for p in (worker, proc):
                if p is not None:
                    p.send_signal(signal.SIGTERM)
            stopped = []
            for p in (worker, proc):
                if p is not None:
                    try:
                        p.wait(20)
                        stopped.append(True)
                    except subprocess.TimeoutExpired:
                        p.kill()
                        stopped.append(False)
        stored = stored_moves(db) if db else None
        probe_after = python_probe_ms()
        text = (Path(tmp) / "server.log").read_text() if not args.url else ""
        server_log = "\n".join([x for x in text.splitlines() if re.search(r"died|[Kk]ill|[Ss]tart|Waiting|Error", x)][-30:]
                               + ["...", text[-2000:]]) if text else ""
    out = {
        "participants": args.participants, "arrival_s": args.arrival_s,
        "pace_s": None if args.flat_out else list(args.pace), "scored_games": args.games,
        "db": (db or "").split(":")[0], "workers": args.workers, "wall_s": round(wall, 1),
        "finished": st.participants_done, "stopped": st.participants_stopped,
        "errors": sum(st.errors.values()), "error_kinds": dict(st.errors), "error_samples": st.error_samples,
        "moves_acknowledged": st.moves_acked, "moves_stored": stored,
        "endpoints": {k: {"n": len(v), "p50_ms": pct(v, 0.5), "p95_ms": pct(v, 0.95), "p99_ms": pct(v, 0.99),
                          "max_ms": round(max(v) * 1000, 1)} for k, v in sorted(st.lat.items())},
        "requests_per_s": round(sum(len(v) for v in st.lat.values()) / wall, 1),
        # CPU seconds over the run: the web server (all its workers), the agent worker, the
        # database cluster (--postgres), each as user + system; and the web server's per request
        "cpu_s": {k: {"user": round(u, 1), "system": round(k_, 1)} for k, (u, k_) in cpu.items()},
        "server_cpu_ms_per_request": round(1000 * sum(cpu["server"]) / max(1, sum(len(v) for v in st.lat.values())), 2)
        if "server" in cpu else None,
        "load_generator_cpu_s": round(client_cpu, 1),      # this script's own CPU (same machine)
        # the share of the machine's cores that the run itself used (server, agent worker,
        # database, this script): near 1 the requests queue for a core, and no code change that
        # leaves it there can bring the tail down; other processes' CPU is not counted
        "cpu_utilisation": round((sum(u + k_ for u, k_ in cpu.values()) + client_cpu) / (wall * (os.cpu_count() or 1)), 2),
        "load_generator_loop_lag_ms": {"p50": pct(st.loop_lag, 0.5), "p99": pct(st.loop_lag, 0.99),
                                       "max": round(max(st.loop_lag, default=0) * 1000, 1)},
        "researcher_page_after_ms": researcher_ms,
        "sigterm_stopped_server": all(stopped) if stopped else None,
        "loadavg_before": [round(x, 2) for x in load_before], "loadavg_after": [round(x, 2) for x in load_after],
        "cpus": os.cpu_count(),
        # this machine's speed before and after (benchmarks/machine.py): compare runs by it
        "python_probe_ms": {"before": probe_before, "after": probe_after},
    }
    if out["errors"] and server_log:
        out["server_log_tail"] = server_log
    if args.trace:
        t0 = min((t for t, _, _ in st.trace), default=0.0)
        args.trace.write_text(f"# t0 {time.time() - time.perf_counter() + t0:.3f}\n" + "".join(f"{t - t0:.3f}\t{name}\t{ms * 1000:.1f}\n" for t, name, ms in st.trace))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
