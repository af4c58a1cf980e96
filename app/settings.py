"""Server settings: one typed object, read from arguments and AIRLOC_* environment variables.

Nothing reads settings from a global: `create_app(settings)` gets them and hands them on.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from model.paths import PROJECT_ROOT

DEFAULT_STUDY = PROJECT_ROOT / "studies" / "demo.toml"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="AIRLOC_", extra="forbid")

    # SQLite file under ./var by default; any SQLAlchemy URL works (e.g. postgresql+psycopg://...).
    database_url: str = "sqlite:///var/airloc.sqlite"
    # Study definition files served by this instance (entry link: /s/<study id>).
    studies: list[Path] = Field(default_factory=lambda: [DEFAULT_STUDY])
    host: str = "127.0.0.1"
    port: int = 8000
    # Request bodies above this size are refused with 413 before they are parsed.
    max_body_bytes: int = 16_384
    # Set when served over HTTPS, so the participant cookie is never sent in clear.
    cookie_secure: bool = False

    @field_validator("studies")
    @classmethod
    def _some_study(cls, v: list[Path]) -> list[Path]:
        if not v:
            raise ValueError("at least one study definition file is needed")
        return v

    @field_validator("max_body_bytes")
    @classmethod
    def _positive(cls, v: int) -> int:
        if v < 1024:
            raise ValueError(f"max_body_bytes must be at least 1024, got {v}")
        return v
