"""Server settings: one typed object, read from arguments and AIRLOC_* environment variables.

Nothing reads settings from a global: `create_app(settings)` gets them and hands them on.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr, field_validator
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
    # Request headers (all together) and query strings above these sizes are refused (431 / 414).
    max_header_bytes: int = Field(16_384, ge=1024)
    max_query_bytes: int = Field(4096, ge=256)
    # Proxies whose X-Forwarded-For / X-Forwarded-Proto are believed (comma-separated addresses,
    # e.g. "127.0.0.1" behind a local nginx). Empty: none; the client address is the TCP peer,
    # so a header cannot change who the login throttle sees.
    trusted_proxies: str = ""

    # Threads for request handlers (per worker), and as many pooled database connections.
    # Unset: 40 on SQLite, where threads queue for the one write lock and reads must still find
    # a thread; 8 on PostgreSQL, where a handler waits on the network several times a move and
    # every return fights the others for the interpreter lock: at 400 paced participants on two
    # workers, 8 threads used a third less CPU per request than 40 (docs/study.md, fourth round).
    threads: int | None = Field(None, ge=2, le=512)

    @property
    def request_threads(self) -> int:
        if self.threads is not None:
            return self.threads
        return 40 if self.database_url.startswith("sqlite") else 8
    # A write waits at most this long for the database (then 503 with Retry-After).
    write_wait_s: float = Field(10.0, gt=0, le=120)
    # SQLite's synchronous setting. NORMAL (default, WAL mode): a committed move survives a crash
    # or kill -9 of the server (tested) and the database is never corrupted, but a power cut or OS
    # crash may lose the last commits; commits then need no fsync, which is what lets one process
    # serve a launch's arrival (docs/study.md). FULL: each commit is fsynced and survives a power
    # cut too, at a few ms per write under load. PostgreSQL keeps its own (synchronous_commit).
    sqlite_synchronous: str = Field("NORMAL", pattern="^(FULL|NORMAL)$")

    # The researcher area (/researcher). With no password set here (AIRLOC_RESEARCHER_PASSWORD),
    # one is generated at the first start, printed once, and only its hash is stored.
    researcher_user: str = "researcher"
    researcher_password: SecretStr | None = None
    researcher_session_hours: float = Field(8.0, gt=0, le=24 * 14)    # a login lasts at most this long
    researcher_idle_minutes: float = Field(60.0, gt=0, le=24 * 60)    # ... and ends after this long unused
    # Agent checkpoints uploaded through the researcher area are kept here (by their sha256).
    uploads_dir: Path = Path("var/uploads")
    upload_max_bytes: int = Field(64 * 1024 * 1024, ge=1024)
    # Torch threads for the agents' worker (0: leave torch's own setting). `airloc serve` uses 1,
    # so inference never takes both cores from the web requests.
    agent_threads: int = Field(0, ge=0, le=64)
    agent_device: str = Field("cpu", pattern="^(auto|cpu|cuda)$")   # where AiRLoc agents play (AIRLOC_AGENT_DEVICE; model/agents/registry.py reads it)
    # Play the agents' queued games in a thread of the web process (the default). Off
    # (`airloc serve --no-agent-thread`): `airloc worker` processes play them, web workers only serve.
    agent_thread: bool = True

    @field_validator("studies")
    @classmethod
    def _some_study(cls, v: list[Path]) -> list[Path]:
        if not v:
            raise ValueError("at least one study definition file is needed")
        return v

    @field_validator("researcher_password")
    @classmethod
    def _long_enough(cls, v: SecretStr | None) -> SecretStr | None:
        if v is not None and v.get_secret_value() == "":
            return None             # an empty variable means "not set"
        if v is not None and len(v.get_secret_value()) < 10:
            raise ValueError("the researcher password must have at least 10 characters")
        return v

    @field_validator("max_body_bytes")
    @classmethod
    def _positive(cls, v: int) -> int:
        if v < 1024:
            raise ValueError(f"max_body_bytes must be at least 1024, got {v}")
        return v
