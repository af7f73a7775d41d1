"""The instance's secret key: created once, shared by workers that start together."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from study import SECRET_KEY_FILE, _secret_key


@pytest.fixture(autouse=True)
def _no_env_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SECRET_KEY", raising=False)


def test_a_worker_that_finds_the_key_created_meanwhile_uses_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = _secret_key(tmp_path)
    # Another worker saw no file a moment ago and goes on to create one: it must read the
    # key that won, not fail to boot (gunicorn then stops every worker).
    monkeypatch.setattr(Path, "exists", lambda self: False)
    assert _secret_key(tmp_path) == first
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == [SECRET_KEY_FILE]
    assert (tmp_path / SECRET_KEY_FILE).stat().st_mode & 0o777 == 0o600


def test_workers_starting_together_share_one_whole_key(tmp_path: Path) -> None:
    keys: list[str] = []
    errors: list[BaseException] = []
    start = threading.Barrier(8)

    def worker() -> None:
        start.wait()
        try:
            keys.append(_secret_key(tmp_path))
        except BaseException as exc:  # noqa: BLE001 - the test reports any failure
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and len(keys) == 8
    assert len(set(keys)) == 1 and len(keys[0]) == 64
