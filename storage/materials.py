"""Materials are the ``material.mtqm`` outputs of succeeded ``fit`` jobs; shares link to them."""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from storage.errors import NotFound as NotFound  # re-exported: `matrepo.NotFound` is the same class
from storage.models import Artifact, Job, JobState, Share

PACKAGE = "material.mtqm"
REPORT = "report.json"
FIT_KIND = "fit"


def _materials(capture_id: str | None = None):  # type: ignore[no-untyped-def]
    q = (select(Job, Artifact).join(Artifact, Artifact.job_id == Job.id)
         .where(Job.kind == FIT_KIND, Job.state == JobState.SUCCEEDED, Artifact.name == PACKAGE))
    return q.where(Job.capture_id == capture_id) if capture_id else q


def list_materials(session: Session, capture_id: str | None = None, limit: int = 50,
                   offset: int = 0) -> tuple[list[tuple[Job, Artifact]], int]:
    q = _materials(capture_id)
    total = int(session.scalar(select(func.count()).select_from(q.subquery())) or 0)
    rows = session.execute(q.order_by(Job.finished_at.desc()).limit(limit).offset(offset)).all()
    return [(j, a) for j, a in rows], total


def get_material(session: Session, job_id: str) -> tuple[Job, Artifact]:
    row = session.execute(_materials().where(Job.id == job_id)).first()
    if row is None:
        raise NotFound("material", job_id)
    return row[0], row[1]


def artifact(session: Session, job_id: str, name: str) -> Artifact | None:
    return session.scalar(select(Artifact).where(Artifact.job_id == job_id, Artifact.name == name))


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def create_share(session: Session, job_id: str) -> tuple[Share, str]:
    get_material(session, job_id)
    secret = secrets.token_urlsafe(32)
    share = Share(job_id=job_id, secret_sha256=_digest(secret))
    session.add(share)
    session.flush()
    return share, secret


def resolve_share(session: Session, secret: str) -> str | None:
    share = session.scalar(select(Share).where(Share.secret_sha256 == _digest(secret)))
    return None if share is None or share.revoked else share.job_id


def list_shares(session: Session, job_id: str) -> list[Share]:
    return list(session.scalars(select(Share).where(Share.job_id == job_id).order_by(Share.created_at)))


def revoke_share(session: Session, job_id: str, share_id: str) -> bool:
    res = session.execute(update(Share).where(Share.id == share_id, Share.job_id == job_id)
                          .values(revoked=True))
    return res.rowcount == 1  # type: ignore[attr-defined]
