"""The Content-Security-Policy admits a clip CDN's origin and nothing for a relative prefix."""

from __future__ import annotations

from pathlib import Path

from study import create_app


def _csp(tmp_path: Path, prefix: str | None) -> str:
    config = {"TESTING": True, "DATABASE_URL": f"sqlite:///{tmp_path / 'csp.db'}",
              "SECRET_KEY": "test", "CLIP_URL_PREFIX": prefix}
    return str(create_app(config).config["CSP"])


def test_a_cdn_prefix_admits_its_origin_for_media(tmp_path: Path) -> None:
    csp = _csp(tmp_path, "https://cdn.example.org/main-rating/")
    assert "media-src 'self' https://cdn.example.org;" in csp


def test_a_relative_prefix_adds_no_source(tmp_path: Path) -> None:
    csp = _csp(tmp_path, "/media/")
    assert "media-src 'self';" in csp
    assert "://" not in csp
