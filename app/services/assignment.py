"""Which games a participant plays.

Scored games: the study's difficulty mix taken from the study split's fixed evaluation list.
Each game's load is the number of participants holding it (played, playing or assigned; a
withdrawn participant's games, a pilot run's and released slots do not count). A participant
gets, per difficulty, the games of least load, so participants do not overlap while unplayed
games remain and games stay balanced after that; ties go to areas the participant has not seen
yet, then at random. The order of play is shuffled. Slots of participants unseen for the study's
release time are released back to the pool (`release_abandoned`).

The loads are kept in `game_loads` (one row per study and game): an assignment reads the rows
and adds its own, and whatever frees a game (a release, a withdrawal, a deletion) counts that
game's holders again from the plays (`recount`, by `counted`, the rule above). Only a
transaction holding the study's lock writes them.

The study's lock. On SQLite every write transaction is already one at a time (app/db.py). On
PostgreSQL `lock_study` locks the study's row (`SELECT ... FOR NO KEY UPDATE`) until the
transaction ends: assignments and recounts of one study run one at a time across every worker
and machine, so two participants joining at once cannot both take the same game, while moves
and everything else go on in parallel. The lock is taken as late as possible - after the
participant's own changes, before the loads are read - and held for a few statements: with 400
arrivals in 10 s the assignments of a study queue for it. Whoever holds it never waits for
another row (`release_abandoned` skips the rows others have locked; `game_loads` is written only
under the lock), so it cannot be part of a deadlock however the other rows were taken.

NO KEY UPDATE, not UPDATE: every insert of a row that names the study (a participant, a play,
an event such as a game's start) takes a KEY SHARE lock on the study's row for its foreign key,
which FOR UPDATE blocks and FOR NO KEY UPDATE does not. With FOR UPDATE each consent, practice
game and game start of the whole study waited behind the queue of assignments during a launch
(400 arrivals: start p99 0.7 s); two assignments still exclude each other.
"""

from __future__ import annotations

import random
import secrets
from collections import Counter
from datetime import datetime

from sqlalchemy import bindparam, func, insert, select, update
from sqlalchemy.orm import Session

from app import models as m
from app.services import participants as pp
from app.services.studies import LoadedStudy
from model.records import GameSpec

_rng = random.SystemRandom()


def play_row(p: m.Participant, game: GameSpec, study: LoadedStudy, practice: bool, ordinal: int,
             now: datetime) -> dict:
    """The columns of a new play of `game` by `p`."""
    return dict(token=secrets.token_urlsafe(18), study_id=study.id, game_key=game.key,
                actor=p.external_id, actor_kind=m.HUMAN, participant_id=p.id, practice=practice,
                ordinal=ordinal, status=m.ASSIGNED, time_limit_s=study.definition.games.time_limit_s,
                created_at=now, n_moves=0)


def new_play(p: m.Participant, game: GameSpec, study: LoadedStudy, practice: bool, ordinal: int,
             now: datetime) -> m.Play:
    return m.Play(**play_row(p, game, study, practice, ordinal, now))


LOADS = m.GameLoad.__table__
L = LOADS.c
_SET_LOAD = update(LOADS).where(L.study_id == bindparam("b_study"), L.game_key == bindparam("b_key"))


def loads(db: Session, study_id: str) -> Counter:
    """Each scored game's holders, as kept (a game no participant ever held has no row)."""
    return Counter(dict(db.connection().execute(select(L.game_key, L.holders).where(L.study_id == study_id)).all()))


def counted(db: Session, study_id: str, keys=None) -> Counter:
    """The holders of each game (of `keys`, else all) counted from the plays: the rule itself."""
    q = (select(m.Play.game_key, func.count())
         .join(m.Participant, m.Play.participant_id == m.Participant.id)
         .where(m.Play.study_id == study_id, m.Play.practice.is_(False), m.Play.actor_kind == m.HUMAN,
                m.Play.status != m.RELEASED, m.Participant.state != m.WITHDRAWN,
                m.Participant.pilot.is_(False))     # a pilot run does not use up the study's games
         .group_by(m.Play.game_key))
    if keys is not None:
        q = q.where(m.Play.game_key.in_(list(keys)))
    return Counter(dict(db.execute(q).all()))


def _store(db: Session, study_id: str, holders: dict[str, int], have_rows) -> None:
    """Write these loads (the caller holds the study's lock and knows which games have a row)."""
    conn = db.connection()
    old = [{"b_study": study_id, "b_key": k, "holders": n} for k, n in holders.items() if k in have_rows]
    new = [{"study_id": study_id, "game_key": k, "holders": n} for k, n in holders.items() if k not in have_rows]
    if old:
        conn.execute(_SET_LOAD, old)
    if new:
        conn.execute(insert(LOADS), new)


def recount(db: Session, study_id: str, keys) -> None:
    """After a change that may free games (`keys`): their loads counted again from the plays,
    under the study's lock. Call it after the change, in its transaction."""
    keys = set(keys)
    if not keys:
        return
    db.flush()
    lock_study(db, study_id)
    have = set(db.scalars(select(L.game_key).where(L.study_id == study_id, L.game_key.in_(list(keys)))))
    now = counted(db, study_id, keys)
    _store(db, study_id, {k: now[k] for k in keys}, have)


def lock_study(db: Session, study_id: str) -> None:
    """Hold the study's row until the transaction ends; once per transaction (later calls cost
    nothing). Not on SQLite: its write transactions are already one at a time (and it has no row
    locks: the statement would only cost time)."""
    if db.get_bind().dialect.name == "sqlite":
        return
    held = _locked_studies(db)
    if study_id not in held:
        db.execute(select(m.Study.id).where(m.Study.id == study_id).with_for_update(key_share=True))
        held.add(study_id)


def _locked_studies(db: Session) -> set[str]:
    """The studies whose row the session's current transaction has locked (a set kept with the
    transaction it belongs to: a later transaction of the same session starts empty)."""
    db.connection()                       # (begins the transaction if none is open yet)
    tx = db.get_transaction()
    mark = db.info.get("study_locks")
    if mark is None or mark[0] is not tx:
        mark = db.info["study_locks"] = (tx, set())
    return mark[1]


def assign_scored(db: Session, study: LoadedStudy, p: m.Participant, now: datetime,
                  rng: random.Random = _rng) -> int:
    """Give `p` scored games up to the study's mix (all of it at first, the released part on
    return); how many. The participant's own state first, then the study's lock for the rest."""
    spec = lambda x: study.by_key.get(x.game_key) or x.game    # noqa: E731  (the study's own games: no query)
    held = pp.scored_slots(p)
    held_keys = {x.game_key for x in held}
    held_by_d = Counter(spec(x).difficulty for x in held)
    seen_areas = {spec(x).area_id for x in p.plays}
    start = max((x.ordinal for x in p.plays), default=-1) + 1
    db.flush()                            # (the caller's changes, before the lock)

    lock_study(db, study.id)
    release_abandoned(db, study, now)
    load = loads(db, study.id)
    chosen: list[GameSpec] = []
    for d, n in study.definition.games.per_difficulty.items():
        need = n - held_by_d[d]
        if need <= 0:
            continue
        candidates = [g for g in study.scored_pool[d] if g.key not in held_keys]
        ranked = sorted(candidates, key=lambda g: (load[g.key], g.area_id in seen_areas, rng.random()))
        for g in ranked[:need]:
            chosen.append(g)
            seen_areas.add(g.area_id)
    rng.shuffle(chosen)
    if chosen:
        # one multi-row INSERT, without building ORM objects for them (the unit of work's flush of
        # 12 new plays was a third of a scored assignment's time); p.plays is read again on use
        db.execute(insert(m.Play), [play_row(p, g, study, False, start + i, now) for i, g in enumerate(chosen)])
        db.expire(p, ["plays"])
        if not p.pilot:
            _store(db, study.id, {g.key: load[g.key] + 1 for g in chosen}, load)
    return len(chosen)


def practice_game(db: Session, study: LoadedStudy, p: m.Participant, rng: random.Random = _rng) -> GameSpec:
    """A practice game this participant has not played yet (repeats only once all were played)."""
    played = Counter(x.game_key for x in p.plays if x.practice)
    fewest = min(played[g.key] for g in study.practice_pool)
    return rng.choice([g for g in study.practice_pool if played[g.key] == fewest])


def release_abandoned(db: Session, study: LoadedStudy, now: datetime) -> int:
    """Time out participants unseen for the release time; give back their unstarted scored games.

    A participant or play that another transaction has locked is left alone (SKIP LOCKED): it
    is in a request right now, so not abandoned, and the caller, who may hold the study's lock,
    must not wait for it (assignment.py: no deadlock)."""
    skip = {"key_share": True, "skip_locked": True}
    stale = db.scalars(select(m.Participant).where(
        m.Participant.study_id == study.id, m.Participant.state.in_(pp.ACTIVE),
        m.Participant.last_seen_at < pp.abandoned_before(study, now)).with_for_update(**skip)).all()
    if not stale:
        return 0
    slots = db.scalars(select(m.Play).where(
        m.Play.participant_id.in_([p.id for p in stale]), m.Play.status == m.ASSIGNED,
        m.Play.practice.is_(False)).with_for_update(**skip)).all()
    freed = set()
    for p in stale:
        released = 0
        for play in slots:
            if play.participant_id == p.id:
                play.status = m.RELEASED
                freed.add(play.game_key)
                released += 1
        p.state = m.TIMED_OUT
        pp.log(db, p, "timed_out", now, detail={"released_games": released})
    recount(db, study.id, freed)
    return len(stale)
