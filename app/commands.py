"""`airloc serve` (the web study), `airloc worker` (plays the agents' queued games),
`airloc study ...`: check and list study definitions, open or close a study, export its data,
report humans against agents, set the researcher's password; and `airloc db upgrade|current`:
the database's schema (app/schema.py). The commands that read a study's data take `--db`
(default: the server's setting, AIRLOC_DATABASE_URL) and a study given by id (as stored there)
or by its definition file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from model.paths import PROJECT_ROOT

STUDIES_DIR = PROJECT_ROOT / "studies"


def server_options(settings) -> dict:
    """uvicorn's options that follow from the settings. Forwarded headers are believed only from
    the proxies named in AIRLOC_TRUSTED_PROXIES (none by default): a client cannot choose the
    address the login throttle sees. A stuck request cannot keep SIGTERM from stopping it."""
    trusted = [x.strip() for x in settings.trusted_proxies.split(",") if x.strip()]
    return {"proxy_headers": bool(trusted), "forwarded_allow_ips": trusted or None,
            "timeout_graceful_shutdown": 10, "h11_max_incomplete_event_size": settings.max_header_bytes,
            "server_header": False}


def cmd_serve(a: argparse.Namespace) -> int:
    import json
    import os

    import uvicorn

    from app.main import create_app, prepare, settle_heap
    from app.settings import Settings

    overrides = {k: v for k, v in (("host", a.host), ("port", a.port), ("database_url", a.db)) if v is not None}
    if a.study:
        overrides["studies"] = [Path(p) for p in a.study]
    settings = Settings(**overrides)
    if settings.agent_threads == 0 and a.agent_threads:
        settings = settings.model_copy(update={"agent_threads": a.agent_threads})
    if a.no_agent_thread:
        settings = settings.model_copy(update={"agent_thread": False})
    if a.workers > 1:
        # Each worker process builds its own app from the environment; the schema, the studies'
        # rows and the researcher's password are set up once here, before they start.
        studies = prepare(settings)
        os.environ.update({"AIRLOC_DATABASE_URL": settings.database_url, "AIRLOC_HOST": settings.host,
                           "AIRLOC_PORT": str(settings.port), "AIRLOC_AGENT_THREADS": str(settings.agent_threads),
                           "AIRLOC_AGENT_DEVICE": settings.agent_device,
                           "AIRLOC_AGENT_THREAD": "1" if settings.agent_thread else "0",
                           "AIRLOC_STUDIES": json.dumps([str(p) for p in settings.studies])})
    else:
        app = create_app(settings)
        settle_heap()
        studies = app.state.studies
    for s in studies.values():
        print(f"study {s.id!r} ({s.definition.title}) on dataset {s.dataset.name!r}: "
              f"{s.n_scored} scored games from {s.definition.split!r}, practice from {s.definition.practice_split!r}")
        print(f"  entry link: http://{settings.host}:{settings.port}/s/{s.id}"
              f"   (Prolific: ...?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}&STUDY_ID={{{{%STUDY_ID%}}}}&SESSION_ID={{{{%SESSION_ID%}}}})")
    print(f"  researcher area: http://{settings.host}:{settings.port}/researcher (user {settings.researcher_user!r})")
    print(f"  database: {settings.database_url}" + (f"  ({a.workers} worker processes)" if a.workers > 1 else ""))
    print("  agents' games: played by " + ("a thread of " + ("each web worker" if a.workers > 1 else "this process")
                                           if settings.agent_thread else
                                           f"`airloc worker --db {settings.database_url}` (not by this server)"))
    opts = server_options(settings)
    if a.workers > 1:
        # uvicorn restarts a worker that does not answer its health check within this time, and a
        # new one must start within it too: at uvicorn's 5 s a worker busy with a launch (or its
        # replacement, still importing on a loaded machine) was killed again and again and the
        # server stopped answering (400 participants, 2 workers, 2 cores; docs/study.md "Load").
        uvicorn.run("app.main:app_from_environment", factory=True, workers=a.workers, host=settings.host,
                    port=settings.port, log_level=a.log_level, timeout_worker_healthcheck=60, **opts)
    else:
        uvicorn.run(app, host=settings.host, port=settings.port, log_level=a.log_level, **opts)
    return 0


def cmd_worker(a: argparse.Namespace) -> int:
    """Play queued agent jobs until SIGTERM or Ctrl-C (then finish or give back the current game)."""
    import logging
    import signal
    import threading

    from app.worker import HEARTBEAT_S, STALE_AFTER_S, Worker

    # (agents are placed on AIRLOC_AGENT_DEVICE by model.agents.registry: cpu unless set)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    sessions, url = _sessions(a.db)
    worker = Worker(sessions, torch_threads=a.threads,
                    heartbeat_s=HEARTBEAT_S if a.heartbeat is None else a.heartbeat,
                    stale_after_s=STALE_AFTER_S if a.stale_after is None else a.stale_after)
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    print(f"agent worker {worker.id} on {url}: playing queued agent games (SIGTERM or Ctrl-C stops it)", flush=True)
    try:
        worker.start()
        while not stop.wait(0.5):
            if not worker.alive:
                raise RuntimeError("the agent worker's loop stopped")
    finally:
        worker.stop(grace_s=a.grace)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sessions.dispose()
    print(f"agent worker {worker.id} stopped ({worker.played} games played)", flush=True)
    return 0


def cmd_check(a: argparse.Namespace) -> int:
    from app.services.studies import open_study
    from app.studies import load_study

    for path in a.files:
        s = open_study(load_study(path))
        g = s.definition.games
        pool = ", ".join(f"d{d}: {n} of {len(s.scored_pool[d])}" for d, n in g.per_difficulty.items())
        print(f"{path}: ok - study {s.id!r}, dataset {s.dataset.name!r} ({s.dataset.hash[:12]}), "
              f"{g.n_scored} scored games from {s.definition.split!r} ({pool}), "
              f"{len(s.practice_pool)} practice games from {s.definition.practice_split!r}, "
              f"T={g.max_moves}, {g.time_limit_s:g} s")
        on = study_options(s.definition)
        if on:
            print(f"  options: {'; '.join(on)}")
        for ag in s.agents:
            ck = ag.identity["checkpoint"]
            print(f"  agent {ag.name!r}: {ag.spec.text}" + (f" (sha256 {ag.identity['checkpoint_sha256'][:12]})" if ck else ""))
    return 0


def study_options(d) -> list[str]:
    """The study options (issue 12) a definition turns on, in words (all are off by default)."""
    on = []
    if d.completion.auto_redirect:
        on.append(f"automatic redirect to the completion URL after {d.completion.redirect_delay_s} s")
    dv = d.device
    if dv.has_rules:
        rules = [f"window at least {dv.min_width or 'any'} x {dv.min_height or 'any'} px"] \
            if dv.min_width or dv.min_height else []
        rules += [] if dv.touch else ["no touch-only devices"]
        on.append("device rules: " + ", ".join(rules))
    if not dv.record:
        on.append("device report only to check the rules")
    q = d.questionnaire
    if q.enabled:
        from app.studies import QUESTION_IDS

        on.append("questionnaire: " + ", ".join(f"{k} ({getattr(q, k)})" for k in QUESTION_IDS
                                                 if getattr(q, k) != "off"))
    if d.comprehension.enabled:
        n = len(d.comprehension.questions)
        on.append(f"comprehension check: {n} question{'s' * (n != 1)}")
    if not d.games.store_practice:
        on.append("practice games not stored")
    return on


def cmd_list(a: argparse.Namespace) -> int:
    from app.studies import StudyError, load_study

    folder = Path(a.dir)
    files = sorted(folder.glob("*.toml"))
    if not files:
        print(f"no study definitions in {folder}")
        return 0
    for f in files:
        try:
            d = load_study(f)
            print(f"{d.id:<20} {d.title:<40} dataset={d.dataset} split={d.split} games={d.games.n_scored} "
                  f"agents={len(d.agents.compare)}  ({f})")
        except StudyError as e:
            print(f"{f.stem:<20} INVALID: {str(e).splitlines()[-1].strip()}  ({f})")
    return 0


def cmd_screenshot(a: argparse.Namespace) -> int:
    from app.screenshot import game_screenshot

    out = game_screenshot(Path(a.study), Path(a.out))
    print(f"wrote {out}")
    return 0


# -- researcher tools on a study's database ----------------------------------------------------------

def _existing_url(url: str | None) -> str:
    """The database URL (default: the server's setting); a SQLite file must exist already."""
    from sqlalchemy.engine import make_url

    from app.settings import Settings

    url = url or Settings().database_url
    u = make_url(url)
    if u.get_backend_name() == "sqlite" and u.database not in (None, "", ":memory:") and not Path(u.database).is_file():
        raise FileNotFoundError(f"no database at {u.database} (give the server's database with --db, or set "
                                f"AIRLOC_DATABASE_URL; `airloc serve` creates a new one)")
    return url


def _sessions(url: str | None):
    """Sessions on an existing database (migrated to the current schema)."""
    from app.db import Database
    from app.schema import init_schema

    url = _existing_url(url)
    database = Database(url, pool_size=4)
    init_schema(database.engine)
    return database, url


def _load(study: str, sessions, url: str):
    """The study named by id (its definition as the database holds it) or by a definition file."""
    from sqlalchemy import select

    from app import models as m
    from app.services.studies import open_study
    from app.studies import StudyDefinition, StudyError, load_study

    p = Path(study)
    with sessions() as db:
        if p.suffix == ".toml" or p.is_file():
            defn = load_study(p)
        else:
            row = db.get(m.Study, study)
            if row is None:
                known = ", ".join(db.scalars(select(m.Study.id))) or "none"
                raise StudyError(f"no study {study!r} in {url} (studies there: {known}); give its id or its file")
            defn = StudyDefinition.model_validate({**row.definition, "source": f"study {study!r} in {url}"})
        if db.get(m.Study, defn.id) is None:
            raise StudyError(f"study {defn.id!r} has no data in {url}: it is recorded when `airloc serve` first "
                             f"serves it")
    return open_study(defn)


def _now():
    from datetime import datetime, timezone

    return datetime.now(timezone.utc)


def cmd_open_close(a: argparse.Namespace) -> int:
    from app.services import researcher as rs

    from app.studies import load_study

    sessions, url = _sessions(a.db)
    sid = load_study(a.study).id if a.study.endswith(".toml") or Path(a.study).is_file() else a.study
    with sessions() as db:
        rs.set_open(db, sid, a.study_cmd == "open", _now())
        db.commit()
    print(f"study {sid!r} is {'open to new participants' if a.study_cmd == 'open' else 'closed to new participants (those who joined can finish)'} ({url})")
    return 0


def cmd_export(a: argparse.Namespace) -> int:
    from app.services import exports as ex
    from model.paths import runs_dir

    sessions, url = _sessions(a.db)
    st = _load(a.study, sessions, url)
    opts = ex.ExportOptions(include_practice=a.include_practice, include_withdrawn=a.include_withdrawn,
                            participants=a.participants, include_pilot=a.include_pilot)
    with sessions() as db:
        files = ex.csv_files(db, st, opts, _now())
    out = Path(a.out) if a.out else runs_dir() / "study" / st.id / "export"
    ex.write_folder(files, out, overwrite=a.overwrite)
    print(opts.selection.describe())
    for name, text in files.items():
        if name.endswith(".csv"):
            print(f"{out / name}: {text.count(chr(10)) - 1} rows")
    return 0


def cmd_report(a: argparse.Namespace) -> int:
    import json

    from app.services import agent_games as ar
    from app.services import statistics as stats
    from model.io import atomic_write_text
    from model.paths import runs_dir

    sessions, url = _sessions(a.db)
    st = _load(a.study, sessions, url)
    with sessions() as db:
        ar.register_agents(db, st, _now())
        db.commit()
    if not a.no_run:
        n = ar.run_missing(sessions, _now, st, progress=not a.quiet)
        if not a.quiet:
            print(f"agents played {n} missing games")
    from app.services.population import Selection

    sel = Selection(a.participants, include_pilot=a.include_pilot)
    with sessions() as db:
        rep = stats.report(stats.load(db, st, sel, _now(), include_abandoned=a.include_abandoned),
                           a.resamples, a.seed, _now())
    out = Path(a.out) if a.out else runs_dir() / "study" / st.id / "report"
    md = stats.markdown(rep)
    atomic_write_text(out / "report.json", json.dumps(rep, indent=1) + "\n")
    atomic_write_text(out / "report.md", md)
    figs = stats.figures(rep, out)
    print(md)
    print(f"wrote {out / 'report.json'}, {out / 'report.md'}" + "".join(f", {p}" for p in figs.values()))
    return 0


def cmd_password(a: argparse.Namespace) -> int:
    import os

    from app.services import researcher_auth as auth
    from app.settings import Settings

    sessions, url = _sessions(a.db)
    user = a.user or Settings().researcher_user
    with sessions() as db:
        password = auth.reset_password(db, user, _now())
        db.commit()
    print(f"researcher {user!r}: new password {password!r} (shown once; only its hash is stored in {url}; "
          f"every researcher session was ended)")
    if os.environ.get("AIRLOC_RESEARCHER_PASSWORD"):
        print("note: AIRLOC_RESEARCHER_PASSWORD is set, and the server uses it instead of the stored password")
    return 0


# -- the database's schema (app/schema.py: Alembic revisions) ----------------------------------------

def _shown(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def cmd_db_current(a: argparse.Namespace) -> int:
    from app.db import READ, make_engine
    from app.schema import describe, inspect_version

    url = _existing_url(a.db)
    engine = make_engine(url, READ, pool_size=1)
    try:
        with engine.connect() as conn:
            found = inspect_version(conn)
    finally:
        engine.dispose()
    print(f"{_shown(url)}: {describe(found)}")
    return 0


def cmd_db_upgrade(a: argparse.Namespace) -> int:
    from app.db import make_engine
    from app.schema import SCHEMA_VERSION, init_schema, inspect_version, revision

    url = _existing_url(a.db)
    engine = make_engine(url, pool_size=1)
    try:
        with engine.connect() as conn:
            found = inspect_version(conn)
        before = init_schema(engine)          # a SchemaError: one line (app/cli.py)
    finally:
        engine.dispose()
    head = f"schema version {SCHEMA_VERSION} ({revision(SCHEMA_VERSION)})"
    if before == SCHEMA_VERSION:
        print(f"{_shown(url)}: at {head} already; nothing to do")
    elif before == 0:
        print(f"{_shown(url)}: was empty; created {head}")
    else:
        old = " (from before Alembic; its schema_version table is dropped)" if found.revision is None else ""
        print(f"{_shown(url)}: upgraded schema version {before}{old} to {head}")
    return 0


def register_db_commands(sub: argparse._SubParsersAction) -> None:
    up = sub.add_parser("upgrade", help="upgrade the database's schema to this code's (back it up first: "
                                        "docs/deploy.md); `airloc serve` does it on start too")
    _db_arg(up)
    up.set_defaults(func=cmd_db_upgrade)
    cur = sub.add_parser("current", help="the database's schema version, and what `airloc db upgrade` would do")
    _db_arg(cur)
    cur.set_defaults(func=cmd_db_current)


def _db_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--db", help="database URL (default: AIRLOC_DATABASE_URL or sqlite:///var/airloc.sqlite)")


def _selection_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--participants", choices=["completed", "all"], default="completed",
                   help="completed participants only (default), or all who have not withdrawn")
    p.add_argument("--include-pilot", action="store_true", help="keep pilot runs (flagged `pilot`)")


def register_study_commands(sub: argparse._SubParsersAction) -> None:
    chk = sub.add_parser("check", help="validate study definition files against their datasets")
    chk.add_argument("files", nargs="+", help="study definition files (TOML)")
    chk.set_defaults(func=cmd_check)

    ls = sub.add_parser("list", help="list the study definitions in a folder")
    ls.add_argument("--dir", default=str(STUDIES_DIR), help=f"folder of study files (default {STUDIES_DIR})")
    ls.set_defaults(func=cmd_list)

    sh = sub.add_parser("screenshot", help="retake the game-screen picture shown on the instructions page")
    sh.add_argument("--study", default=str(STUDIES_DIR / "demo.toml"), help="study to play (default: the demo)")
    sh.add_argument("--out", default=str(PROJECT_ROOT / "static" / "img" / "game-screen.png"))
    sh.set_defaults(func=cmd_screenshot)

    for name, what in (("open", "let new participants join a study"),
                       ("close", "take no new participants (those who joined can finish)")):
        oc = sub.add_parser(name, help=what)
        oc.add_argument("study", help="study id, or its definition file")
        _db_arg(oc)
        oc.set_defaults(func=cmd_open_close)

    ex = sub.add_parser("export", help="CSV of moves, games, participants and a data dictionary")
    ex.add_argument("study", help="study id (as stored in the database), or its definition file")
    _db_arg(ex)
    ex.add_argument("--out", help="output folder (default runs/study/<id>/export)")
    ex.add_argument("--include-practice", action="store_true", help="keep practice games (flagged in `practice`)")
    ex.add_argument("--include-withdrawn", action="store_true", help="keep withdrawn participants")
    _selection_args(ex)
    ex.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    ex.set_defaults(func=cmd_export)

    rp = sub.add_parser("report", help="humans against every agent on the same games: tables, tests, figures")
    rp.add_argument("study", help="study id (as stored in the database), or its definition file")
    _db_arg(rp)
    rp.add_argument("--out", help="output folder (default runs/study/<id>/report)")
    rp.add_argument("--no-run", action="store_true", help="do not play the agents' missing games first")
    rp.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples of participants (default 2000)")
    rp.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    rp.add_argument("--quiet", action="store_true", help="no progress bar")
    _selection_args(rp)
    rp.add_argument("--include-abandoned", action="store_true",
                    help="count abandoned games (left mid-game) as failures (default: left out of every rate)")
    rp.set_defaults(func=cmd_report)

    pw = sub.add_parser("password", help="set a new random researcher password (printed once) and end all sessions")
    _db_arg(pw)
    pw.add_argument("--user", help="user name (default: AIRLOC_RESEARCHER_USER or 'researcher')")
    pw.set_defaults(func=cmd_password)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the web study (FastAPI under uvicorn)")
    p.add_argument("--study", action="append", metavar="FILE",
                   help="study definition file; repeat for several (default: studies/demo.toml)")
    p.add_argument("--host", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default 8000)")
    p.add_argument("--db", help="database URL (default sqlite:///var/airloc.sqlite)")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.add_argument("--workers", type=int, default=1,
                   help="web worker processes (default 1; several need PostgreSQL or share one SQLite file)")
    p.add_argument("--agent-threads", type=int, default=1,
                   help="torch threads for the agents' worker (default 1: the web requests keep a core)")
    p.add_argument("--no-agent-thread", action="store_true",
                   help="do not play the agents' queued games in this server: `airloc worker` does")
    p.set_defaults(func=cmd_serve)

    w = sub.add_parser("worker", help="play the agents' queued games (for `airloc serve --no-agent-thread`)")
    _db_arg(w)
    w.add_argument("--threads", type=int, default=1, help="torch threads for the agents (default 1)")
    w.add_argument("--heartbeat", type=float, default=None, metavar="S",
                   help="seconds between the heartbeats of a game being played (default 10)")
    w.add_argument("--stale-after", type=float, default=None, metavar="S",
                   help="a game whose worker sent no heartbeat for this long goes back to the queue (default "
                        "60; keep it the same for every worker, and well above every worker's --heartbeat)")
    w.add_argument("--grace", type=float, default=10.0, metavar="S",
                   help="on SIGTERM, wait this long for the game being played (default 10), then give it back")
    w.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    w.set_defaults(func=cmd_worker)

    st = sub.add_parser("study", help="studies: check, list, open, close, export, report, password, screenshot")
    ssub = st.add_subparsers(dest="study_cmd", required=True)
    register_study_commands(ssub)

    d = sub.add_parser("db", help="the study database's schema: upgrade, current")
    dsub = d.add_subparsers(dest="db_cmd", required=True)
    register_db_commands(dsub)
