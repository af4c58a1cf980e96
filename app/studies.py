"""Study definition files (`studies/*.toml`): what a study is, validated with clear errors.

A definition is checked in two steps: `load_study(path)` checks the file on its own (keys,
types, ranges); `app.services.studies.open_study` then checks it against its dataset (splits
exist, enough games of each difficulty). Both raise `StudyError` naming the file and the key.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from model.data.dataset import SPLITS

DEFAULT_DATASET = "default"   # the embedded synthetic data, generated on first use


class StudyError(ValueError):
    """A study definition that cannot be used; the message names the file and what is wrong."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class GamesSection(_Section):
    # Scored games per difficulty (Chebyshev distance start-goal): the thesis's mix, 3 of each.
    per_difficulty: dict[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=0, le=1000)]] = Field(
        default_factory=lambda: {1: 3, 2: 3, 3: 3, 4: 3})
    max_moves: int = Field(10, ge=1, le=100)            # T
    time_limit_s: float = Field(60.0, gt=0, le=3600)

    @field_validator("per_difficulty")
    @classmethod
    def _some_games(cls, v: dict[int, int]) -> dict[int, int]:
        if sum(v.values()) < 1:
            raise ValueError("at least one scored game is needed")
        return dict(sorted(v.items()))

    @property
    def n_scored(self) -> int:
        return sum(self.per_difficulty.values())


class AssignmentSection(_Section):
    # A participant unseen for this long gives their unplayed scored games back to the pool.
    release_after_min: float = Field(30.0, gt=0, le=7 * 24 * 60)


class TextSection(_Section):
    consent: str = Field(min_length=1)
    instructions: str = Field(min_length=1)
    consent_button: str = "I agree, continue"
    decline_button: str = "I do not agree"
    declined: str = "Thank you for your time. You have not joined the study and nothing about you was stored."


class CompletionSection(_Section):
    # A fixed code (e.g. the one Prolific gives); empty: each participant gets their own code.
    code: str = Field("", max_length=64)
    # Where to send participants at the end; "{code}" is replaced by their completion code.
    redirect_url: str = ""

    @field_validator("redirect_url")
    @classmethod
    def _http(cls, v: str) -> str:
        if v and not v.startswith(("https://", "http://")):
            raise ValueError(f"must start with https:// or http://, got {v!r}")
        return v


class AgentsSection(_Section):
    """The agents the humans are compared with (specs of model/agents/registry.py), e.g.
    "privileged-random", "airloc:checkpoints/synth/airloc.pt", "all:checkpoints/synth".
    Checkpoint paths are relative to the working folder or the project; a missing one is an error."""

    compare: list[str] = Field(default_factory=list, max_length=50)
    eval_list: bool = True        # also play the study split's whole fixed evaluation list
    run_on_start: bool = True     # the server computes missing agent games in the background
    seed: int = Field(0, ge=0)    # sampled agents: game g uses default_rng([seed, crc32(g.key)])

    @field_validator("compare")
    @classmethod
    def _known_specs(cls, v: list[str]) -> list[str]:
        from model.agents import registry
        from model.checkpoint import CheckpointError

        for i, text in enumerate(v):
            try:
                for spec in registry.expand([text]):
                    registry.parse_spec(spec)
            except (ValueError, FileNotFoundError, CheckpointError) as e:
                raise ValueError(f"[{i}] {text!r}: {e}") from None
        return v


class StudyDefinition(_Section):
    id: str = Field(pattern=r"^[a-z0-9][a-z0-9-]{0,39}$")
    title: str = Field(min_length=1, max_length=200)
    dataset: str = DEFAULT_DATASET            # "default", a name under datasets/, or a path
    split: str = "test"                        # scored games: this split's fixed evaluation list
    practice_split: str = "train"              # practice games: this split's list
    games: GamesSection = Field(default_factory=GamesSection)
    assignment: AssignmentSection = Field(default_factory=AssignmentSection)
    text: TextSection
    completion: CompletionSection = Field(default_factory=CompletionSection)
    agents: AgentsSection = Field(default_factory=AgentsSection)
    source: str = Field("", exclude=True)      # the file it came from (for messages)

    @field_validator("split", "practice_split")
    @classmethod
    def _known_split(cls, v: str) -> str:
        if v not in SPLITS:
            raise ValueError(f"unknown split {v!r}: splits are {', '.join(SPLITS)}")
        return v

    @model_validator(mode="after")
    def _practice_apart(self) -> "StudyDefinition":
        if self.split == self.practice_split:
            raise ValueError(f"practice_split must differ from split ({self.split!r}): practice games "
                             f"would otherwise be scored games seen in advance")
        return self


def _describe(e: ValidationError) -> str:
    lines = []
    for err in e.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling and section)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        lines.append(f"  {where}: {msg}")
    return "\n".join(lines)


def parse_study(text: str, source: str = "<study>") -> StudyDefinition:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"{source}: not valid TOML: {e}") from None
    try:
        return StudyDefinition.model_validate({**raw, "source": source})
    except ValidationError as e:
        raise StudyError(f"{source}: invalid study definition:\n{_describe(e)}") from None


def load_study(path) -> StudyDefinition:
    path = Path(path)
    if not path.is_file():
        raise StudyError(f"{path}: no such study definition file")
    return parse_study(path.read_text(encoding="utf-8"), str(path))
