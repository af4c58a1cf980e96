"""The researcher's login: one account, a scrypt hash, expiring sessions, CSRF tokens.

- The password comes from the settings (AIRLOC_RESEARCHER_PASSWORD), or is generated at the
  first start, printed once, and only its scrypt hash is stored (`researcher_credentials`).
- A login makes a session: the browser holds a random secret in an HttpOnly, SameSite=Strict
  cookie limited to /researcher; the database keeps its SHA-256, the session's CSRF token and
  its expiry (an absolute lifetime and an idle limit).
- Every form and every state-changing API call must carry the session's CSRF token (forms: a
  hidden `csrf` field; scripts: an `X-CSRF-Token` header). The login form itself is protected
  by a double-submit token (a cookie and a field that must match).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from collections import defaultdict, deque
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from app import models as m
from app.settings import Settings

COOKIE = "airloc_researcher"
LOGIN_COOKIE = "airloc_researcher_login"
SCRYPT = {"n": 2 ** 14, "r": 8, "p": 1}
MAX_FAILURES, FAILURE_WINDOW_S = 8, 300.0


def hash_password(password: str, salt: bytes | None = None) -> str:
    salt = salt or secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, dklen=32, **SCRYPT)
    return f"scrypt${SCRYPT['n']}${SCRYPT['r']}${SCRYPT['p']}${salt.hex()}${digest.hex()}"


def check_password(password: str, stored: str) -> bool:
    try:
        algo, n, r, p, salt, digest = stored.split("$")
    except ValueError:
        return False
    if algo != "scrypt":
        return False
    got = hashlib.scrypt(password.encode(), salt=bytes.fromhex(salt), n=int(n), r=int(r), p=int(p), dklen=32)
    return hmac.compare_digest(got.hex(), digest)


def sha256(s: str) -> str:
    return hashlib.sha256(s.encode()).hexdigest()


@dataclass(frozen=True)
class Credentials:
    username: str
    password_hash: str
    source: str                   # settings | database | generated
    generated_password: str | None = None   # only right after it was generated (printed once)


def bootstrap(db: Session, settings: Settings, now: datetime) -> Credentials:
    """The researcher's credentials: from the settings, else the stored hash, else a new random
    password (its hash stored; the password itself handed back once, to be printed)."""
    user = settings.researcher_user
    if settings.researcher_password is not None:
        return Credentials(user, hash_password(settings.researcher_password.get_secret_value()), "settings")
    row = db.get(m.ResearcherCredential, user)
    if row is not None:
        return Credentials(user, row.password_hash, "database")
    password = secrets.token_urlsafe(15)
    row = m.ResearcherCredential(username=user, password_hash=hash_password(password), created_at=now)
    db.add(row)
    db.flush()
    return Credentials(user, row.password_hash, "generated", password)


def reset_password(db: Session, username: str, now: datetime, password: str | None = None) -> str:
    """Replace the stored password (a new random one unless given) and end every session."""
    password = password or secrets.token_urlsafe(15)
    row = db.get(m.ResearcherCredential, username)
    if row is None:
        db.add(m.ResearcherCredential(username=username, password_hash=hash_password(password), created_at=now))
    else:
        row.password_hash, row.created_at = hash_password(password), now
    db.execute(delete(m.ResearcherSession))
    return password


class FailedLogins:
    """Slows down password guessing: a client with too many recent failures must wait."""

    def __init__(self, limit: int = MAX_FAILURES, window_s: float = FAILURE_WINDOW_S):
        self.limit, self.window_s = limit, window_s
        self._fails: dict[str, deque] = defaultdict(deque)

    def blocked(self, client: str) -> bool:
        q = self._fails[client]
        while q and time.monotonic() - q[0] > self.window_s:
            q.popleft()
        return len(q) >= self.limit

    def failed(self, client: str) -> None:
        self._fails[client].append(time.monotonic())

    def succeeded(self, client: str) -> None:
        self._fails.pop(client, None)


def login(db: Session, creds: Credentials, settings: Settings, username: str, password: str,
          now: datetime) -> str | None:
    """A new session's cookie secret for the right username and password, else None."""
    stored = creds.password_hash
    if creds.source != "settings":          # read it afresh: `airloc study password` may have changed it
        row = db.get(m.ResearcherCredential, creds.username)
        stored = row.password_hash if row is not None else stored
    user_ok = hmac.compare_digest(username.encode(), creds.username.encode())
    pass_ok = check_password(password, stored)     # always run: no timing hint on the user
    if not (user_ok and pass_ok):
        return None
    secret = secrets.token_urlsafe(32)
    db.execute(delete(m.ResearcherSession).where(m.ResearcherSession.expires_at < now))
    db.add(m.ResearcherSession(token_hash=sha256(secret), username=creds.username, csrf_token=secrets.token_urlsafe(32),
                               created_at=now, last_seen_at=now,
                               expires_at=now + timedelta(hours=settings.researcher_session_hours)))
    return secret


def session_for(db: Session, settings: Settings, secret: str | None, now: datetime) -> m.ResearcherSession | None:
    """The live session of this cookie (its last-seen time updated), or None if absent or expired."""
    if not secret or len(secret) > 100:
        return None
    s = db.get(m.ResearcherSession, sha256(secret))
    if s is None:
        return None
    if now >= s.expires_at or now - s.last_seen_at > timedelta(minutes=settings.researcher_idle_minutes):
        db.delete(s)
        return None
    s.last_seen_at = now
    return s


def logout(db: Session, secret: str | None) -> None:
    if secret and len(secret) <= 100:
        db.execute(delete(m.ResearcherSession).where(m.ResearcherSession.token_hash == sha256(secret)))


def csrf_ok(session: m.ResearcherSession, token: str | None) -> bool:
    return bool(token) and hmac.compare_digest(token.encode(), session.csrf_token.encode())


def active_sessions(db: Session, now: datetime) -> int:
    return len(db.scalars(select(m.ResearcherSession.token_hash).where(m.ResearcherSession.expires_at > now)).all())
