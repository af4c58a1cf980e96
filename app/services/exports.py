"""CSV exports of a study: moves (one row per move, long format), games (one row per game),
participants, page and study events, questionnaire answers, and a data dictionary describing
every column of them; `selection.txt` says which participants and games the files hold.

Human and agent rows share one schema (`actor_kind` says which; columns that only one kind
has are empty for the other). The games are `app.services.records.human_plays` (the query the
statistics read), and every result column of games.csv (outcome, success, moves, final cell,
residual distance, step ratio, time used) is read from the game's record
(`model.records.Trajectory`), so the files and the statistics page cannot disagree.

By default the files hold completed participants only (`app.services.population`), and
practice games, withdrawn participants and pilot runs are left out; with `participants="all"`,
`include_practice`, `include_withdrawn` or `include_pilot` they are kept and flagged
(`participant_status`, `practice`, `participant_state`, `pilot`). Abandoned games (the player
left mid-game) are exported with `outcome = abandoned` and an empty `success`. Agent rows are
the study's agents' games on the humans' games and on the study split's evaluation list
(`on_human_games` tells them apart).

Text that a spreadsheet would run as a formula (a cell starting with = + - @, a tab or a
carriage return) is written with a leading apostrophe, so it is shown, never evaluated.
Numbers are written as numbers.
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.schemas import EVENT_KINDS
from app.services import agent_games as ar
from app.services import participants as pp
from app.services import population as pop
from app.services import records as rec
from app.services import survey
from app.services.records import trajectory
from app.services.studies import LoadedStudy
from model.env.grid import ACTION_NAMES
from model.io import staged_dir
from model.records import UNFINISHED, Trajectory
from model.rules import ABANDONED, SUCCESS, TIMEOUT

FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
FILES = ("moves.csv", "games.csv", "participants.csv", "events.csv", "questionnaire.csv", "data_dictionary.csv")
SELECTION_FILE = "selection.txt"        # beside the CSV files: which participants and games they hold
ALL_FILES = FILES + (SELECTION_FILE,)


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
    """A play with what its rows need: the play, its game record (`model.records.Trajectory`:
    every result column reads it), its participant (humans) and its agent (agents)."""

    play: m.Play
    participant: m.Participant | None
    agent: m.AgentRecord | None
    on_human_games: bool
    study_id: str
    status: str | None = None        # the participant's status (population.STATUSES)
    number: int | None = None        # scored games: 1..n in the order the participant played them
    traj: Trajectory | None = None   # the play's game record (read from the play when not given)

    def __post_init__(self) -> None:
        if self.traj is None:
            self.traj = trajectory(self.play)

    @property
    def ended(self) -> bool:
        return self.traj.outcome != UNFINISHED


def _mean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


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
    Column("participant_status", "string", "human", "the participant's status: completed, in_progress, returned "
           "(left before finishing: closed the page), timed_out (unseen for the release time), withdrawn, pilot",
           lambda r: r.status),
    Column("pilot", "boolean", "human", "a researcher's pilot run (only exported with pilot runs included)",
           lambda r: bool(r.participant.pilot) if r.participant else None),
]

GAME_COLUMNS = COMMON + [
    Column("dataset_hash", "string", "both", "hash of the prepared dataset", lambda r: r.play.game.dataset_hash),
    Column("area_id", "string", "both", "the search area's id in the dataset", lambda r: r.play.game.area_id),
    Column("split", "string", "both", "dataset split of the game", lambda r: r.play.game.split),
    Column("difficulty", "integer", "both",
           "Chebyshev distance from start to goal (1 to n - 1 on an n x n grid: 1-4 on 5x5)",
           lambda r: r.play.game.difficulty),
    Column("start_row", "integer", "both", "start cell row (0 = top)", lambda r: r.play.game.start_row),
    Column("start_col", "integer", "both", "start cell column (0 = left)", lambda r: r.play.game.start_col),
    Column("goal_row", "integer", "both", "goal cell row", lambda r: r.play.game.goal_row),
    Column("goal_col", "integer", "both", "goal cell column", lambda r: r.play.game.goal_col),
    Column("max_moves", "integer", "both", "T: the most moves allowed", lambda r: r.play.game.max_moves),
    Column("time_limit_s", "number", "both", "seconds allowed (humans' clock; agents are not timed out)",
           lambda r: r.play.time_limit_s),
    Column("ordinal", "integer", "both", "position of the game in the actor's sequence (0 = first; practice "
           "games included)", lambda r: r.play.ordinal),
    Column("game_number", "integer", "human", "scored games: 1..n in the order played, as the participant saw "
           "\"Game k of n\" (empty for practice games)", lambda r: r.number),
    Column("status", "string", "both", "playing (started, not finished) or finished", lambda r: r.play.status),
    Column("outcome", "string", "both", "success, out_of_moves, timeout (the clock ran out while the participant "
           "was there) or abandoned (they left mid-game: closed or hid the page, went silent, or withdrew); empty "
           "while playing", lambda r: r.traj.outcome if r.ended else None),
    Column("success", "boolean", "both", "the game ended on the goal cell (empty for abandoned games: neither a "
           "success nor a failure)", lambda r: r.traj.result),
    Column("n_moves", "integer", "both", "moves made", lambda r: r.traj.n_steps),
    Column("final_row", "integer", "both", "row of the last cell (may lie off the area)",
           lambda r: r.traj.final_cell[0]),
    Column("final_col", "integer", "both", "column of the last cell", lambda r: r.traj.final_cell[1]),
    Column("residual_distance", "integer", "both", "Chebyshev distance from the last cell to the goal",
           lambda r: r.traj.residual_distance if r.ended else None),
    Column("step_ratio", "number", "both", "successful walking games: difficulty / moves, in (0, 1] (1 = a "
           "shortest path; the work's definition; empty for a jump, the Global baseline's one move)",
           lambda r: r.traj.step_ratio),
    Column("started_at", "datetime", "both", "humans: when the clock started (UTC); agents: when stored",
           lambda r: r.play.started_at),
    Column("ended_at", "datetime", "both", "humans: when the game ended (UTC); agents: when stored",
           lambda r: r.play.ended_at),
    Column("time_used_s", "number", "both", "humans: seconds from start to end (at most the limit); agents: total "
           "time to choose their moves", lambda r: r.traj.time_used_s),
    Column("mean_reaction_ms", "number", "human", "mean time from a patch shown to the move (browser clock)",
           lambda r: _mean(s.reaction_ms for s in r.traj.steps)),
    Column("mean_think_ms", "number", "agent", "mean wall time the agent took to choose a move",
           lambda r: _mean(s.think_ms for s in r.traj.steps)),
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
    status: str | None = None


def _device(key: str):
    return lambda r: (r.p.device or {}).get(key)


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
           lambda r: len(pp.scored_slots(r.p))),
    Column("scored_finished", "integer", "human", "scored games finished",
           lambda r: sum(1 for x in pp.scored_slots(r.p) if x.status == m.DONE)),
    Column("scored_successes", "integer", "human", "scored games that reached the goal",
           lambda r: sum(1 for x in pp.scored_slots(r.p) if x.outcome == SUCCESS)),
    Column("user_agent", "string", "human", "the browser's User-Agent at consent", lambda r: r.p.user_agent),
    Column("status", "string", "human", "completed, in_progress, returned (left before finishing: closed or hid "
           "the page and was unseen for the release time), timed_out (unseen for the release time, no such sign), "
           "withdrawn, pilot", lambda r: r.status),
    Column("pilot", "boolean", "human", "a researcher's pilot run (the study's pilot link)", lambda r: bool(r.p.pilot)),
    Column("scored_abandoned", "integer", "human", "scored games left mid-game (outcome abandoned)",
           lambda r: sum(1 for x in pp.scored_slots(r.p) if x.outcome == ABANDONED)),
    Column("scored_timeouts", "integer", "human", "scored games whose clock ran out while the participant was there",
           lambda r: sum(1 for x in pp.scored_slots(r.p) if x.outcome == TIMEOUT)),
    Column("device_viewport_w", "number", "human", "browser window width in CSS px (the instructions page's "
           "latest device report)", _device("viewport_w")),
    Column("device_viewport_h", "number", "human", "browser window height in CSS px", _device("viewport_h")),
    Column("device_screen_w", "number", "human", "screen width in CSS px", _device("screen_w")),
    Column("device_screen_h", "number", "human", "screen height in CSS px", _device("screen_h")),
    Column("device_pixel_ratio", "number", "human", "device pixels per CSS px (window.devicePixelRatio)",
           _device("pixel_ratio")),
    Column("device_pointer", "string", "human", "primary pointer: fine (mouse, trackpad), coarse (touch) or none",
           _device("pointer")),
    Column("device_any_fine_pointer", "boolean", "human", "some pointer is fine (a mouse or trackpad is there)",
           _device("any_fine_pointer")),
    Column("device_touch_points", "integer", "human", "touch points the device supports (0: no touch screen)",
           _device("touch_points")),
    Column("device_ok", "boolean", "human", "the device met the study's device rules (empty: not reported)",
           _device("ok")),
    Column("comprehension_at", "datetime", "human", "comprehension check passed (UTC; empty: not passed or the study "
           "has none)", lambda r: r.p.comprehension_at),
    Column("questionnaire_at", "datetime", "human", "questionnaire submitted (UTC); answers in questionnaire.csv",
           lambda r: r.p.questionnaire_at),
]


@dataclass
class EventRow:
    e: m.Event
    participant: m.Participant
    status: str | None
    number: int | None


PAGE_KINDS = EVENT_KINDS       # what a page may send; every other kind is the server's

EVENT_COLUMNS = [
    Column("study", "string", "human", "study id", lambda r: r.e.study_id),
    Column("participant", "string", "human", "the participant's id (= actor in games.csv)",
           lambda r: r.participant.external_id),
    Column("participant_status", "string", "human", "the participant's status (as in participants.csv)",
           lambda r: r.status),
    Column("event_id", "integer", "human", "the event's row in the database (events.id), in the order stored",
           lambda r: r.e.id),
    Column("source", "string", "human", "page (sent by the participant's browser) or server (a step the server "
           "recorded)", lambda r: "page" if r.e.kind in PAGE_KINDS else "server"),
    Column("kind", "string", "human", "page: page_load, reload, focus_lost, focus_back, hidden, visible, unload, "
           "game_shown, result_shown, device; server: consented, resumed, game_started, game_abandoned, "
           "move_refused_late, scored_started, finished, withdrew, withdrawn_by_researcher, timed_out, "
           "back_after_timeout, comprehension_passed, comprehension_failed, questionnaire_done, "
           "practice_discarded, ...", lambda r: r.e.kind),
    Column("at", "datetime", "human", "server time the event was stored (UTC)", lambda r: r.e.at),
    Column("client_ms", "number", "human", "page events: the browser's performance.now() when sent",
           lambda r: r.e.client_ms),
    Column("play_id", "integer", "human", "the game it happened in (games.csv play_id), if any",
           lambda r: r.e.play_id),
    Column("game_number", "integer", "human", "that game's number among the participant's scored games",
           lambda r: r.number),
    Column("detail", "string", "human", "what else was recorded, as JSON (e.g. the device report: viewport_w, "
           "viewport_h, screen_w, screen_h, pixel_ratio, pointer, any_fine_pointer, hover, touch_points, "
           "orientation, ok, problems)", lambda r: json.dumps(r.e.detail, sort_keys=True) if r.e.detail else None),
]


@dataclass
class AnswerRow:
    p: m.Participant
    status: str | None
    question: str
    answer: str | None


def _question_text(qid: str) -> str:
    return survey.QUESTIONS[qid].text if qid in survey.QUESTIONS else qid


QUESTIONNAIRE_COLUMNS = [
    Column("study", "string", "human", "study id", lambda r: r.p.study_id),
    Column("participant", "string", "human", "the participant's id (= participant in participants.csv)",
           lambda r: r.p.external_id),
    Column("participant_status", "string", "human", "the participant's status (as in participants.csv)",
           lambda r: r.status),
    Column("question", "string", "human", "age, gender, maps, aerial, games or comments (the study file's "
           "[questionnaire] keys)", lambda r: r.question),
    Column("question_text", "string", "human", "the question as shown", lambda r: _question_text(r.question)),
    Column("answer", "string", "human", "the answer as chosen or typed (empty: not answered)", lambda r: r.answer),
    Column("answered_at", "datetime", "human", "questionnaire submitted (UTC)", lambda r: r.p.questionnaire_at),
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
           "events.csv": EVENT_COLUMNS, "questionnaire.csv": QUESTIONNAIRE_COLUMNS,
           "data_dictionary.csv": DICTIONARY_COLUMNS}
DESCRIBED = tuple(f for f in FILES if f != "data_dictionary.csv")      # the files the dictionary describes


# -- what is exported --------------------------------------------------------------------------

@dataclass(frozen=True)
class ExportOptions:
    include_practice: bool = False
    include_withdrawn: bool = False
    participants: str = "completed"        # completed | all (population.Selection)
    include_pilot: bool = False

    @property
    def selection(self) -> pop.Selection:
        return pop.Selection(self.participants, include_withdrawn=self.include_withdrawn,
                             include_pilot=self.include_pilot)


def _now(now: datetime | None) -> datetime:
    return now or datetime.now(timezone.utc)


def members(db: Session, study: LoadedStudy, opts: ExportOptions, now: datetime | None = None) -> list[pop.Member]:
    kept, _ = pop.selected(db, study, opts.selection, _now(now))
    return kept


def participants(db: Session, study: LoadedStudy, opts: ExportOptions,
                 now: datetime | None = None) -> list[m.Participant]:
    return [x.participant for x in members(db, study, opts, now)]


def _numbers(p: m.Participant) -> dict[int, int]:
    return {x.id: i + 1 for i, x in enumerate(pp.scored_slots(p))}


def play_rows(db: Session, study: LoadedStudy, opts: ExportOptions, now: datetime | None = None,
              people: list[pop.Member] | None = None) -> list[PlayRow]:
    """The selected participants' games (in the order they joined, each in the order played: those
    being played too), then the agents' games on them and on the evaluation list."""
    people = members(db, study, opts, now) if people is None else people
    by_id = {x.participant.id: x for x in people}
    numbers = {pid: _numbers(x.participant) for pid, x in by_id.items()}
    q = rec.human_plays(study.id, people, practice=rec.WITH if opts.include_practice else rec.WITHOUT, in_play=True)
    rows: list[PlayRow] = []
    for play in db.scalars(q.order_by(m.Play.participant_id, m.Play.ordinal, m.Play.id)):
        x = by_id[play.participant_id]
        rows.append(PlayRow(play, x.participant, None, not play.practice, study.id, x.status,
                            numbers[play.participant_id].get(play.id)))
    human_keys = {r.play.game_key for r in rows if not r.play.practice and r.ended}
    keys = human_keys | ({g.key for g in study.eval_list()} if study.definition.agents.eval_list else set())
    for name in ar.agent_names(db, study):
        agent = db.get(m.AgentRecord, name)
        for key, play in sorted(ar.stored_plays(db, name, keys).items()):
            rows.append(PlayRow(play, None, agent, key in human_keys, study.id))
    return rows


def event_rows(db: Session, people: list[pop.Member], opts: ExportOptions) -> list[EventRow]:
    by_id = {x.participant.id: x for x in people}
    if not by_id:
        return []
    numbers = {pid: _numbers(x.participant) for pid, x in by_id.items()}
    practice = {play.id for x in people for play in x.participant.plays if play.practice}
    out = []
    for e in db.scalars(select(m.Event).where(m.Event.participant_id.in_(list(by_id))).order_by(m.Event.id)):
        if e.play_id in practice and not opts.include_practice:
            continue
        x = by_id[e.participant_id]
        out.append(EventRow(e, x.participant, x.status, numbers[e.participant_id].get(e.play_id)))
    return out


def answer_rows(people: list[pop.Member]) -> list[AnswerRow]:
    return [AnswerRow(x.participant, x.status, q, a) for x in people if x.participant.questionnaire
            for q, a in x.participant.questionnaire.items()]


def rows_for(db: Session, study: LoadedStudy, opts: ExportOptions, now: datetime | None = None) -> dict[str, list]:
    people = members(db, study, opts, now)
    plays = play_rows(db, study, opts, now, people)
    return {
        "moves.csv": [MoveRow(r, mv) for r in plays for mv in r.play.moves],
        "games.csv": plays,
        "participants.csv": [PartRow(x.participant, x.status) for x in people],
        "events.csv": event_rows(db, people, opts),
        "questionnaire.csv": answer_rows(people),
        "data_dictionary.csv": [(f, c) for f in DESCRIBED for c in SCHEMAS[f]],
    }


def selection_text(study: LoadedStudy, opts: ExportOptions) -> str:
    """selection.txt: which participants and games the files hold (no time in it: the same data
    gives the same bytes)."""
    lines = [f"Study {study.id}: {study.definition.title}",
             opts.selection.describe(),
             "Practice games: " + ("included (practice = true)" if opts.include_practice else "left out") + ".",
             "Abandoned games (left mid-game): included, with outcome = abandoned and an empty success; "
             "the comparison leaves them out of every rate.",
             "Statuses: completed, in_progress, returned, timed_out, withdrawn, pilot (participants.csv status; "
             "participant_status in the other files).",
             "Files: " + ", ".join(FILES) + "; every column is described in data_dictionary.csv."]
    return "\r\n".join(lines) + "\r\n"


def selection_tag(opts: ExportOptions) -> str:
    """A suffix for download names that says a selection other than the default."""
    tags = [t for t, on in (("all", opts.participants == "all"), ("withdrawn", opts.include_withdrawn),
                            ("pilot", opts.include_pilot), ("practice", opts.include_practice)) if on]
    return "".join(f"-{t}" for t in tags)


def write_csv(columns: list[Column], rows: Iterable) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow([c.name for c in columns])
    for r in rows:
        w.writerow([cell(c.get(r)) for c in columns])
    return buf.getvalue()


def csv_files(db: Session, study: LoadedStudy, opts: ExportOptions = ExportOptions(),
              now: datetime | None = None) -> dict[str, str]:
    """Every file of an export, by name: the CSV files and selection.txt."""
    rows = rows_for(db, study, opts, now)
    return {**{name: write_csv(SCHEMAS[name], rows[name]) for name in FILES},
            SELECTION_FILE: selection_text(study, opts)}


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
