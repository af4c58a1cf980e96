"""Assignment of scored games: no overlap while unplayed games remain, balance after that,
the difficulty mix, a shuffled order, released slots reused, and no race between joins."""

from __future__ import annotations

import threading
from collections import Counter

import pytest
from sqlalchemy import select

from app import models as m
from app.db import make_engine, session_factory
from app.schema import init_schema
from app.services import assignment, games, presence, progress, researcher
from app.services import participants as pp
from app.services.studies import open_study, register
from app.studies import parse_study
from helpers import FakeClock, build_test_dataset, study_toml

MIX = {1: 2, 2: 2, 3: 2, 4: 2}     # 8 scored games from a list of 6 per difficulty


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # two 3x2-area source images: 6 areas (24 games) for training, 6 for testing
    return build_test_dataset(tmp_path_factory.mktemp("data"), sizes=((1520, 1010), (1520, 1010)),
                              fractions=(0.5, 0.0, 0.5))


def registered(dataset, url: str):
    """The study (MIX) registered in a new database at `url`: study, sessions, clock, engine."""
    study = open_study(parse_study(study_toml(dataset.path, per_difficulty=MIX), "s.toml"))
    engine = make_engine(url)
    init_schema(engine)
    sessions = session_factory(engine)
    clock = FakeClock()
    with sessions() as db:
        register(db, study, clock())
        db.commit()
    return study, sessions, clock, engine


@pytest.fixture
def env(dataset, tmp_path):
    return registered(dataset, f"sqlite:///{tmp_path}/db.sqlite")[:3]


def join_and_assign(study, sessions, clock, name: str) -> list[str]:
    with sessions() as db:
        p, _, _ = pp.consent(db, study, pp.Identity(name, "param"), clock())
        progress.begin_scored(db, study, p, clock())
        db.commit()
        return [x.game_key for x in sorted(p.plays, key=lambda x: x.ordinal) if not x.practice]


def test_no_overlap_while_unplayed_games_remain_then_balanced(env):
    study, sessions, clock = env
    assert {d: len(p) for d, p in study.scored_pool.items()} == {1: 6, 2: 6, 3: 6, 4: 6}
    sets = [join_and_assign(study, sessions, clock, f"p{i}") for i in range(3)]
    for keys in sets:
        assert len(keys) == 8 and len(set(keys)) == 8
        assert Counter(study.by_key[k].difficulty for k in keys) == Counter(MIX)
        assert len({study.by_key[k].area_id for k in keys}) >= 4      # spread over areas
    everything = [k for keys in sets for k in keys]
    assert len(set(everything[:16])) == 16          # p0 and p1 share nothing
    # p2 needs 2 per difficulty, 2 unplayed remain per difficulty: still no overlap
    assert len(set(everything)) == 24
    # from now on every game is taken: loads stay within one of each other
    for i in range(3, 6):
        join_and_assign(study, sessions, clock, f"p{i}")
        with sessions() as db:
            load = assignment.loads(db, study.id)
        counts = [load[g.key] for pool in study.scored_pool.values() for g in pool]
        assert max(counts) - min(counts) <= 1, counts


def test_order_is_shuffled(env):
    study, sessions, clock = env
    orders = {tuple(study.by_key[k].difficulty for k in join_and_assign(study, sessions, clock, f"p{i}"))
              for i in range(6)}
    assert len(orders) > 1       # 8!/(2!^4) = 2520 orders: six identical ones would be no shuffle


def test_released_slots_go_to_the_next_participant(env):
    study, sessions, clock = env
    first = join_and_assign(study, sessions, clock, "gone")
    join_and_assign(study, sessions, clock, "stays1")
    join_and_assign(study, sessions, clock, "stays2")     # all 24 games are now taken once
    clock.advance(29 * 60)
    with sessions() as db:      # these two are seen again in time
        for name in ("stays1", "stays2"):
            presence.touch(db, study, pp.by_external_id(db, study.id, name), clock())
        db.commit()
    clock.advance(2 * 60)       # "gone" has not been seen for 31 minutes
    fourth = join_and_assign(study, sessions, clock, "fourth")
    assert set(fourth) == set(first)          # the released games are the only unplayed ones
    with sessions() as db:
        gone = pp.by_external_id(db, study.id, "gone")
        assert gone.state == m.TIMED_OUT and {x.status for x in gone.plays} == {m.RELEASED}
        assert {pp.by_external_id(db, study.id, n).state for n in ("stays1", "stays2")} == {m.PLAYING}


def test_withdrawn_participants_games_count_as_unplayed(env):
    study, sessions, clock = env
    first = join_and_assign(study, sessions, clock, "w")
    join_and_assign(study, sessions, clock, "a")
    join_and_assign(study, sessions, clock, "b")
    with sessions() as db:
        games.withdraw(db, pp.by_external_id(db, study.id, "w"), clock())
        db.commit()
    assert set(join_and_assign(study, sessions, clock, "next")) == set(first)


def test_concurrent_joins_do_not_take_the_same_game(env):
    study, sessions, clock = env
    results, errors = {}, []

    def worker(i):
        try:
            results[i] = join_and_assign(study, sessions, clock, f"c{i}")
        except Exception as e:   # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    keys = [k for r in results.values() for k in r]
    assert len(keys) == 24 and len(set(keys)) == 24


def test_the_study_row_is_locked_once_per_transaction(tmp_path):
    """On PostgreSQL `lock_study` runs its SELECT ... FOR NO KEY UPDATE once per transaction however
    often it is called (an assignment's recount of released games, then the assignment), and
    again in the session's next transaction."""
    from sqlalchemy import event

    from pgtest import postgres_url
    engine = make_engine(postgres_url())
    init_schema(engine)
    locks = []
    event.listen(engine, "before_cursor_execute",
                 lambda conn, cur, stmt, *a: locks.append(stmt) if "FOR NO KEY UPDATE" in stmt else None)
    with session_factory(engine)() as db:
        for _ in range(3):
            assignment.lock_study(db, "s")
        assert len(locks) == 1
        db.commit()
        assignment.lock_study(db, "s")
        assignment.lock_study(db, "t")
        assert len(locks) == 3
        db.rollback()
    engine.dispose()


def test_the_study_lock_excludes_assignments_not_inserts_naming_the_study(dataset, tmp_path):
    """While one assignment holds its study's row (PostgreSQL), a participant can still consent
    and an event naming the study can still be stored (their foreign keys' KEY SHARE locks do
    not wait for FOR NO KEY UPDATE); a second assignment's lock waits (here: times out)."""
    from sqlalchemy import text
    from sqlalchemy.exc import OperationalError

    from pgtest import postgres_url
    study, sessions, clock, engine = registered(dataset, postgres_url())
    with sessions() as holder, sessions() as other:
        assignment.lock_study(holder, study.id)
        other.execute(text("SET LOCAL lock_timeout = '2s'"))
        p, _, _ = pp.consent(other, study, pp.Identity("joining", "param"), clock())    # a participant row
        pp.log(other, p, "page_shown", clock())                                          # an event row
        other.commit()
        other.execute(text("SET LOCAL lock_timeout = '200ms'"))
        with pytest.raises(OperationalError, match="lock timeout"):
            assignment.lock_study(other, study.id)
        other.rollback()
        holder.rollback()
    with sessions() as db:
        assert db.scalar(select(m.Participant.external_id)) == "joining"
    engine.dispose()


def kept_is_counted(study, sessions) -> Counter:
    """The loads kept in game_loads are the ones counted from the plays (zeros aside)."""
    with sessions() as db:
        kept = +assignment.loads(db, study.id)
        assert kept == +assignment.counted(db, study.id)
    return kept


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_the_kept_loads_follow_every_change_that_frees_or_takes_a_game(dataset, tmp_path, backend):
    from pgtest import postgres_url
    url = f"sqlite:///{tmp_path}/db.sqlite" if backend == "sqlite" else postgres_url()
    study, sessions, clock, engine = registered(dataset, url)
    for name in ("quits", "withdrawn", "deleted", "leaves", "stays"):
        join_and_assign(study, sessions, clock, name)
    assert sum(kept_is_counted(study, sessions).values()) == 5 * 8
    with sessions() as db:
        p, _, _ = pp.consent(db, study, pp.Identity("pilot", "param"), clock(), pilot=True)
        progress.begin_scored(db, study, p, clock())
        db.commit()
    assert sum(kept_is_counted(study, sessions).values()) == 5 * 8       # a pilot run takes nothing
    with sessions() as db:
        games.withdraw(db, pp.by_external_id(db, study.id, "quits"), clock(), study)
        researcher.withdraw(db, pp.by_external_id(db, study.id, "withdrawn"), clock(), study)
        researcher.delete_participant(db, pp.by_external_id(db, study.id, "deleted"), clock())
        db.commit()
    assert sum(kept_is_counted(study, sessions).values()) == 2 * 8
    clock.advance(20 * 60)
    with sessions() as db:
        presence.touch(db, study, pp.by_external_id(db, study.id, "stays"), clock(), force=True)
        db.commit()
    clock.advance(11 * 60)           # "leaves" unseen for 31 minutes: released by the next arrival
    join_and_assign(study, sessions, clock, "arrives")
    assert sum(kept_is_counted(study, sessions).values()) == 2 * 8
    with sessions() as db:           # back: given games again for the released slots
        presence.touch(db, study, pp.by_external_id(db, study.id, "leaves"), clock())
        db.commit()
    assert sum(kept_is_counted(study, sessions).values()) == 3 * 8
    engine.dispose()


def test_an_assignment_never_waits_for_a_participant_another_request_holds(dataset, tmp_path):
    """PostgreSQL: an assignment releases abandoned slots under the study's lock, but skips a
    participant (or play) whose row another transaction holds - a request of theirs in flight -
    instead of waiting for it while every other assignment of the study waits for the lock."""
    from sqlalchemy import text

    from pgtest import postgres_url
    study, sessions, clock, engine = registered(dataset, postgres_url())
    join_and_assign(study, sessions, clock, "away")
    clock.advance(31 * 60)
    with sessions() as busy, sessions() as db:
        away = busy.scalar(select(m.Participant).where(m.Participant.external_id == "away")
                           .with_for_update(key_share=True))       # e.g. their game starting
        db.execute(text("SET LOCAL lock_timeout = '2s'"))
        p, _, _ = pp.consent(db, study, pp.Identity("arrives", "param"), clock())
        progress.begin_scored(db, study, p, clock())
        db.commit()
        assert away.state == m.PLAYING
        busy.rollback()
    with sessions() as db:
        assert pp.by_external_id(db, study.id, "away").state == m.PLAYING    # skipped, not timed out
    join_and_assign(study, sessions, clock, "later")                          # now it is released
    with sessions() as db:
        assert pp.by_external_id(db, study.id, "away").state == m.TIMED_OUT
    kept_is_counted(study, sessions)
    engine.dispose()
