"""`propcomm demo` build steps on a tiny clip size: studies, login, manifests; reruns reuse."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, text
from werkzeug.security import check_password_hash

from analysis.bots import flask_transport, run

pytestmark = [pytest.mark.slow, pytest.mark.render]

TINY = ("--width", "96", "--height", "54", "--fps", "4")


def build(ops: Any, env: dict[str, str]) -> tuple[str, str]:
    """Run the demo without serving; return its output and the password it printed."""
    out = ops.propcomm(env, "demo", "--no-serve", "--port", "5099", *TINY)
    found = re.search(r"login: demo@example\.org\s+password: (\S+)", out)
    assert found, out
    return out, found.group(1)


def clip_files(instance: Path) -> dict[str, tuple[int, int]]:
    """Return every rendered clip and poster with its size and modification time."""
    return {str(p.relative_to(instance)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted((instance / "clips").rglob("*")) if p.suffix in (".mp4", ".png")}


def password_hash(instance: Path) -> str:
    """Return the stored password hash of the demo login."""
    engine = create_engine(f"sqlite:///{instance / 'propcomm.db'}")
    try:
        with engine.connect() as conn:
            return str(conn.execute(text("SELECT password_hash FROM users WHERE email = "
                                         "'demo@example.org'")).scalar_one())
    finally:
        engine.dispose()


def test_the_demo_builds_once_and_reuses_everything(ops: Any, ops_env: dict[str, str]) -> None:
    instance = Path(ops_env["PROPCOMM_INSTANCE"])
    first, password = build(ops, ops_env)
    for kind in ("rating", "recognition"):
        assert f"{kind} study (created): http://127.0.0.1:5099/s/demo-{kind}" in first
        manifest = json.loads((instance / "clips" / f"demo-{kind}" / "manifest.json").read_text())
        clips = [c for c in manifest["clips"] if c["kind"] == kind]
        assert clips and all((c["width"], c["height"], c["fps"]) == (96, 54, 4) for c in clips)
        assert all((instance / "clips" / f"demo-{kind}" / c["path"]).is_file() for c in clips)
    listed = ops.propcomm(ops_env, "study", "list")
    assert re.search(r"^demo-rating\trating\topen\t", listed, re.M), listed
    assert re.search(r"^demo-recognition\trecognition\topen\t", listed, re.M), listed
    assert check_password_hash(password_hash(instance), password)
    engine = create_engine(f"sqlite:///{instance / 'propcomm.db'}")
    try:
        with engine.connect() as conn:
            studies = conn.execute(text(
                "SELECT s.consent_text, u.email FROM studies s JOIN users u "
                "ON u.id = s.owner_id")).all()
    finally:
        engine.dispose()
    # The demo account owns both studies, and their consent has no blank left.
    assert [email for _, email in studies] == ["demo@example.org"] * 2
    assert all("{" not in consent and "demo@example.org" in consent for consent, _ in studies)
    rendered = clip_files(instance)
    assert rendered

    again, new_password = build(ops, ops_env)
    assert "study (reused)" in again and "(created)" not in again
    assert clip_files(instance) == rendered, "the second run rewrote clips"
    assert ops.propcomm(ops_env, "study", "list") == listed
    # The login is reset on every run, so the old password stops working.
    assert new_password != password
    assert check_password_hash(password_hash(instance), new_password)
    assert not check_password_hash(password_hash(instance), password)

    # Each demo study can be taken: one participant walks to its first answer.
    from study import create_app
    from study.db import dispose_engine

    url = f"sqlite:///{instance / 'propcomm.db'}"
    client = create_app({"DATABASE_URL": url, "SECRET_KEY": "demo-test"}).test_client()
    for kind in ("rating", "recognition"):
        walker = ops.walker(0, f"demo-{kind}", max_answers=1)
        run(walker, flask_transport(client))
        assert walker.refusals == [] and len(walker.acked) == 1, (kind, walker.refusals)
        assert walker.state == "trials" and not walker.finished
    dispose_engine(url)
