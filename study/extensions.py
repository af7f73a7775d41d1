"""Flask extensions shared by the blueprints, bound to an app in create_app."""

from __future__ import annotations

from flask import Flask, has_request_context, request
from flask.sessions import SecureCookieSessionInterface
from flask_limiter import Limiter
from flask_limiter.util import get_remote_address
from flask_login import LoginManager
from flask_wtf.csrf import CSRFProtect

# In-memory counters: per worker process, reset on restart (enough to blunt join floods;
# point RATELIMIT_STORAGE_URI at Redis/Memcached for a shared limit across workers).
limiter = Limiter(get_remote_address, storage_uri="memory://")
login_manager = LoginManager()
csrf = CSRFProtect()


class _SessionCookies(SecureCookieSessionInterface):
    """Session cookies marked Secure when configured so, or when the request came over https."""

    def get_cookie_secure(self, app: Flask) -> bool:
        """Tell whether this response's session cookie is Secure."""
        return bool(app.config["SESSION_COOKIE_SECURE"]) or (
            has_request_context() and request.is_secure
        )


def secure_cookies(app: Flask) -> None:
    """Mark session cookies Secure for an https public URL and for every https request."""
    if str(app.config.get("PUBLIC_URL") or "").lower().startswith("https://"):
        app.config["SESSION_COOKIE_SECURE"] = True
    app.session_interface = _SessionCookies()
