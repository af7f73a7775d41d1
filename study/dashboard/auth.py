"""Experimenter accounts: hashed passwords, login and logout."""

from __future__ import annotations

import functools
import secrets
from urllib.parse import unquote, urlsplit

from flask import Blueprint, current_app, flash, redirect, render_template, request, url_for
from flask.typing import ResponseReturnValue
from flask_login import current_user, login_user, logout_user
from flask_wtf import FlaskForm
from sqlalchemy import select, update
from sqlalchemy.orm import Session
from werkzeug.security import check_password_hash, generate_password_hash
from wtforms import EmailField, PasswordField
from wtforms.validators import DataRequired, Length

from study.extensions import limiter, login_manager
from study.models import Study, User

bp = Blueprint("auth", __name__, url_prefix="/dashboard")
login_manager.login_view = "auth.login"
MIN_PASSWORD = 8


class LoginForm(FlaskForm):
    """Email and password."""

    email = EmailField("Email", validators=[DataRequired(), Length(max=254)])
    password = PasswordField("Password", validators=[DataRequired(), Length(max=512)])


def create_user(session: Session, email: str, password: str) -> User:
    """Create an experimenter account with a hashed password."""
    email = email.strip().lower()
    if "@" not in email or len(email) > 254:
        raise ValueError(f"{email!r} is not an email address")
    if len(password) < MIN_PASSWORD:
        raise ValueError(f"the password must have at least {MIN_PASSWORD} characters")
    if session.scalars(select(User).where(User.email == email)).first() is not None:
        raise ValueError(f"a user {email!r} already exists")
    user = User(email=email, password_hash=generate_password_hash(password))
    session.add(user)
    session.flush()
    # Studies made before any account existed belong to the first one (as migration 0008).
    session.execute(update(Study).where(Study.owner_id.is_(None)).values(owner_id=user.id))
    return user


@functools.cache
def _dummy_hash() -> str:
    """Return a hash to check when the email is unknown: a miss costs what a wrong password does."""
    return generate_password_hash(secrets.token_hex(16))


def end_sessions(user: User) -> None:
    """End every dashboard session the user has open, on any device."""
    user.session_generation = (user.session_generation or 0) + 1


def set_password(session: Session, email: str, password: str) -> None:
    """Give an experimenter a new password and end their open sessions."""
    if len(password) < MIN_PASSWORD:
        raise ValueError(f"the password must have at least {MIN_PASSWORD} characters")
    user = session.scalars(select(User).where(User.email == email.strip().lower())).first()
    if user is None:
        raise ValueError(f"no user {email.strip().lower()!r}")
    user.password_hash = generate_password_hash(password)
    end_sessions(user)
    session.flush()


def ensure_user(session: Session, email: str, password: str, reset: bool = False) -> bool:
    """Create an experimenter account unless it exists; return whether it was created.

    With `reset`, an existing account gets `password` instead (checked as for a new one).
    """
    email = email.strip().lower()
    user = session.scalars(select(User).where(User.email == email)).first()
    if user is None:
        create_user(session, email, password)
        return True
    if reset:
        set_password(session, email, password)
    return False


def session_id(user: User) -> str:
    """Return the id a session cookie carries: the user and their session generation."""
    return f"{user.id}:{user.session_generation or 0}"


class _Identity:
    """The user as login_user sees it: the cookie's id carries the session generation."""

    def __init__(self, user: User) -> None:
        self.user = user
        self.is_active = True
        self.is_authenticated = True
        self.is_anonymous = False

    def get_id(self) -> str:
        """Return the session id of the user."""
        return session_id(self.user)


@login_manager.user_loader
def _load_user(user_id: str) -> User | None:
    """Return the logged-in user, unless the cookie is from an ended generation."""
    uid, _, generation = user_id.partition(":")
    if not (uid.isdigit() and generation.isdigit()):
        return None
    factory = current_app.extensions["propcomm.read_sessions"]
    with factory() as session:
        user = session.get(User, int(uid))
    if user is None or (user.session_generation or 0) != int(generation):
        return None
    return user


def safe_next(target: str) -> str | None:
    """Return `target` if it is a path on this site, else None."""
    # Checked as given and once more decoded, since a proxy or a later redirect may decode it.
    return target if _same_site(target) and _same_site(unquote(target)) else None


def _same_site(target: str) -> bool:
    """Tell whether a URL is a path on this site and nothing a browser reads otherwise."""
    # Browsers drop tabs and newlines from URLs and read a backslash as a slash, so
    # "/<tab>/host" and "/<backslash>host" lead to other hosts: any such character is refused.
    if not target.startswith("/") or "\\" in target:
        return False
    if any(ord(c) < 32 or ord(c) == 127 for c in target):
        return False
    parts = urlsplit(target)
    return not (target.startswith("//") or parts.scheme or parts.netloc)


@bp.route("/login", methods=["GET", "POST"])
@limiter.limit("20 per minute", methods=["POST"])
def login() -> ResponseReturnValue:
    """Log an experimenter in."""
    form = LoginForm()
    if form.validate_on_submit():
        factory = current_app.extensions["propcomm.read_sessions"]
        with factory() as session:
            email = (form.email.data or "").strip().lower()
            user = session.scalars(select(User).where(User.email == email)).first()
        # Hashed whether or not the email is known: the reply takes as long either way.
        good = check_password_hash(user.password_hash if user else _dummy_hash(),
                                   form.password.data or "")
        if user is not None and good:
            login_user(_Identity(user))
            # Only paths on this site, so the login page cannot bounce anyone off it.
            return redirect(safe_next(request.args.get("next", ""))
                            or url_for("dashboard.index"))
        flash("Wrong email or password.", "error")
    return render_template("dashboard/login.html", form=form)


@bp.post("/logout")
def logout() -> ResponseReturnValue:
    """Log out everywhere (a POST with a CSRF token, so no page can log anyone out)."""
    if current_user.is_authenticated:
        with current_app.extensions["propcomm.sessions"]() as session, session.begin():
            user = session.get(User, current_user.id)
            if user is not None:
                end_sessions(user)
    logout_user()
    return redirect(url_for("auth.login"))
