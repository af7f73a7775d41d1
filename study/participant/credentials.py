"""Bot credentials: secrets the CLI issues so simulated participants join as such.

The public join never takes a participant's word that it is simulated. A bot sends the
secret in the HEADER below; the server keeps only its SHA-256 (BotCredential) and marks
a participant simulated when the hash matches an unrevoked credential of that study.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import Any

from sqlalchemy import Table, bindparam, select, update
from sqlalchemy.orm import Session

from study.errors import BadCredential
from study.models import BotCredential, Study, utcnow

#: The request header a simulated participant's join carries its credential in.
HEADER = "X-Propcomm-Bot-Credential"
#: The longest secret worth hashing (issued ones are 43 characters).
MAX_SECRET = 256

_CREDENTIALS: Table = BotCredential.__table__  # type: ignore[assignment]
_VALID = select(_CREDENTIALS.c.id, _CREDENTIALS.c.secret_hash).where(
    _CREDENTIALS.c.study_id == bindparam("sid"),
    _CREDENTIALS.c.secret_hash == bindparam("digest"),
    _CREDENTIALS.c.revoked_at.is_(None),
)


def digest(secret: str) -> str:
    """Return the SHA-256 hex digest a credential's secret is stored as."""
    return hashlib.sha256(secret.encode("utf-8", "surrogatepass")).hexdigest()


def issue(session: Session, study: Study, issued_by: str | None) -> str:
    """Record a new credential for `study` and return its secret (shown once; caller commits)."""
    secret = secrets.token_urlsafe(32)
    session.add(BotCredential(study_id=study.id, secret_hash=digest(secret),
                              issued_by=issued_by, created_at=utcnow()))
    session.flush()
    return secret


def revoke(session: Session, study: Study, secret: str) -> bool:
    """Revoke the credential with this secret; return whether one was still valid."""
    done = session.execute(
        update(_CREDENTIALS)
        .where(_CREDENTIALS.c.study_id == study.id,
               _CREDENTIALS.c.secret_hash == digest(secret),
               _CREDENTIALS.c.revoked_at.is_(None))
        .values(revoked_at=utcnow())
    )
    return bool(done.rowcount)  # type: ignore[attr-defined]


def verify(connection: Any, study_id: int, secret: str) -> int:
    """Return the id of the study's valid credential with this secret; BadCredential if none."""
    refused = BadCredential(
        f"the {HEADER} header is not a valid bot credential for this study (unknown, "
        "revoked or issued for another study); issue one with `propcomm bots`", header=HEADER)
    if not secret or len(secret) > MAX_SECRET:
        raise refused
    wanted = digest(secret)
    found = connection.execute(_VALID, {"sid": study_id, "digest": wanted}).first()
    # The lookup is by hash, so its timing says nothing of the secret; the comparison
    # is constant-time all the same.
    if found is None or not hmac.compare_digest(found.secret_hash, wanted):
        raise refused
    return int(found.id)


def issue_for(database_url: str, slug: str, issued_by: str | None) -> str:
    """Issue a credential for the study `slug` in a database and return its secret."""
    from study.db import session_factory
    from study.studies import find_study

    with session_factory(database_url)() as session, session.begin():
        return issue(session, find_study(session, slug), issued_by)
