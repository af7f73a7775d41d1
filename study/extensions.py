"""Flask extensions shared by the blueprints, bound to an app in create_app."""

from __future__ import annotations

from flask_limiter import Limiter
from flask_limiter.util import get_remote_address
from flask_login import LoginManager
from flask_wtf.csrf import CSRFProtect

# In-memory counters: per worker process, reset on restart (enough to blunt join floods;
# point RATELIMIT_STORAGE_URI at Redis/Memcached for a shared limit across workers).
limiter = Limiter(get_remote_address, storage_uri="memory://")
login_manager = LoginManager()
csrf = CSRFProtect()
