"""A throwaway PostgreSQL cluster for the tests, and the database URL a web test should use.

`db_url(tmp_path)` is a new SQLite file by default. With AIRLOC_TEST_DATABASE=postgresql it is a
new database in a cluster that this module starts once per test run (`initdb` / `pg_ctl` from
Debian's postgresql, in a temporary folder, on a free 127.0.0.1 port; as the `postgres` user when
the tests run as root, since PostgreSQL refuses to run as root) and stops at exit. Tests that
need PostgreSQL itself call `postgres_url()`, which skips with a reason where it is absent.
"""

from __future__ import annotations

import atexit
import glob
import itertools
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

_cluster: dict | None = None
_names = itertools.count()


def backend() -> str:
    return os.environ.get("AIRLOC_TEST_DATABASE", "sqlite")


def _bindir() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
    if found:
        return Path(found[-1]).parent
    exe = shutil.which("pg_ctl")
    return Path(exe).parent if exe else None


def _as_postgres(cmd: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


def _start() -> dict:
    from app.local_server import free_port

    bindir = _bindir()
    if bindir is None:
        raise RuntimeError("PostgreSQL's initdb/pg_ctl are not installed (Debian: apt-get install postgresql)")
    try:
        import psycopg  # noqa: F401
    except ImportError as e:
        raise RuntimeError("the psycopg driver is not installed (pip install -e '.[postgres]')") from e
    root = Path(tempfile.mkdtemp(prefix="airloc-pg-"))
    data, sock = root / "data", root / "sock"
    sock.mkdir()
    if os.geteuid() == 0:
        shutil.chown(root, "postgres")
        shutil.chown(sock, "postgres")
        os.chmod(root, 0o755)
    port = free_port()
    log = root / "log"
    subprocess.run(_as_postgres([str(bindir / "initdb"), "-D", str(data), "-U", "airloc", "-A", "trust",
                                 "-E", "UTF8", "--no-sync", "--locale=C"]), check=True, capture_output=True)
    opts = f"-p {port} -k {sock} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=300"
    subprocess.run(_as_postgres([str(bindir / "pg_ctl"), "-D", str(data), "-o", opts, "-l", str(log), "-w",
                                 "start"]), check=True, capture_output=True)
    cluster = {"root": root, "data": data, "port": port, "bindir": bindir}
    atexit.register(_stop, cluster)
    return cluster


def _stop(cluster: dict) -> None:
    subprocess.run(_as_postgres([str(cluster["bindir"] / "pg_ctl"), "-D", str(cluster["data"]), "-m", "immediate",
                                 "stop"]), capture_output=True)
    shutil.rmtree(cluster["root"], ignore_errors=True)


def new_postgres_database() -> str:
    """A new, empty database in the test cluster (started on first use); its SQLAlchemy URL."""
    global _cluster
    if _cluster is None:
        _cluster = _start()
    import psycopg

    name = f"t{os.getpid()}_{next(_names)}"
    with psycopg.connect(f"host=127.0.0.1 port={_cluster['port']} user=airloc dbname=postgres",
                         autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"postgresql+psycopg://airloc@127.0.0.1:{_cluster['port']}/{name}"


def postmaster_pid() -> int:
    """The test cluster's server process (its children serve the connections): for CPU accounting."""
    return int((_cluster["data"] / "postmaster.pid").read_text().split()[0])


def postgres_url() -> str:
    """A new PostgreSQL database, or skip the test with the reason PostgreSQL is not available."""
    try:
        return new_postgres_database()
    except (RuntimeError, subprocess.CalledProcessError) as e:
        detail = e.stderr.decode()[-300:] if isinstance(e, subprocess.CalledProcessError) and e.stderr else str(e)
        pytest.skip(f"PostgreSQL is not available here: {detail}")


_by_place: dict[str, str] = {}


def db_url(tmp_path: Path, name: str = "db.sqlite") -> str:
    """The database a web test runs on: SQLite, or PostgreSQL with AIRLOC_TEST_DATABASE=postgresql
    (the same database again for the same folder and name, as a SQLite file would be)."""
    if backend() == "postgresql":
        key = f"{tmp_path}/{name}"
        if key not in _by_place:
            _by_place[key] = new_postgres_database()
        return _by_place[key]
    return f"sqlite:///{tmp_path}/{name}"
