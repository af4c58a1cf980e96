"""Where a request's time goes in one process: the web app called as an ASGI app (no socket, no
uvicorn), one simulated participant after another through the whole study (entry link, consent,
instructions, game page, a practice game, every scored game, a static file), each request
timed whole and inside the service call its route makes (app/services/entry.py, game_api.py).
What is outside the service is the rest: routing, dependencies, body and response models, the
thread hop, the middleware, and a page's template. Prints JSON: per request kind, n and the mean
ms whole, in the service and outside it, and in write transactions (`write_ms`: on SQLite the
time the request held the process's write lock, which every other write waits for; the queue of
a launch is there); `arrival_ms`, one of each request up to the scored games.

    python benchmarks/request_cost.py [--participants 30] [--games 12] [--postgres] [--warmup 1]

The first --warmup participants play untimed: what a process pays once (templates compiled,
Python's mimetypes table read on the first static file, ~65 ms) would otherwise sit in the
means of the first requests of each kind.

Per request kind also `cpu_ms` (this process's CPU: the server's own, without the database's
on PostgreSQL) and `statements` (SQL statements sent, each a round trip to the database); over
all requests, the server's and (with --postgres) PostgreSQL's CPU per request.

Sequential, so each time is the request's own cost without queueing (on an idle machine, about
its CPU time). It answers "what would make the arrival cheaper", which benchmarks/web_load.py
(real HTTP, many participants at once) cannot: there each request's latency is mostly waiting.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import sys
import tempfile
import time
import warnings
from collections import Counter, defaultdict
from pathlib import Path
from urllib.parse import urlencode

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))       # the tests' helpers: a small generated dataset, a study file
warnings.filterwarnings("ignore")
from machine import python_probe_ms, tree_cpu_s  # noqa: E402  (benchmarks/machine.py, beside this file)

STUDY = "cost"
CURRENT = [""]          # the request kind being timed (one request at a time)
CPU: defaultdict = defaultdict(float)           # request kind -> this process's CPU seconds
STATEMENTS: Counter = Counter()                 # request kind -> SQL statements sent
# request kind -> the service call its route makes (module in app/services, function)
SERVICE_OF = {"entry": ("entry", "entry"), "consent": ("entry", "consent"), "instructions": ("entry", "page"),
              "game page": ("entry", "play_page"), "practice": ("game_api", "new_practice"),
              "start": ("game_api", "start"), "goal image": ("game_api", "patch_png"), "move": ("game_api", "move"),
              "scored": ("game_api", "begin_scored"), "session": ("game_api", "session_view")}


class Client:
    """One browser: its cookies, and every request timed into `whole`."""

    def __init__(self, app, whole: defaultdict, count: Counter):
        self.app, self.whole, self.count, self.cookies = app, whole, count, {}

    async def __call__(self, kind: str, method: str, path: str, json_body=None, form=None) -> dict:
        headers = [(b"host", b"bench")]
        if self.cookies:
            headers.append((b"cookie", "; ".join(f"{k}={v}" for k, v in self.cookies.items()).encode()))
        body = b""
        if form is not None:
            body = urlencode(form).encode()
            headers.append((b"content-type", b"application/x-www-form-urlencoded"))
        elif json_body is not None:
            body = json.dumps(json_body).encode()
            headers.append((b"content-type", b"application/json"))
        headers.append((b"content-length", str(len(body)).encode()))
        p, _, q = path.partition("?")
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
                 "scheme": "http", "path": p, "raw_path": p.encode(), "query_string": q.encode(),
                 "headers": headers, "client": ("127.0.0.1", 40000), "server": ("bench", 80)}
        sent = False

        async def receive():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            await asyncio.Event().wait()          # (the client never disconnects)

        out = {"status": 0, "body": b""}

        async def send(msg):
            if msg["type"] == "http.response.start":
                out["status"] = msg["status"]
                for k, v in msg.get("headers", []):
                    if k == b"set-cookie":
                        name, _, value = v.decode().split(";")[0].partition("=")
                        self.cookies[name] = value
            elif msg["type"] == "http.response.body":
                out["body"] += msg.get("body", b"")

        t0, c0 = time.perf_counter(), time.process_time()
        CURRENT[0] = kind
        await self.app(scope, receive, send)
        self.whole[kind] += time.perf_counter() - t0
        CPU[kind] += time.process_time() - c0
        self.count[kind] += 1
        if out["status"] >= 400:
            raise RuntimeError(f"{method} {path}: {out['status']} {out['body'][:200]!r}")
        ctype_json = out["body"][:1] in (b"{", b"[")
        return json.loads(out["body"]) if ctype_json else {}


async def participant(c: Client, i: int, rng: random.Random) -> None:
    who = f"bench-{i:04d}"
    await c("entry", "GET", f"/s/{STUDY}?participant={who}")
    await c("consent", "POST", f"/s/{STUDY}/consent", form={"decision": "accept", "participant": who})
    await c("instructions", "GET", f"/s/{STUDY}/instructions")
    await c("game page", "GET", f"/s/{STUDY}/play")

    async def play(token: str) -> None:
        g = await c("start", "POST", f"/api/games/{token}/start", json_body={})
        await c("goal image", "GET", g["goal_image"])
        while g["status"] == "playing":
            g = await c("move", "POST", f"/api/games/{g['game']}/moves",
                        json_body={"step": g["moves_made"], "action": rng.randrange(8), "reaction_ms": 900})

    await play((await c("practice", "POST", f"/api/s/{STUDY}/practice", json_body={}))["game"])
    r = await c("scored", "POST", f"/api/s/{STUDY}/scored", json_body={})
    while r.get("current"):
        await play(r["current"]["game"])
        r = await c("session", "GET", f"/api/s/{STUDY}/session")
    await c("static file", "GET", "/static/css/app.css")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, default=30)
    ap.add_argument("--games", type=int, default=12, help="scored games per participant")
    ap.add_argument("--warmup", type=int, default=1, help="participants played first and not counted")
    ap.add_argument("--postgres", action="store_true",
                    help="a throwaway PostgreSQL cluster (tests/pgtest.py, as benchmarks/web_load.py) instead of SQLite")
    a = ap.parse_args()

    import importlib
    import threading

    from app.main import create_app
    from app.settings import Settings
    from helpers import build_test_dataset, study_toml

    tmp = Path(tempfile.mkdtemp(prefix="airloc-cost-"))
    ds = build_test_dataset(tmp / "data", sizes=((1520, 1010),) * 6, fractions=(0.34, 0.33, 0.33))
    per = {d: a.games // 4 + (d <= a.games % 4) for d in (1, 2, 3, 4)}
    study = tmp / "cost.toml"
    study.write_text(study_toml(ds.path, STUDY, per_difficulty=per, time_limit_s=600))
    os.environ.setdefault("AIRLOC_RESEARCHER_PASSWORD", "request cost benchmark")
    if a.postgres:
        import pgtest

        url = pgtest.new_postgres_database()
        postmaster = [pgtest.postmaster_pid()]
    else:
        url, postmaster = f"sqlite:///{tmp / 'cost.sqlite'}", []
    app = create_app(Settings(database_url=url, studies=[study]))

    inside: defaultdict = defaultdict(float)
    depth = threading.local()             # only the outermost call counts (play_page calls page)
    for module, name in set(SERVICE_OF.values()):
        mod = importlib.import_module(f"app.services.{module}")
        real = getattr(mod, name)

        def timed(*args, _real=real, _key=(module, name), **kw):
            outer = getattr(depth, "n", 0) == 0
            depth.n = getattr(depth, "n", 0) + 1
            t0 = time.perf_counter()
            try:
                return _real(*args, **kw)
            finally:
                depth.n -= 1
                if outer:
                    inside[_key] += time.perf_counter() - t0
        setattr(mod, name, timed)         # the routes look the function up in its module at request time

    from contextlib import contextmanager

    from app.db import Database

    held: defaultdict = defaultdict(float)
    real_write = Database.write

    @contextmanager
    def write(self):
        t0 = time.perf_counter()
        try:
            with real_write(self) as db:
                yield db
        finally:
            held[CURRENT[0]] += time.perf_counter() - t0
    Database.write = write

    from sqlalchemy import event
    from sqlalchemy.engine import Engine

    @event.listens_for(Engine, "before_cursor_execute")
    def _count(*_args):
        STATEMENTS[CURRENT[0]] += 1

    whole: defaultdict = defaultdict(float)
    count: Counter = Counter()

    async def run() -> None:
        rng = random.Random(0)
        async with app.router.lifespan_context(app):
            for i in range(a.warmup):
                await participant(Client(app, defaultdict(float), Counter()), a.participants + i, rng)
            for d in (inside, held, CPU, STATEMENTS):
                d.clear()
            start.update(t=time.perf_counter(), own=time.process_time(), db=sum(tree_cpu_s(postmaster)))
            for i in range(a.participants):
                await participant(Client(app, whole, count), i, rng)

    probe_before = python_probe_ms()
    start: dict = {}      # when the counted participants began (after the warm-up)
    asyncio.run(run())
    t0 = start["t"]
    own_s, db_s = time.process_time() - start["own"], sum(tree_cpu_s(postmaster)) - start["db"]
    out = {"participants": a.participants, "scored_games": a.games, "wall_s": round(time.perf_counter() - t0, 1),
           "load_average": [round(x, 2) for x in os.getloadavg()], "python": sys.version.split()[0],
           "python_probe_ms": {"before": probe_before, "after": python_probe_ms()},   # (benchmarks/machine.py)
           "database": "postgresql" if a.postgres else "sqlite",
           # CPU per request, all kinds together: this process's, and PostgreSQL's (its cluster's processes)
           "cpu_ms_per_request": {"server": round(1000 * own_s / sum(count.values()), 2),
                                  "database": round(1000 * db_s / sum(count.values()), 2) if a.postgres else None},
           "requests": {}}
    for kind, n in count.items():
        svc = inside[SERVICE_OF[kind]] if kind in SERVICE_OF else 0.0     # (a static file has no service)
        out["requests"][kind] = {"n": n, "mean_ms": round(1000 * whole[kind] / n, 2),
                                 "service_ms": round(1000 * svc / n, 2) if kind in SERVICE_OF else None,
                                 "outside_ms": round(1000 * (whole[kind] - svc) / n, 2),
                                 "write_ms": round(1000 * held[kind] / n, 2),
                                 "cpu_ms": round(1000 * CPU[kind] / n, 2),
                                 "statements": round(STATEMENTS[kind] / n, 2)}
    arrival = ("entry", "consent", "instructions", "game page", "practice", "start", "goal image", "scored")
    out["arrival_ms"] = round(sum(out["requests"][k]["mean_ms"] for k in arrival if k in out["requests"]), 1)
    out["arrival_write_ms"] = round(sum(out["requests"][k]["write_ms"] for k in arrival if k in out["requests"]), 1)
    out["arrival_cpu_ms"] = round(sum(out["requests"][k]["cpu_ms"] for k in arrival if k in out["requests"]), 1)
    out["arrival_statements"] = round(sum(out["requests"][k]["statements"] for k in arrival if k in out["requests"]), 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
