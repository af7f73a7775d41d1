"""One identity per participant, and `simulated` only from a credential the CLI issues.

A known external id resumes only with proof (the stored token, or the same recruiter
session id); a lab participant is never reachable online; a closed study refuses before
any lookup; a bot is simulated only with a valid credential of its study. Every refusal
hands out nothing and stores nothing, read back from the database (both backends).
"""

from __future__ import annotations

from typing import Any

import pytest
from flask.testing import FlaskClient
from sqlalchemy import select, update

from study.db import session_factory
from study.models import BotCredential, Participant, Study
from study.participant import credentials
from study.participant.assignment import ALREADY_STARTED

from .test_api import stored, walk

API = "/api/v1"


def post_join(client: FlaskClient, slug: str, headers: dict[str, str] | None = None,
              **body: Any) -> Any:
    """Send a join and return the reply."""
    return client.post(f"{API}/studies/{slug}/participants", json=body, headers=headers or {})


def people(url: str) -> list[tuple[str, bool, int | None, str | None]]:
    """Return every participant's token, simulated flag, credential and lease end."""
    with session_factory(url)() as s:
        return [(p.token, p.simulated, p.bot_credential_id, str(p.lease_expires_at))
                for p in s.scalars(select(Participant).order_by(Participant.id))]


def issue(url: str, slug: str) -> str:
    """Issue a bot credential for a study and return its secret."""
    with session_factory(url)() as s, s.begin():
        study = s.scalars(select(Study).where(Study.slug == slug)).one()
        return credentials.issue(s, study, "tests@example.org")


def refused_409(reply: Any) -> None:
    """Assert a join was refused as an already-started participant, handing out nothing."""
    body = reply.get_json()
    assert reply.status_code == 409, body
    assert body["error"] == ALREADY_STARTED and body["field"] == "external_id"
    assert not {"token", "row", "completion_code"} & set(body)


def test_a_known_external_id_resumes_only_with_its_token(client, db_url, new_study,
                                                          rating_manifest):
    slug = new_study("rating", rating_manifest)
    first = post_join(client, slug, external_id="P-1")
    assert first.status_code == 201
    token = first.get_json()["token"]
    before = people(db_url)
    refused_409(post_join(client, slug, external_id="P-1"))
    refused_409(post_join(client, slug, external_id="P-1", token=token[:-1] + "x"))
    other = post_join(client, slug).get_json()["token"]
    # Another participant's token proves nothing about this one.
    refused_409(post_join(client, slug, external_id="P-1", token=other))
    assert people(db_url)[:1] == before  # not even the lease was extended
    again = post_join(client, slug, external_id="P-1", token=token)
    assert (again.status_code, again.get_json()["token"]) == (200, token)


def test_the_same_recruiter_session_id_is_proof_another_is_not(client, db_url, new_study,
                                                               rating_manifest):
    slug = new_study("rating", rating_manifest)
    ids = {"external_id": "PROLIFIC-9", "study_id": "S1", "session_id": "SESSION-A"}
    token = post_join(client, slug, **ids).get_json()["token"]
    back = post_join(client, slug, **ids)
    assert (back.status_code, back.get_json()["token"]) == (200, token)
    before = stored(db_url)
    refused_409(post_join(client, slug, **{**ids, "session_id": "SESSION-B"}))
    refused_409(post_join(client, slug, external_id="PROLIFIC-9", study_id="S1"))
    assert stored(db_url) == before


def test_a_participant_without_a_session_id_never_matches_one(client, db_url, new_study,
                                                              rating_manifest):
    slug = new_study("rating", rating_manifest)
    assert post_join(client, slug, external_id="E").status_code == 201
    refused_409(post_join(client, slug, external_id="E", session_id="ANY"))
    assert stored(db_url)[0] == 1


def test_a_lab_participant_is_never_reachable_online(client, db_url, new_study,
                                                     rating_manifest):
    from study.lab.sessions import start as start_lab

    slug = new_study("rating", rating_manifest)
    with session_factory(db_url)() as s, s.begin():
        lab, _ = start_lab(s, slug, "table-3", created_by="lab@example.org")
        token = s.get(Participant, lab.participant_id).token
    before = people(db_url)
    refused_409(post_join(client, slug, external_id="table-3"))
    # Not even with the lab participant's own token: the tablet has its own page.
    refused_409(post_join(client, slug, external_id="table-3", token=token))
    assert people(db_url) == before


def test_a_closed_study_refuses_before_any_lookup(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = post_join(client, slug, external_id="back").get_json()["token"]
    with session_factory(db_url)() as s, s.begin():
        s.execute(update(Study).values(state="closed"))
    before = people(db_url)
    for body in ({"external_id": "back", "token": token}, {"external_id": "back"}, {}):
        reply = post_join(client, slug, **body)
        assert reply.status_code == 403 and "not open" in reply.get_json()["error"], body
        assert "token" not in reply.get_json()
    assert people(db_url) == before
    # The participant's own token still works: they finish through their pages.
    assert client.get(f"{API}/participants/{token}").status_code == 200


def test_a_completion_code_goes_only_to_its_own_token(client, db_url, new_study,
                                                      rating_manifest):
    slug = new_study("rating", rating_manifest)
    token, _ = walk(client, slug, external_id="DONE-1")
    code = client.get(f"{API}/participants/{token}").get_json()["completion_code"]
    assert code
    refused = post_join(client, slug, external_id="DONE-1")
    refused_409(refused)
    assert code not in refused.get_data(as_text=True)
    # A newcomer's state carries no code.
    newcomer = post_join(client, slug).get_json()["token"]
    assert client.get(f"{API}/participants/{newcomer}").get_json()["completion_code"] is None


def test_the_public_join_refuses_simulated(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    before = stored(db_url)
    for value in (True, False, "yes"):
        reply = post_join(client, slug, simulated=value)
        body = reply.get_json()
        assert (reply.status_code, body["field"]) == (422, "simulated"), body
        assert credentials.HEADER in body["error"]
    assert stored(db_url) == before


def test_a_valid_credential_makes_a_simulated_participant(client, db_url, new_study,
                                                          rating_manifest):
    slug = new_study("rating", rating_manifest)
    secret = issue(db_url, slug)
    bot = post_join(client, slug, {credentials.HEADER: secret}).get_json()["token"]
    person = post_join(client, slug).get_json()["token"]
    with session_factory(db_url)() as s:
        cred = s.scalars(select(BotCredential)).one()
        # Only the hash is stored; the secret was shown once.
        assert cred.secret_hash == credentials.digest(secret) and secret not in cred.secret_hash
        assert cred.issued_by == "tests@example.org"
        flags = {p.token: (p.simulated, p.bot_credential_id)
                 for p in s.scalars(select(Participant))}
    assert flags == {bot: (True, cred.id), person: (False, None)}


@pytest.mark.parametrize("which", ["unknown", "other study", "revoked", "empty"])
def test_an_invalid_credential_is_403_naming_the_header(client, db_url, new_study,
                                                        rating_manifest, which):
    slug = new_study("rating", rating_manifest)
    other = new_study("rating", rating_manifest, slug="other-study")
    secret = {"unknown": "not-a-credential", "empty": "",
              "other study": issue(db_url, other), "revoked": issue(db_url, slug)}[which]
    if which == "revoked":
        with session_factory(db_url)() as s, s.begin():
            study = s.scalars(select(Study).where(Study.slug == slug)).one()
            assert credentials.revoke(s, study, secret)
    before = stored(db_url)
    reply = post_join(client, slug, {credentials.HEADER: secret}, external_id="B-1")
    body = reply.get_json()
    assert reply.status_code == 403, body
    assert body["header"] == credentials.HEADER and credentials.HEADER in body["error"]
    assert stored(db_url) == before
