"""Which games a participant plays.

Scored games: the study's difficulty mix taken from the study split's fixed evaluation list.
Each game's load is the number of participants holding it (played, playing or assigned; a
withdrawn participant's games and released slots do not count). A participant gets, per
difficulty, the games of least load, so participants do not overlap while unplayed games
remain and games stay balanced after that; ties go to areas the participant has not seen yet,
then at random. The order of play is shuffled. Slots of participants unseen for the study's
release time are released back to the pool (`release_abandoned`).

All of this runs inside the request's write transaction. On SQLite that holds the database's
write lock from its start (app/db.py); on PostgreSQL `assign_scored` first locks the study's row
(`SELECT ... FOR NO KEY UPDATE`), so assignments of one study run one at a time across every
worker and machine, while moves and everything else go on in parallel. Either way two
participants joining at once cannot both take the same game.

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

from sqlalchemy import func, insert, select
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


def loads(db: Session, study: LoadedStudy) -> Counter:
    rows = db.execute(
        select(m.Play.game_key, func.count())
        .join(m.Participant, m.Play.participant_id == m.Participant.id)
        .where(m.Play.study_id == study.id, m.Play.practice.is_(False), m.Play.actor_kind == m.HUMAN,
               m.Play.status != m.RELEASED, m.Participant.state != m.WITHDRAWN,
               m.Participant.pilot.is_(False))     # a pilot run does not use up the study's games
        .group_by(m.Play.game_key))
    return Counter(dict(rows.all()))


def lock_study(db: Session, study: LoadedStudy) -> None:
    """Hold the study's row until the transaction ends; once per transaction (a caller that must
    lock before it writes anything else, as game_api.begin_scored, can call it first, and
    `assign_scored` after it costs nothing). Not on SQLite: its write transactions are already
    one at a time (and it has no row locks: the statement would only cost time)."""
    if db.get_bind().dialect.name == "sqlite":
        return
    held = _locked_studies(db)
    if study.id not in held:
        db.execute(select(m.Study.id).where(m.Study.id == study.id).with_for_update(key_share=True))
        held.add(study.id)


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
    return); how many."""
    lock_study(db, study)
    release_abandoned(db, study, now)
    held = pp.scored_slots(p)
    held_keys = {x.game_key for x in held}
    held_by_d = Counter(db.get(m.Game, k).difficulty for k in held_keys)
    seen_areas = {db.get(m.Game, x.game_key).area_id for x in p.plays}
    load = loads(db, study)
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
    start = max((x.ordinal for x in p.plays), default=-1) + 1
    if chosen:
        # one multi-row INSERT, without building ORM objects for them (the unit of work's flush of
        # 12 new plays was a third of a scored assignment's time); p.plays is read again on use
        db.execute(insert(m.Play), [play_row(p, g, study, False, start + i, now) for i, g in enumerate(chosen)])
        db.expire(p, ["plays"])
    return len(chosen)


def practice_game(db: Session, study: LoadedStudy, p: m.Participant, rng: random.Random = _rng) -> GameSpec:
    """A practice game this participant has not played yet (repeats only once all were played)."""
    played = Counter(x.game_key for x in p.plays if x.practice)
    fewest = min(played[g.key] for g in study.practice_pool)
    return rng.choice([g for g in study.practice_pool if played[g.key] == fewest])


def release_abandoned(db: Session, study: LoadedStudy, now: datetime) -> int:
    """Time out participants unseen for the release time; give back their unstarted scored games."""
    stale = db.scalars(select(m.Participant).where(
        m.Participant.study_id == study.id, m.Participant.state.in_(pp.ACTIVE),
        m.Participant.last_seen_at < pp.abandoned_before(study, now))).all()
    for p in stale:
        released = 0
        for play in p.plays:
            if play.status == m.ASSIGNED and not play.practice:
                play.status = m.RELEASED
                released += 1
        p.state = m.TIMED_OUT
        pp.log(db, p, "timed_out", now, detail={"released_games": released})
    return len(stale)
