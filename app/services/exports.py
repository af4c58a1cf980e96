"""CSV exports of a study: moves (one row per move, long format), games (one row per game),
participants, and a data dictionary describing every column of the three.

Human and agent rows share one schema (`actor_kind` says which; columns that only one kind
has are empty for the other). By default practice games and withdrawn participants are left
out; with `include_practice` / `include_withdrawn` they are kept and flagged (`practice`,
`participant_state`). Agent rows are the study's agents' games on the humans' games and on
the study split's evaluation list (`on_human_games` tells them apart).

Text that a spreadsheet would run as a formula (a cell starting with = + - @, a tab or a
carriage return) is written with a leading apostrophe, so it is shown, never evaluated.
Numbers are written as numbers.
"""

from __future__ import annotations

import csv
import io
import zipfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.services import agent_runner as ar
from app.services.studies import LoadedStudy
from model.env.grid import ACTION_NAMES, chebyshev
from model.io import staged_dir

FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
FILES = ("moves.csv", "games.csv", "participants.csv", "data_dictionary.csv")


def neutralise(v: str) -> str:
    return "'" + v if v.startswith(FORMULA_START) else v


def cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, datetime):
        return v.astimezone(timezone.utc).isoformat().replace("+00:00", "Z")
    return neutralise(str(v))


@dataclass(frozen=True)
class Column:
    name: str
    type: str            # string | integer | number | boolean | datetime
    applies_to: str      # both | human | agent
    description: str
    get: Callable[[Any], Any]


@dataclass
class PlayRow:
    """A play with what its rows need: the play, its participant (humans) and its agent (agents)."""

    play: m.Play
    participant: m.Participant | None
    agent: m.AgentRecord | None
    on_human_games: bool
    study_id: str


def _time_used(p: m.Play) -> float | None:
    if p.actor_kind == m.AGENT:
        ms = [mv.think_ms for mv in p.moves if mv.think_ms is not None]
        return round(sum(ms) / 1000, 6) if ms else None
    if p.started_at is None or p.ended_at is None:
        return None
    used = (p.ended_at - p.started_at).total_seconds()
    return min(used, p.time_limit_s) if p.time_limit_s else used


def _mean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def _final(p: m.Play):
    if p.final_row is not None:
        return p.final_row, p.final_col
    return (p.moves[-1].to_row, p.moves[-1].to_col) if p.moves else (p.game.start_row, p.game.start_col)


def _residual(p: m.Play) -> int | None:
    if p.outcome is None:
        return None
    return chebyshev(_final(p), (p.game.goal_row, p.game.goal_col))


def _step_ratio(p: m.Play) -> float | None:
    return p.game.difficulty / p.n_moves if p.outcome == "success" and p.n_moves else None


def _participant_id(r: PlayRow) -> str | None:
    return r.participant.external_id if r.participant else None


COMMON = [
    Column("study", "string", "both", "study id", lambda r: r.study_id),
    Column("actor_kind", "string", "both", "human (a participant) or agent", lambda r: r.play.actor_kind),
    Column("actor", "string", "both", "the participant's id (Prolific PID, the link's participant= id, or a "
           "generated anon- id) or the agent's name", lambda r: r.play.actor),
    Column("play_id", "integer", "both", "the game's row in the database (plays.id); joins moves to games",
           lambda r: r.play.id),
    Column("game_key", "string", "both", "the game (dataset hash, area, start -> goal, T): the same key for every "
           "actor that played it", lambda r: r.play.game_key),
    Column("practice", "boolean", "human", "a practice game (never in results; only exported with practice "
           "included)", lambda r: r.play.practice),
    Column("participant_state", "string", "human", "the participant's state: consented, practising, playing, "
           "finished, withdrawn, timed_out", lambda r: r.participant.state if r.participant else None),
]

GAME_COLUMNS = COMMON + [
    Column("dataset_hash", "string", "both", "hash of the prepared dataset", lambda r: r.play.game.dataset_hash),
    Column("area_id", "string", "both", "the search area's id in the dataset", lambda r: r.play.game.area_id),
    Column("split", "string", "both", "dataset split of the game", lambda r: r.play.game.split),
    Column("difficulty", "integer", "both", "Chebyshev distance from start to goal (1-4 on a 5x5 grid)",
           lambda r: r.play.game.difficulty),
    Column("start_row", "integer", "both", "start cell row (0 = top)", lambda r: r.play.game.start_row),
    Column("start_col", "integer", "both", "start cell column (0 = left)", lambda r: r.play.game.start_col),
    Column("goal_row", "integer", "both", "goal cell row", lambda r: r.play.game.goal_row),
    Column("goal_col", "integer", "both", "goal cell column", lambda r: r.play.game.goal_col),
    Column("max_moves", "integer", "both", "T: the most moves allowed", lambda r: r.play.game.max_moves),
    Column("time_limit_s", "number", "both", "seconds allowed (humans' clock; agents are not timed out)",
           lambda r: r.play.time_limit_s),
    Column("ordinal", "integer", "both", "position of the game in the actor's sequence (0 = first)",
           lambda r: r.play.ordinal),
    Column("status", "string", "both", "playing (started, not finished) or finished", lambda r: r.play.status),
    Column("outcome", "string", "both", "success, out_of_moves or timeout (empty while playing)",
           lambda r: r.play.outcome),
    Column("success", "boolean", "both", "the game ended on the goal cell",
           lambda r: None if r.play.outcome is None else r.play.outcome == "success"),
    Column("n_moves", "integer", "both", "moves made", lambda r: r.play.n_moves),
    Column("final_row", "integer", "both", "row of the last cell (may lie off the area)", lambda r: _final(r.play)[0]),
    Column("final_col", "integer", "both", "column of the last cell", lambda r: _final(r.play)[1]),
    Column("residual_distance", "integer", "both", "Chebyshev distance from the last cell to the goal",
           lambda r: _residual(r.play)),
    Column("step_ratio", "number", "both", "successful games: difficulty / moves, in (0, 1] (1 = a shortest path; "
           "the work's definition)",
           lambda r: _step_ratio(r.play)),
    Column("started_at", "datetime", "both", "humans: when the clock started (UTC); agents: when stored",
           lambda r: r.play.started_at),
    Column("ended_at", "datetime", "both", "humans: when the game ended (UTC); agents: when stored",
           lambda r: r.play.ended_at),
    Column("time_used_s", "number", "both", "humans: seconds from start to end (at most the limit); agents: total "
           "time to choose their moves", lambda r: _time_used(r.play)),
    Column("mean_reaction_ms", "number", "human", "mean time from a patch shown to the move (browser clock)",
           lambda r: _mean(mv.reaction_ms for mv in r.play.moves)),
    Column("mean_think_ms", "number", "agent", "mean wall time the agent took to choose a move",
           lambda r: _mean(mv.think_ms for mv in r.play.moves)),
    Column("on_human_games", "boolean", "both", "a game that a participant included in this export finished "
           "(agents' other games are from the evaluation list)", lambda r: r.on_human_games),
    Column("agent_spec", "string", "agent", "the agent spec (model/agents/registry.py)",
           lambda r: r.agent.spec if r.agent else None),
    Column("agent_checkpoint_sha256", "string", "agent", "sha256 of the agent's checkpoint file",
           lambda r: r.agent.checkpoint_sha256 if r.agent else None),
]


@dataclass
class MoveRow:
    base: PlayRow
    move: m.Move

    def __getattr__(self, name):            # the play-level columns read through
        return getattr(self.base, name)


def _prob(i: int):
    return lambda r: r.move.probs[i] if r.move.probs else None


MOVE_COLUMNS = COMMON + [
    Column("difficulty", "integer", "both", "Chebyshev distance from start to goal", lambda r: r.play.game.difficulty),
    Column("step", "integer", "both", "index of the move in the game (0 = first)", lambda r: r.move.step),
    Column("action", "integer", "both", "0 = up, then clockwise to 7 = up-left; -1 = a jump (Global baseline)",
           lambda r: r.move.action),
    Column("action_name", "string", "both", "the action in words",
           lambda r: ACTION_NAMES[r.move.action] if 0 <= r.move.action < len(ACTION_NAMES) else "jump"),
    Column("from_row", "integer", "both", "cell before the move", lambda r: r.move.from_row),
    Column("from_col", "integer", "both", "cell before the move", lambda r: r.move.from_col),
    Column("to_row", "integer", "both", "cell after the move (may lie off the area)", lambda r: r.move.to_row),
    Column("to_col", "integer", "both", "cell after the move", lambda r: r.move.to_col),
    Column("outcome_after", "string", "both", "the game's state after the move: playing, success, out_of_moves",
           lambda r: r.move.outcome),
    Column("server_at", "datetime", "both", "humans: server time the move was stored (UTC); agents: when stored",
           lambda r: r.move.server_at),
    Column("reaction_ms", "number", "human", "browser performance.now() from the patch shown to the input",
           lambda r: r.move.reaction_ms),
    Column("time_left_s", "number", "human", "seconds left on the server's clock at the move",
           lambda r: r.move.time_left_s),
    Column("think_ms", "number", "agent", "wall time the agent took to choose this move", lambda r: r.move.think_ms),
] + [Column(f"p_{name.replace('-', '_')}", "number", "agent", f"the policy's probability of action {i} ({name}) "
            "at the state before the move", _prob(i)) for i, name in enumerate(ACTION_NAMES)] + [
    Column("p_action", "number", "agent", "the policy's probability of the action taken",
           lambda r: r.move.probs[r.move.action] if r.move.probs and 0 <= r.move.action < 8 else None),
]


@dataclass
class PartRow:
    p: m.Participant


def _scored(p: m.Participant):
    return [x for x in p.plays if not x.practice and x.status != m.RELEASED]


PARTICIPANT_COLUMNS = [
    Column("study", "string", "human", "study id", lambda r: r.p.study_id),
    Column("participant", "string", "human", "the participant's id (= actor in moves.csv and games.csv)",
           lambda r: r.p.external_id),
    Column("id_source", "string", "human", "prolific (PROLIFIC_PID), param (participant=) or anonymous",
           lambda r: r.p.id_source),
    Column("prolific_study_id", "string", "human", "Prolific STUDY_ID from the link", lambda r: r.p.prolific_study_id),
    Column("prolific_session_id", "string", "human", "Prolific SESSION_ID from the link",
           lambda r: r.p.prolific_session_id),
    Column("state", "string", "human", "consented, practising, playing, finished, withdrawn, timed_out",
           lambda r: r.p.state),
    Column("consented_at", "datetime", "human", "consent given (UTC)", lambda r: r.p.consented_at),
    Column("last_seen_at", "datetime", "human", "last request from the participant (UTC)", lambda r: r.p.last_seen_at),
    Column("scored_started_at", "datetime", "human", "scored games began (UTC)", lambda r: r.p.scored_started_at),
    Column("finished_at", "datetime", "human", "all scored games finished (UTC)", lambda r: r.p.finished_at),
    Column("completion_code", "string", "human", "the code shown at the end", lambda r: r.p.completion_code),
    Column("practice_games", "integer", "human", "practice games finished",
           lambda r: sum(1 for x in r.p.plays if x.practice and x.status == m.DONE)),
    Column("scored_games", "integer", "human", "scored games assigned (released slots not counted)",
           lambda r: len(_scored(r.p))),
    Column("scored_finished", "integer", "human", "scored games finished",
           lambda r: sum(1 for x in _scored(r.p) if x.status == m.DONE)),
    Column("scored_successes", "integer", "human", "scored games that reached the goal",
           lambda r: sum(1 for x in _scored(r.p) if x.outcome == "success")),
    Column("user_agent", "string", "human", "the browser's User-Agent at consent", lambda r: r.p.user_agent),
]

DICTIONARY_COLUMNS = [
    Column("file", "string", "both", "the CSV file", lambda r: r[0]),
    Column("column", "string", "both", "the column's name", lambda r: r[1].name),
    Column("type", "string", "both", "string, integer, number, boolean (true/false) or datetime (ISO 8601, UTC)",
           lambda r: r[1].type),
    Column("applies_to", "string", "both", "human, agent or both: the rows that fill it (empty elsewhere)",
           lambda r: r[1].applies_to),
    Column("description", "string", "both", "what it holds", lambda r: r[1].description),
]

SCHEMAS = {"moves.csv": MOVE_COLUMNS, "games.csv": GAME_COLUMNS, "participants.csv": PARTICIPANT_COLUMNS,
           "data_dictionary.csv": DICTIONARY_COLUMNS}


# -- what is exported --------------------------------------------------------------------------

@dataclass(frozen=True)
class ExportOptions:
    include_practice: bool = False
    include_withdrawn: bool = False


def participants(db: Session, study: LoadedStudy, opts: ExportOptions) -> list[m.Participant]:
    q = select(m.Participant).where(m.Participant.study_id == study.id).order_by(m.Participant.id)
    if not opts.include_withdrawn:
        q = q.where(m.Participant.state != m.WITHDRAWN)
    return list(db.scalars(q))


def play_rows(db: Session, study: LoadedStudy, opts: ExportOptions) -> list[PlayRow]:
    people = participants(db, study, opts)
    rows: list[PlayRow] = []
    for p in people:
        for play in sorted(p.plays, key=lambda x: x.ordinal):
            if play.status not in (m.STARTED, m.DONE) or (play.practice and not opts.include_practice):
                continue
            rows.append(PlayRow(play, p, None, not play.practice, study.id))
    human_keys = {r.play.game_key for r in rows if not r.play.practice and r.play.status == m.DONE}
    keys = human_keys | ({g.key for g in study.eval_list()} if study.definition.agents.eval_list else set())
    for name in ar.agent_names(db, study):
        rec = db.get(m.AgentRecord, name)
        for key, play in sorted(ar.stored_plays(db, name, keys).items()):
            rows.append(PlayRow(play, None, rec, key in human_keys, study.id))
    return rows


def rows_for(db: Session, study: LoadedStudy, opts: ExportOptions) -> dict[str, list]:
    plays = play_rows(db, study, opts)
    return {
        "moves.csv": [MoveRow(r, mv) for r in plays for mv in r.play.moves],
        "games.csv": plays,
        "participants.csv": [PartRow(p) for p in participants(db, study, opts)],
        "data_dictionary.csv": [(f, c) for f in FILES[:3] for c in SCHEMAS[f]],
    }


def write_csv(columns: list[Column], rows: Iterable) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow([c.name for c in columns])
    for r in rows:
        w.writerow([cell(c.get(r)) for c in columns])
    return buf.getvalue()


def csv_files(db: Session, study: LoadedStudy, opts: ExportOptions = ExportOptions()) -> dict[str, str]:
    rows = rows_for(db, study, opts)
    return {name: write_csv(SCHEMAS[name], rows[name]) for name in FILES}


def zip_bytes(files: dict[str, str], folder: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, text in files.items():
            z.writestr(f"{folder}/{name}", text.encode("utf-8"))
    return buf.getvalue()


def write_folder(files: dict[str, str], out: Path, overwrite: bool = False) -> Path:
    """All files or none: written in a staged folder, renamed into place at the end."""
    with staged_dir(Path(out), overwrite=overwrite) as tmp:
        for name, text in files.items():
            (tmp / name).write_text(text, encoding="utf-8", newline="")
    return Path(out)
