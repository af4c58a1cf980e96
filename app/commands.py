"""`airloc serve` (the web study) and `airloc study ...` (check and list study definitions).

Researcher tools (open, close, export, report) join the `study` group in issue 5: add a
subparser in `register_study_commands`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from model.paths import PROJECT_ROOT

STUDIES_DIR = PROJECT_ROOT / "studies"


def cmd_serve(a: argparse.Namespace) -> int:
    import uvicorn

    from app.main import create_app
    from app.settings import Settings

    overrides = {k: v for k, v in (("host", a.host), ("port", a.port), ("database_url", a.db)) if v is not None}
    if a.study:
        overrides["studies"] = [Path(p) for p in a.study]
    settings = Settings(**overrides)
    app = create_app(settings)
    for s in app.state.studies.values():
        print(f"study {s.id!r} ({s.definition.title}) on dataset {s.dataset.name!r}: "
              f"{s.n_scored} scored games from {s.definition.split!r}, practice from {s.definition.practice_split!r}")
        print(f"  entry link: http://{settings.host}:{settings.port}/s/{s.id}"
              f"   (Prolific: ...?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}&STUDY_ID={{{{%STUDY_ID%}}}}&SESSION_ID={{{{%SESSION_ID%}}}})")
    print(f"  database: {settings.database_url}")
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=a.log_level)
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
    return 0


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
            print(f"{d.id:<20} {d.title:<40} dataset={d.dataset} split={d.split} games={d.games.n_scored}  ({f})")
        except StudyError as e:
            print(f"{f.stem:<20} INVALID: {str(e).splitlines()[-1].strip()}  ({f})")
    return 0


def cmd_screenshot(a: argparse.Namespace) -> int:
    from app.screenshot import game_screenshot

    out = game_screenshot(Path(a.study), Path(a.out))
    print(f"wrote {out}")
    return 0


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


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the web study (FastAPI under uvicorn)")
    p.add_argument("--study", action="append", metavar="FILE",
                   help="study definition file; repeat for several (default: studies/demo.toml)")
    p.add_argument("--host", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default 8000)")
    p.add_argument("--db", help="database URL (default sqlite:///var/airloc.sqlite)")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.set_defaults(func=cmd_serve)

    st = sub.add_parser("study", help="study definitions: check, list, screenshot")
    ssub = st.add_subparsers(dest="study_cmd", required=True)
    register_study_commands(ssub)
