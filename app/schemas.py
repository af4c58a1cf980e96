"""Request and response bodies. Responses are declared field by field: FastAPI drops anything
not declared here, so a game view cannot carry more than these fields to the browser."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, StringConstraints, field_validator

from model.env.grid import ACTION_NAMES, N_ACTIONS

EVENT_KINDS = ("page_load", "reload", "focus_lost", "focus_back", "hidden", "visible", "unload",
               "game_shown", "result_shown",
               "device")     # the page's screen and pointer (issue 12); checked against the study's device rules


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class MoveIn(_In):
    step: StrictInt = Field(ge=0, le=1000, description="index of this move in the game: 0 for the first")
    action: StrictInt = Field(description="0 = up, then clockwise to 7 = up-left")
    reaction_ms: StrictFloat | StrictInt | None = Field(
        None, ge=0, le=3_600_000, description="client performance.now() from the patch shown to the input")

    @field_validator("action")
    @classmethod
    def _known(cls, v: int) -> int:
        if not 0 <= v < N_ACTIONS:
            names = ", ".join(f"{i} {n}" for i, n in enumerate(ACTION_NAMES))
            raise ValueError(f"unknown action {v}: actions are {names}")
        return v


DetailValue = Annotated[str, StringConstraints(max_length=200)] | StrictInt | Annotated[
    float, Field(allow_inf_nan=False)] | bool | None


class EventIn(_In):
    kind: Literal[EVENT_KINDS]  # type: ignore[valid-type]
    # performance.now() in the page: finite, and at most a few days
    client_ms: StrictFloat | StrictInt | None = Field(None, ge=0, le=1e9, allow_inf_nan=False)
    game: str | None = Field(None, max_length=64, description="the game's token, when on a game")
    detail: dict[Annotated[str, StringConstraints(max_length=40)], DetailValue] | None = Field(None, max_length=16)


class GridOut(BaseModel):
    rows: int
    cols: int


class SeenOut(BaseModel):
    cell: list[int]
    image: str


class GameOut(BaseModel):
    game: str                       # opaque token
    practice: bool
    status: Literal["assigned", "playing", "finished", "released"]
    number: int | None = None       # scored games: k of n
    of: int | None = None
    grid: GridOut
    max_moves: int
    time_limit_s: float | None
    moves_made: int | None = None
    moves_left: int | None = None
    time_left_ms: int | None = None
    position: list[int] | None = None
    start: list[int] | None = None
    on_area: bool | None = None
    path: list[list[int]] | None = None
    current_image: str | None = None
    current_image_data: str | None = None     # the same patch as a data: URI (no second request)
    goal_image: str | None = None
    seen: list[SeenOut] | None = None
    outcome: Literal["success", "out_of_moves", "timeout", "abandoned"] | None = None
    time_used_s: float | None = None
    repeated: bool | None = None


class SessionOut(BaseModel):
    state: str
    phase: Literal["practice", "scored", "done", "withdrawn"]
    practice_played: int
    scored_total: int
    scored_done: int
    current: GameOut | None


class ErrorOut(BaseModel):
    error: str
    detail: str
