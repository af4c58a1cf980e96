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
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, func, select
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


class LoginThrottle:
    """Slows down password guessing, with its counts in the database (shared by every worker).

    A client address with `per_client` recent failures must wait; so must the account after
    `per_account` failures from all addresses together (so rotating addresses does not help a
    guesser), but the client that last logged in successfully is exempt from the account limit,
    so a flood from elsewhere cannot lock the researcher out of their own browser. The client
    address is the TCP peer unless the server was told which proxies to trust (settings)."""

    def __init__(self, per_client: int = MAX_FAILURES, per_account: int = 10 * MAX_FAILURES,
                 window_s: float = FAILURE_WINDOW_S):
        self.per_client, self.per_account, self.window_s = per_client, per_account, window_s

    def blocked(self, db: Session, username: str, client: str, now: datetime) -> str | None:
        since = now - timedelta(seconds=self.window_s)
        fails = select(func.count()).select_from(m.LoginAttempt).where(m.LoginAttempt.at >= since,
                                                                       m.LoginAttempt.ok.is_(False))
        if db.scalar(fails.where(m.LoginAttempt.client == client)) >= self.per_client:
            return "client"
        trusted = db.scalar(select(m.LoginAttempt.client).where(m.LoginAttempt.username == username,
                                                                m.LoginAttempt.ok.is_(True)))
        if trusted == client:
            return None
        if db.scalar(fails.where(m.LoginAttempt.username == username)) >= self.per_account:
            return "account"
        return None

    def failed(self, db: Session, username: str, client: str, now: datetime) -> None:
        db.execute(delete(m.LoginAttempt).where(m.LoginAttempt.ok.is_(False),
                                                m.LoginAttempt.at < now - timedelta(seconds=self.window_s)))
        db.add(m.LoginAttempt(username=username[:64], client=client[:64], ok=False, at=now))

    def succeeded(self, db: Session, username: str, client: str, now: datetime) -> None:
        db.execute(delete(m.LoginAttempt).where(
            (m.LoginAttempt.client == client) | ((m.LoginAttempt.username == username) & m.LoginAttempt.ok)))
        db.add(m.LoginAttempt(username=username[:64], client=client[:64], ok=True, at=now))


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


def live_session(database, settings: Settings, secret: str | None, now: datetime) -> bool:
    """Whether `secret` names a live researcher session (read-only: the body limit's check)."""
    if not secret or len(secret) > 100:
        return False
    with database.read() as db:
        s = db.get(m.ResearcherSession, sha256(secret))
        return s is not None and now < s.expires_at and \
            now - s.last_seen_at <= timedelta(minutes=settings.researcher_idle_minutes)


def logout(db: Session, secret: str | None) -> None:
    if secret and len(secret) <= 100:
        db.execute(delete(m.ResearcherSession).where(m.ResearcherSession.token_hash == sha256(secret)))


def csrf_ok(session: m.ResearcherSession, token: str | None) -> bool:
    return bool(token) and hmac.compare_digest(token.encode(), session.csrf_token.encode())


def active_sessions(db: Session, now: datetime) -> int:
    return len(db.scalars(select(m.ResearcherSession.token_hash).where(m.ResearcherSession.expires_at > now)).all())
