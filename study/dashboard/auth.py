"""Experimenter accounts: hashed passwords, login and logout."""

from __future__ import annotations

from flask import Blueprint, current_app, flash, redirect, render_template, request, url_for
from flask.typing import ResponseReturnValue
from flask_login import login_user, logout_user
from flask_wtf import FlaskForm
from sqlalchemy import select
from sqlalchemy.orm import Session
from werkzeug.security import check_password_hash, generate_password_hash
from wtforms import EmailField, PasswordField
from wtforms.validators import DataRequired, Length

from study.extensions import limiter, login_manager
from study.models import User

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
    return user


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
        if len(password) < MIN_PASSWORD:
            raise ValueError(f"the password must have at least {MIN_PASSWORD} characters")
        user.password_hash = generate_password_hash(password)
        session.flush()
    return False


@login_manager.user_loader
def _load_user(user_id: str) -> User | None:
    """Return the logged-in user for the session cookie."""
    factory = current_app.extensions["propcomm.read_sessions"]
    with factory() as session:
        return session.get(User, int(user_id)) if user_id.isdigit() else None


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
        if user is not None and check_password_hash(user.password_hash, form.password.data or ""):
            login_user(user)
            target = request.args.get("next", "")
            # Only local paths, so the login page cannot bounce anyone off-site.
            if not target.startswith("/") or target.startswith("//"):
                target = url_for("dashboard.index")
            return redirect(target)
        flash("Wrong email or password.", "error")
    return render_template("dashboard/login.html", form=form)


@bp.post("/logout")
def logout() -> ResponseReturnValue:
    """Log out (a POST with a CSRF token, so no page can log anyone out)."""
    logout_user()
    return redirect(url_for("auth.login"))
