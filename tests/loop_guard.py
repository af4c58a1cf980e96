"""Every test (the fixture is autouse, imported by tests/conftest.py) also checks the rule the
server's concurrency rests on: no database statement runs on the event loop's thread. One that did would stall every request in flight while it
waited for SQLite's write lock, and the holder of that lock may itself need the loop to finish:
the deadlock of issue 13. Handlers that touch the database are plain `def` (run in the
threadpool), and async ones hand their database work to `run_in_threadpool`."""

from __future__ import annotations

import asyncio
import traceback
from pathlib import Path

import pytest
from sqlalchemy import event
from sqlalchemy.engine import Engine

ROOT = str(Path(__file__).resolve().parents[1])


class LoopGuard:
    def __init__(self):
        self.offences: list[str] = []

    def __call__(self, conn, cursor, statement, parameters, context, executemany):
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return          # a worker thread, a command-line tool, the test itself: fine
        if asyncio.current_task() is None:
            return          # a loop in this thread, but no task of it running (Playwright's sync API)
        ours = [f for f in traceback.extract_stack()[:-1]
                if f.filename.startswith(ROOT) and "site-packages" not in f.filename]
        where = "".join(traceback.format_list(ours[-6:]))
        self.offences.append(f"{statement.split()[0] if statement.strip() else statement!r} on the event loop:\n{where}")


@pytest.fixture(autouse=True)
def no_database_call_on_the_event_loop(request):
    guard = LoopGuard()
    event.listen(Engine, "before_cursor_execute", guard)
    try:
        yield guard
    finally:
        event.remove(Engine, "before_cursor_execute", guard)
    if guard.offences and "allow_loop_db" not in request.keywords:
        pytest.fail(f"{len(guard.offences)} database statement(s) ran on the event loop; the first:\n"
                    + guard.offences[0], pytrace=False)
