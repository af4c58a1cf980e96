"""A checkpoint uploaded through the researcher area becomes an agent of a study, once it has
proved itself: it must be an AiRLoc checkpoint of an agent kind (agent, embedder, global),
build into an agent, and play a game of the study's dataset. Only then is it kept (under its
sha256, written atomically) and recorded in `agents`; anything else is refused with the reason.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from datetime import datetime
from pathlib import Path

from sqlalchemy.orm import Session

from app import models as m
from app.db import Database
from app.services import agent_games as ag
from app.services.studies import RESERVED_NAMES, LoadedStudy
from model import checkpoint
from model.agents import registry


class UploadError(ValueError):
    pass


def _load_checked(path: Path, filename: str) -> str:
    """The agent kind the checkpoint at `path` makes (airloc, local, global)."""
    try:
        ck = checkpoint.load(path)
    except checkpoint.CheckpointError as e:
        raise UploadError(f"{filename}: {str(e).split(': ', 1)[-1]}") from None
    kind = registry.CHECKPOINT_KIND_TO_AGENT.get(ck["kind"])
    if kind is None:
        raise UploadError(f"{filename}: a {ck['kind']!r} checkpoint is not an agent (agents load "
                          f"{', '.join(registry.CHECKPOINT_KIND_TO_AGENT)} checkpoints)")
    return kind


def _name_free(db: Session, name: str, sha: str, kind: str) -> None:
    old = db.get(m.AgentRecord, name)
    if old is not None:
        same = old.checkpoint_sha256 == sha and old.kind == kind
        raise UploadError(f"an agent named {name!r} exists already"
                          + (" (this very checkpoint)" if same else "; give this one another name"))


def add_uploaded_agent(database: Database, study: LoadedStudy, data: bytes, filename: str,
                       name: str, privileged: bool, uploads_dir: Path, now: datetime) -> m.AgentRecord:
    """Check, keep and record an uploaded agent. The slow part (loading, building, a test game)
    holds no transaction; the record is written in one short write at the end."""
    name = name.strip()
    if not data:
        raise UploadError("the file is empty")
    if name and not registry.NAME_RE.match(name):
        raise UploadError(f"name {name!r}: use letters, digits and . _ + - only (starting with a letter or digit)")
    uploads_dir = Path(uploads_dir).resolve()
    uploads_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=uploads_dir, prefix=".upload-", suffix=".partial"))
    # under the uploaded file's own name, so the agent's default name comes from it (as for `airloc eval`)
    stem = re.sub(r"[^A-Za-z0-9._+-]", "-", Path(filename).stem).strip(".-_+") or "upload"
    tmp = staging / f"{stem[:80]}.pt"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        kind = _load_checked(tmp, filename)
        if privileged and not registry.KINDS[kind].walks:
            raise UploadError(f"{filename}: a {kind} agent does not walk, so it has no privileged variant")
        sha = hashlib.sha256(data).hexdigest()
        final = uploads_dir / f"{sha}.pt"
        spec_text = f"{registry.PRIVILEGED if privileged else ''}{kind}:{tmp}" + (f"={name}" if name else "")
        try:
            spec = registry.parse_spec(spec_text)
            agent = registry.build(spec)
        except (ValueError, RuntimeError, KeyError) as e:
            raise UploadError(f"{filename}: the checkpoint does not build a {kind} agent ({e})") from None
        if agent.name.lower() in RESERVED_NAMES:
            raise UploadError(f"the name {agent.name!r} is kept for the participants; choose another")
        with database.read() as db:
            _name_free(db, agent.name, sha, spec.kind)
        if agent.needs_masks and (study.dataset.masks is None or study.dataset.building_class is None):
            raise UploadError(f"{agent.name!r} needs building masks, and dataset {study.dataset.name!r} has none")
        games = study.eval_list()
        try:     # one game of the study's data, here (this agent object is this request's own)
            ag.play_game(agent, study, games[0])
        except Exception as e:  # noqa: BLE001 - any failure to play is the reason to refuse it
            raise UploadError(f"{filename}: the agent could not play a game of dataset {study.dataset.name!r} "
                              f"({type(e).__name__}: {e})") from None
        os.replace(tmp, final)
        spec_text = f"{spec.kind}:{final}={agent.name}"
        rec = m.AgentRecord(name=agent.name, spec=spec_text, kind=spec.kind, checkpoint_path=str(final),
                            checkpoint_sha256=sha, origin="upload", study_id=study.id,
                            meta={"filename": filename[:200], "checkpoint_kind": kind}, created_at=now)
        with database.write() as db:
            _name_free(db, agent.name, sha, spec.kind)      # again: another upload may have taken it meanwhile
            db.add(rec)
        return rec
    finally:
        shutil.rmtree(staging, ignore_errors=True)
