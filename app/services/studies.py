"""A study definition opened against its dataset: the game pools it draws from, checked."""

from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app import models as m
from app.services.images import PatchImages
from app.studies import DEFAULT_DATASET, StudyDefinition, StudyError
from model.data.dataset import DatasetError, PreparedDataset
from model.env.grid import Grid
from model.paths import resolve_dataset
from model.records import GameSpec

if TYPE_CHECKING:
    from model.agents.registry import AgentSpec


@dataclass(frozen=True)
class StudyAgent:
    """An agent the study compares humans with: its recorded name, spec and identity."""

    name: str
    spec: "AgentSpec"
    identity: dict           # kind, checkpoint path and sha256 (model.agents.registry.identity)


@dataclass(frozen=True)
class LoadedStudy:
    definition: StudyDefinition
    dataset: PreparedDataset
    scored_pool: dict[int, tuple[GameSpec, ...]]    # the study split's fixed list, by difficulty
    practice_pool: tuple[GameSpec, ...]
    images: PatchImages
    agents: tuple[StudyAgent, ...] = ()
    by_key: dict[str, GameSpec] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        keys = {g.key: g for g in self.practice_pool}
        keys.update({g.key: g for pool in self.scored_pool.values() for g in pool})
        object.__setattr__(self, "by_key", keys)

    @property
    def id(self) -> str:
        return self.definition.id

    @property
    def grid(self) -> Grid:
        return self.dataset.grid

    @property
    def n_scored(self) -> int:
        return self.definition.games.n_scored

    def game(self, key: str) -> GameSpec:
        return self.by_key[key]

    def eval_list(self) -> list[GameSpec]:
        """The study split's whole fixed evaluation list (every difficulty), at the study's T."""
        g = self.definition.games
        return self.dataset.games(self.definition.split, g.max_moves, g.time_limit_s)


def default_dataset_path() -> Path:
    """The embedded default data, generated on first use (model.data.synth)."""
    try:
        from model.data.synth import ensure_default
    except ModuleNotFoundError as e:
        if e.name != "model.data.synth":
            raise
        raise StudyError("this study uses the embedded default dataset, but model/data/synth.py is not "
                         "installed; import real data (`airloc data import ...`) and name it in the "
                         "study's `dataset` key") from None
    return Path(ensure_default(progress=True))


def open_study(defn: StudyDefinition, default_data: Callable[[], Path] = default_dataset_path) -> LoadedStudy:
    where = defn.source or defn.id
    path = default_data() if defn.dataset == DEFAULT_DATASET else resolve_dataset(defn.dataset)
    try:
        ds = PreparedDataset.open(path)
    except DatasetError as e:
        raise StudyError(f"{where}: dataset {defn.dataset!r}: {e}") from None
    g = defn.games
    too_far = [d for d in g.per_difficulty if d > ds.grid.max_distance]
    if too_far:
        raise StudyError(f"{where}: games.per_difficulty: difficulty {too_far[0]} is impossible on the "
                         f"{ds.grid.rows}x{ds.grid.cols} grid (at most {ds.grid.max_distance})")
    scored = ds.games(defn.split, g.max_moves, g.time_limit_s)
    pool = {d: tuple(x for x in scored if x.difficulty == d) for d in g.per_difficulty}
    for d, n in g.per_difficulty.items():
        if n > len(pool[d]):
            raise StudyError(f"{where}: games.per_difficulty asks for {n} games of difficulty {d}, but the "
                             f"{defn.split!r} list of dataset {ds.name!r} has only {len(pool[d])}")
    practice = tuple(ds.games(defn.practice_split, g.max_moves, g.time_limit_s))
    if not practice:
        raise StudyError(f"{where}: practice_split {defn.practice_split!r} of dataset {ds.name!r} has no games")
    return LoadedStudy(defn, ds, pool, practice, PatchImages(ds), study_agents(defn, ds))


RESERVED_NAMES = ("human", "humans")


def study_agents(defn: StudyDefinition, ds: PreparedDataset) -> tuple[StudyAgent, ...]:
    """Build every agent once (a broken checkpoint fails here, at start, not mid-study)."""
    if not defn.agents.compare:
        return ()
    from model.agents import registry

    where = defn.source or defn.id
    try:
        built = registry.build_all(list(defn.agents.compare))
    except (ValueError, FileNotFoundError) as e:
        raise StudyError(f"{where}: agents.compare: {e}") from None
    out = []
    for spec, agent in built:
        if agent.name.lower() in RESERVED_NAMES:
            raise StudyError(f"{where}: agents.compare: {spec.text!r} is named {agent.name!r}, which the "
                             f"reports use for the participants; name it with =NAME")
        if agent.needs_masks and (ds.masks is None or ds.building_class is None):
            raise StudyError(f"{where}: agents.compare: {agent.name!r} needs building masks, and dataset "
                             f"{ds.name!r} has none")
        try:
            agent.check_grid(ds.grid)
        except ValueError as e:
            raise StudyError(f"{where}: agents.compare: {spec.text!r}: {e}") from None
        out.append(StudyAgent(agent.name, spec, registry.identity(spec)))
    return tuple(out)


def definition_json(defn: StudyDefinition) -> dict:
    return json.loads(defn.model_dump_json())


def register(db: Session, study: LoadedStudy, now: datetime) -> None:
    """Record the study and its games in the database (idempotent; refuses a changed dataset)."""
    spec = definition_json(study.definition)
    sha = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()
    row = db.get(m.Study, study.id)
    if row is None:
        db.add(m.Study(id=study.id, title=study.definition.title, definition=spec, definition_sha256=sha,
                       dataset_hash=study.dataset.hash, is_open=True, created_at=now, updated_at=now,
                       pilot_token=secrets.token_urlsafe(12)))
    else:
        if row.pilot_token is None:           # (a study registered before schema version 4)
            row.pilot_token = secrets.token_urlsafe(12)
        if row.dataset_hash != study.dataset.hash:
            n = db.scalar(select(func.count()).select_from(m.Participant).where(m.Participant.study_id == study.id))
            if n:
                raise StudyError(f"study {study.id!r} already has {n} participants on dataset "
                                 f"{row.dataset_hash[:12]}, but its definition now gives dataset "
                                 f"{study.dataset.hash[:12]}; give the changed study a new id")
            row.dataset_hash = study.dataset.hash
        if row.definition_sha256 != sha:
            row.definition, row.definition_sha256, row.title, row.updated_at = spec, sha, study.definition.title, now
    known = set(db.scalars(select(m.Game.key).where(m.Game.dataset_hash == study.dataset.hash)))
    for game in [*study.practice_pool, *(g for pool in study.scored_pool.values() for g in pool)]:
        if game.key not in known:
            known.add(game.key)
            db.add(game_row(game))


def game_row(g: GameSpec) -> m.Game:
    return m.Game(key=g.key, dataset_hash=g.dataset_hash, area_id=g.area_id, split=g.split,
                  start_row=g.start[0], start_col=g.start[1], goal_row=g.goal[0], goal_col=g.goal[1],
                  max_moves=g.max_moves, difficulty=g.difficulty)
