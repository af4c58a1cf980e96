"""Study definition files (`studies/*.toml`): what a study is, validated with clear errors.

A definition is checked in two steps: `load_study(path)` checks the file on its own (keys,
types, ranges); `app.services.studies.open_study` then checks it against its dataset (splits
exist, enough games of each difficulty). Both raise `StudyError` naming the file and the key.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError, field_validator, model_validator

from model.data.dataset import SPLITS
from model.paths import PROJECT_ROOT

DEFAULT_DATASET = "default"   # the embedded synthetic data, generated on first use
SCREENSHOTS = PROJECT_ROOT / "static" / "img"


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
    # false: practice games are deleted (moves, images, the game) once practice is over (the
    # scored games begin, the participant withdraws or times out); only their number is kept
    store_practice: StrictBool = True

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
    # The picture of the game screen beside the instructions: a PNG in static/img/ (`airloc study
    # screenshot --study FILE --out static/img/NAME.png` takes one of this study's game); "" shows
    # none, better than a picture of another grid than the one the participants will play.
    screenshot: str = "game-screen.png"

    @field_validator("screenshot")
    @classmethod
    def _picture_in_static(cls, v: str) -> str:
        if not v:
            return v
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*\.png", v):
            raise ValueError(f"{v!r} is not the name of a .png file in static/img/ (letters, digits, . _ -)")
        if not (SCREENSHOTS / v).is_file():
            raise ValueError(f"no picture static/img/{v}; take one with `airloc study screenshot --out static/img/{v}`")
        return v


class CompletionSection(_Section):
    # A fixed code (e.g. the one Prolific gives); empty: each participant gets their own code.
    code: str = Field("", max_length=64)
    # Where to send participants at the end; "{code}" is replaced by their completion code.
    redirect_url: str = ""

    # true: the end page shows the code, then goes to redirect_url by itself after redirect_delay_s
    auto_redirect: StrictBool = False
    redirect_delay_s: int = Field(5, ge=0, le=120)

    @field_validator("redirect_url")
    @classmethod
    def _http(cls, v: str) -> str:
        if v and not v.startswith(("https://", "http://")):
            raise ValueError(f"must start with https:// or http://, got {v!r}")
        return v

    @model_validator(mode="after")
    def _somewhere_to_go(self) -> "CompletionSection":
        if self.auto_redirect and not self.redirect_url:
            raise ValueError("auto_redirect needs a redirect_url to go to")
        return self


class DeviceSection(_Section):
    """What the participant's screen must offer, checked on the instructions page (0 / true: no rule)."""

    min_width: int = Field(0, ge=0, le=10000)     # CSS px of the browser window (viewport)
    min_height: int = Field(0, ge=0, le=10000)
    touch: StrictBool = True                      # false: devices with a touch screen only (no mouse) are turned away
    # the page reports its viewport, screen, pixel ratio and pointer once (an event `device`)
    record: StrictBool = True

    @property
    def has_rules(self) -> bool:
        return bool(self.min_width or self.min_height or not self.touch)


Ask = Literal["off", "optional", "required"]


class QuestionnaireSection(_Section):
    """Questions after the last game: each "off" (not asked, the default), "optional" or "required"."""

    age: Ask = "off"            # age band
    gender: Ask = "off"
    maps: Ask = "off"           # experience with maps
    aerial: Ask = "off"         # ... with aerial or satellite images
    games: Ask = "off"          # ... with video or computer games
    comments: Ask = "off"       # free text
    intro: str = Field("A few questions about you. Your answers are stored with your games, without your name.",
                       max_length=2000)

    @property
    def enabled(self) -> bool:
        return any(getattr(self, q) != "off" for q in QUESTION_IDS)


QUESTION_IDS = ("age", "gender", "maps", "aerial", "games", "comments")


class ComprehensionQuestion(_Section):
    question: str = Field(min_length=1, max_length=500)
    choices: list[Annotated[str, Field(min_length=1, max_length=200)]] = Field(min_length=2, max_length=8)
    answer: str = Field(min_length=1, max_length=200)

    @model_validator(mode="after")
    def _answer_is_a_choice(self) -> "ComprehensionQuestion":
        if len(set(self.choices)) != len(self.choices):
            raise ValueError("choices must differ from each other")
        if self.answer not in self.choices:
            raise ValueError(f"answer {self.answer!r} is not one of the choices")
        return self


class ComprehensionSection(_Section):
    """Questions after the instructions; a wrong answer leads back to the instructions. None: no check."""

    questions: list[ComprehensionQuestion] = Field(default_factory=list, max_length=5)

    @property
    def enabled(self) -> bool:
        return bool(self.questions)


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
    device: DeviceSection = Field(default_factory=DeviceSection)
    questionnaire: QuestionnaireSection = Field(default_factory=QuestionnaireSection)
    comprehension: ComprehensionSection = Field(default_factory=ComprehensionSection)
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
