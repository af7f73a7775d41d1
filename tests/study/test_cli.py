"""Study command line: users, create (with consent file and prompts), open/close, export."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from click.testing import CliRunner
from sqlalchemy import func, select

from study.cli import study_group, user_group
from study.db import session_factory
from study.models import Study, User
from study.participant.service import VIEWING_TOLERANCE_S
from study.studies import EXCLUSION_DEFAULTS

#: What fills the default consent's blanks; `run` adds it to a `study create` without any.
FILLED = ["--researcher", "Dr Ada Example", "--institution", "Example University",
          "--contact", "ada@example.org", "--retention", "five years"]


def run(group, args: list[str], url: str, stdin: str | None = None):
    """Invoke a command group against a database and return the result."""
    if group is study_group and args[:1] == ["create"] and not set(args) & {
            "--researcher", "--draft-consent", "--consent-file"}:
        args = [*args, *FILLED]
    return CliRunner().invoke(group, [*args, "--database-url", url], input=stdin)


def studies(url: str) -> int:
    with session_factory(url)() as s:
        return int(s.scalar(select(func.count()).select_from(Study)) or 0)


def test_user_create_reads_the_password_from_stdin(sqlite_url):
    r = run(user_group, ["create", "Lab@Example.org"], sqlite_url, stdin="long enough pw\n")
    assert r.exit_code == 0 and "created user lab@example.org" in r.output
    r = run(user_group, ["create", "x@example.org"], sqlite_url, stdin="short\n")
    assert r.exit_code != 0 and "at least 8 characters" in r.output
    with session_factory(sqlite_url)() as s:
        users = list(s.scalars(select(User)))
    assert [u.email for u in users] == ["lab@example.org"]
    assert users[0].password_hash != "long enough pw"


def test_study_create_with_consent_file_prompts_and_warning(sqlite_url, rating_manifest, tmp_path):
    consent = tmp_path / "consent.txt"
    consent.write_text("First paragraph.\n\nSecond paragraph.\n", encoding="utf-8")
    r = run(
        study_group,
        [
            "create",
            "--kind",
            "rating",
            "--slug",
            "pilot",
            "--clips",
            str(rating_manifest),
            "--planned-n",
            "10",
            "--consent-file",
            str(consent),
            "--prompt",
            "What helped?",
            "--prompt",
            "What confused you?",
            "--base-url",
            "https://lab.example/",
        ],
        sqlite_url,
    )
    assert r.exit_code == 0, r.output
    assert "6 trials, 6 design rows" in r.output and "https://lab.example/s/pilot" in r.output
    assert "planned N (10) is not a multiple" in r.output
    with session_factory(sqlite_url)() as s:
        study = s.scalars(select(Study)).one()
        assert study.consent_text == "First paragraph.\n\nSecond paragraph."
        assert study.post_prompts == ["What helped?", "What confused you?"]
    assert (
        run(study_group, ["close", "pilot"], sqlite_url).output.strip() == "study 'pilot' is closed"
    )
    listing = run(study_group, ["list"], sqlite_url).output
    assert listing.startswith("pilot\trating\tclosed\t0 joined\t0 completed\t6 rows")


def test_study_create_errors_name_the_setting_and_store_nothing(sqlite_url, rating_manifest):
    base = ["create", "--slug", "s1", "--clips", str(rating_manifest)]
    cases = [
        (["--kind", "ratin"], "did you mean 'rating'?"),
        (["--kind", "rating", "--properties", "hot,smely"], "did you mean 'smelly'?"),
        (["--kind", "recognition"], "no recognition clips"),
        (["--kind", "rating", "--lease-minutes", "0"], "lease_minutes"),
        (
            ["--kind", "rating", *[a for i in range(11) for a in ("--prompt", f"q{i}")]],
            "at most 10 post-study prompts",
        ),
    ]
    for extra, message in cases:
        r = run(study_group, [*base, *extra], sqlite_url)
        assert r.exit_code != 0 and message in r.output, (extra, r.output)
    assert run(study_group, ["open", "nope"], sqlite_url).exit_code != 0
    assert studies(sqlite_url) == 0


def test_study_export_writes_the_tables_and_settings(sqlite_url, rating_manifest, tmp_path):
    run(
        study_group,
        ["create", "--kind", "rating", "--slug", "exp", "--clips", str(rating_manifest)],
        sqlite_url,
    )
    out = tmp_path / "out"
    r = run(study_group, ["export", "--slug", "exp", "--out", str(out)], sqlite_url)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == [
        "codebook.csv",
        "participants.csv",
        "ratings.csv",
        "stimuli.csv",
        "study.json",
    ]
    settings = json.loads((out / "study.json").read_text())
    assert settings.items() >= {
        "schema_version": 1, "kind": "propcomm.study-export", "slug": "exp",
        "study_kind": "rating", "viewing_tolerance_s": VIEWING_TOLERANCE_S,
        "exclusion_policy": EXCLUSION_DEFAULTS, "catch_trials": 0, "offer_groups": None,
        "language": "en", "interview_questions": [],
    }.items()
    # What participants were shown: the default consent with its blanks filled.
    assert "run by Dr Ada Example at Example University" in json.dumps(settings)
    with (out / "codebook.csv").open() as fh:
        documented = {(row["file"], row["column"]) for row in csv.DictReader(fh)}
    for name in ("ratings.csv", "participants.csv", "stimuli.csv"):
        header = (out / name).read_text().splitlines()[0].split(",")
        assert {(name, column) for column in header} <= documented, name
    r = run(study_group, ["export", "--slug", "exq", "--out", str(tmp_path / "x")], sqlite_url)
    assert r.exit_code != 0 and "did you mean 'exp'?" in r.output
    assert not Path(tmp_path / "x").exists()


def test_exclusion_policy_file_is_checked_and_stored(sqlite_url, rating_manifest, tmp_path):
    base = ["create", "--kind", "rating", "--clips", str(rating_manifest)]
    policy = tmp_path / "policy.json"
    cases = [
        ({"min_rt_ms": 300, "min_watched": 0.9}, "'min_watched' is not a rule"),
        ({"min_rt_ms": 300, "min_watched": 0.9}, "did you mean 'min_watched_fraction'?"),
        ({"min_watched_fraction": 1.5}, "min_watched_fraction must be a number from 0 to 1"),
        ({"max_playback_errors": -1}, "max_playback_errors must be a non-negative integer"),
        ({"catch_trials": "yes"}, "catch_trials must be true or false"),
        (["min_rt_ms"], "must be a JSON object"),
    ]
    for body, message in cases:
        policy.write_text(json.dumps(body))
        r = run(study_group, [*base, "--slug", "bad", "--exclusion-policy", str(policy)],
                sqlite_url)
        assert r.exit_code != 0 and message in r.output, (body, r.output)
    policy.write_text("{not json")
    r = run(study_group, [*base, "--slug", "bad", "--exclusion-policy", str(policy)], sqlite_url)
    assert r.exit_code != 0 and "not readable JSON" in r.output
    r = run(study_group, [*base, "--slug", "bad", "--catch-trials", "-1"], sqlite_url)
    assert r.exit_code != 0 and "catch_trials" in r.output
    assert studies(sqlite_url) == 0
    policy.write_text(json.dumps({"min_rt_ms": 350, "identical_answers": None}))
    r = run(study_group, [*base, "--slug", "good", "--exclusion-policy", str(policy),
                          "--catch-trials", "1"], sqlite_url)
    assert r.exit_code == 0, r.output
    assert "7 trials (1 of them catch trials)" in r.output  # six clips and one catch trial
    assert "min_rt_ms 350" in r.output and "identical_answers off" in r.output
    with session_factory(sqlite_url)() as s:
        study = s.scalars(select(Study)).one()
        # Keys not given keep their defaults; null switches a rule off.
        assert study.exclusion_policy == {**EXCLUSION_DEFAULTS, "min_rt_ms": 350,
                                          "identical_answers": None}
        assert study.catch_trials == 1 and len(study.stimulus_key) == 64


def test_study_stimuli_lists_and_copies_under_public_names(sqlite_url, rating_manifest, tmp_path):
    from study.stimuli import study_stimulus_map

    run(study_group, ["create", "--kind", "rating", "--slug", "st", "--clips",
                      str(rating_manifest)], sqlite_url)
    out = tmp_path / "cdn"
    r = run(study_group, ["stimuli", "--slug", "st", "--out", str(out)], sqlite_url)
    assert r.exit_code == 0, r.output
    mapping = study_stimulus_map(sqlite_url, "st")
    listed = dict(line.split("\t") for line in r.stdout.splitlines())
    assert listed == mapping and len(mapping) == 7  # six trial clips and familiarisation
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{name}.mp4" for name in mapping)
    source = rating_manifest.parent
    for name, clip_id in mapping.items():
        assert (out / f"{name}.mp4").read_bytes() == (source / f"{clip_id}.mp4").read_bytes()
    assert run(study_group, ["stimuli", "--slug", "nope"], sqlite_url).exit_code != 0


def test_study_design_is_a_study_subcommand(rating_manifest):
    r = CliRunner().invoke(study_group, ["design", "--kind", "rating", "--clips",
                                         str(rating_manifest), "--participants", "2", "--json"])
    assert r.exit_code == 0, r.output
    orders = json.loads(r.output)
    assert [o["row"] for o in orders] == [0, 1] and len(orders[0]["trials"]) == 6


def test_serve_refuses_a_join_rate_limit_that_does_not_parse(monkeypatch):
    from click.testing import CliRunner

    from study.cli import check_rate_limit, serve

    started = []
    monkeypatch.setattr("gunicorn.app.base.BaseApplication.run", lambda self: started.append(1))
    monkeypatch.setattr("study.cli._run_granian", lambda *args: started.append(2))
    result = CliRunner().invoke(serve, ["--join-rate-limit", "lots"])
    assert result.exit_code == 2 and "'lots' is not a rate limit" in result.output
    assert "--join-rate-limit" in result.output and started == []
    result = CliRunner().invoke(serve, [], env={"PROPCOMM_JOIN_RATE_LIMIT": "every minute"})
    assert result.exit_code == 2 and "'every minute' is not a rate limit" in result.output
    assert check_rate_limit("5/second; 200 per hour") == "5/second; 200 per hour"


def test_serve_hands_the_join_rate_limit_to_the_app(monkeypatch):
    from click.testing import CliRunner

    from study.cli import serve

    seen = {}

    def run(self):
        self.load_config()
        seen["app"] = self.load()
        seen["accesslog"] = self.cfg.accesslog
        seen["threads"] = self.cfg.threads

    def init(self):
        from gunicorn.config import Config

        self.cfg = Config()

    monkeypatch.setattr("gunicorn.app.base.BaseApplication.run", run)
    monkeypatch.setattr("gunicorn.app.base.BaseApplication.__init__", init)
    result = CliRunner().invoke(serve, ["--server", "gunicorn", "--no-access-log",
                                        "--threads", "6"],
                                env={"PROPCOMM_JOIN_RATE_LIMIT": "7 per second"})
    assert result.exit_code == 0, result.output
    assert seen["app"].config["JOIN_RATE_LIMIT"] == "7 per second"
    assert seen["accesslog"] is None and seen["threads"] == 6
    assert "joins limited to 7 per second" in result.output
    result = CliRunner().invoke(serve, ["--server", "gunicorn", "--join-rate-limit", "2/minute"])
    assert result.exit_code == 0 and seen["app"].config["JOIN_RATE_LIMIT"] == "2/minute"


def test_serve_runs_granian_by_default_and_its_workers_get_the_join_limit(monkeypatch):
    from click.testing import CliRunner

    from study.cli import granian_app, serve

    runs = []
    monkeypatch.setattr("study.cli._run_granian", lambda *args: runs.append(args))
    monkeypatch.delenv("PROPCOMM_JOIN_RATE_LIMIT", raising=False)
    monkeypatch.delenv("PROPCOMM_SERVER", raising=False)
    monkeypatch.delenv("PROPCOMM_SERVER_PID", raising=False)
    result = CliRunner().invoke(serve, ["--workers", "3", "--threads", "5", "--no-access-log",
                                        "--join-rate-limit", "9 per second"])
    assert result.exit_code == 0, result.output
    assert runs == [("127.0.0.1", 5000, 3, 5, False)]  # the demo's port
    assert "granian workers" in result.output
    # granian's workers build the app themselves, from the environment serve set.
    assert granian_app().config["JOIN_RATE_LIMIT"] == "9 per second"


def test_study_create_offers_groups_only_where_they_can_be_answered(
    sqlite_url, recognition_manifest, rating_manifest
):
    r = run(study_group, ["create", "--kind", "recognition", "--slug", "grouped", "--clips",
                          str(recognition_manifest), "--offer-groups"], sqlite_url)
    assert r.exit_code == 0, r.output
    with session_factory(sqlite_url)() as s:
        stored = s.scalars(select(Study).where(Study.slug == "grouped")).one().offer_groups
    assert stored == {"temperature": ["hot", "cold"]}
    # A rating study has no property to choose, so groups are refused by name.
    r = run(study_group, ["create", "--kind", "rating", "--slug", "nogroups", "--clips",
                          str(rating_manifest), "--offer-groups"], sqlite_url)
    assert r.exit_code != 0 and "offer_groups" in r.output
    assert studies(sqlite_url) == 1


def created(url: str, slug: str) -> Study:
    """Return a study as stored."""
    with session_factory(url)() as s:
        return s.scalars(select(Study).where(Study.slug == slug)).one()


def test_the_default_consent_is_refused_with_its_blanks_unfilled(sqlite_url, rating_manifest):
    for language in ("en", "ja"):
        base = ["create", "--kind", "rating", "--slug", f"c-{language}", "--clips",
                str(rating_manifest), "--language", language]
        r = run(study_group, [*base, "--researcher", "Dr A", "--retention", "a year"],
                sqlite_url)
        assert r.exit_code == 1, r.output
        assert "leaves {institution}, {contact} unfilled" in r.output
        assert "--institution (the university or company)" in r.output
        assert "--contact (an email address" in r.output and "--consent-file" in r.output
        assert studies(sqlite_url) == 0
    r = run(study_group, ["create", "--kind", "rating", "--slug", "pilot", "--clips",
                          str(rating_manifest), "--draft-consent"], sqlite_url)
    assert r.exit_code == 0 and "{researcher}" in created(sqlite_url, "pilot").consent_text


def test_a_japanese_study_gets_japanese_defaults_filled(sqlite_url, rating_manifest):
    r = run(study_group, ["create", "--kind", "rating", "--slug", "jp", "--clips",
                          str(rating_manifest), "--language", "ja", "--researcher", "山田花子",
                          "--institution", "例大学", "--contact", "yamada@example.jp",
                          "--retention", "5年間"], sqlite_url)
    assert r.exit_code == 0 and "warning" not in r.output, r.output
    study = created(sqlite_url, "jp")
    assert study.consent_text.startswith("例大学の山田花子が行う研究")
    assert "保存期間は5年間です" in study.consent_text and "yamada@example.jp" in study.consent_text
    assert study.title == "評定の調査 jp"
    assert len(study.post_prompts) == 2
    assert all("ロボット" in p or "動き" in p for p in study.post_prompts)
    r = run(study_group, ["create", "--kind", "rating", "--slug", "en", "--clips",
                          str(rating_manifest)], sqlite_url)
    english = created(sqlite_url, "en")
    assert english.title == "Rating study en" and "Dr Ada Example" in english.consent_text
    assert english.post_prompts[0].startswith("Which of the robot's behaviours")


def test_a_text_in_another_language_than_the_study_is_warned(sqlite_url, rating_manifest,
                                                            tmp_path):
    consent = tmp_path / "consent.txt"
    consent.write_text("Please agree to take part.", encoding="utf-8")
    r = run(study_group, ["create", "--kind", "rating", "--slug", "mixed", "--clips",
                          str(rating_manifest), "--language", "ja", "--consent-file",
                          str(consent), "--prompt", "何が分かりやすかったですか。",
                          "--title", "Pilot"], sqlite_url)
    assert r.exit_code == 0, r.output
    assert "warning: the consent text has no Japanese characters, but the study's language " \
        "is 日本語 (ja)" in r.output
    assert "warning: the title has no Japanese characters" in r.output
    assert "closing questions" not in r.output  # those are Japanese, as the study
    r = run(study_group, ["create", "--kind", "rating", "--slug", "mixed-en", "--clips",
                          str(rating_manifest), "--prompt", "何が分かりやすかったですか。"],
            sqlite_url)
    assert r.exit_code == 0
    assert "warning: the closing questions have Japanese characters, but the study's " \
           "language is English (en)" in r.output


def test_open_and_close_take_slug_as_an_option_or_an_argument(sqlite_url, rating_manifest):
    run(study_group, ["create", "--kind", "rating", "--slug", "oc", "--clips",
                      str(rating_manifest)], sqlite_url)
    assert run(study_group, ["close", "--slug", "oc"], sqlite_url).output == \
        "study 'oc' is closed\n"
    assert created(sqlite_url, "oc").state == "closed"
    assert run(study_group, ["open", "oc"], sqlite_url).output == "study 'oc' is open\n"
    r = run(study_group, ["close", "oc", "--slug", "other"], sqlite_url)
    assert r.exit_code == 2 and "two slugs given" in r.output
    r = run(study_group, ["close"], sqlite_url)
    assert r.exit_code == 2 and "name the study: --slug SLUG" in r.output
    assert created(sqlite_url, "oc").state == "open"


def test_the_printed_link_uses_the_public_url_or_the_demo_port(sqlite_url, rating_manifest,
                                                               monkeypatch):
    monkeypatch.delenv("PROPCOMM_PUBLIC_URL", raising=False)
    base = ["create", "--kind", "rating", "--clips", str(rating_manifest)]
    r = run(study_group, [*base, "--slug", "l1"], sqlite_url)
    assert r.output.splitlines()[-1] == "http://127.0.0.1:5000/s/l1"
    monkeypatch.setenv("PROPCOMM_PUBLIC_URL", "https://study.example.org/")
    r = run(study_group, [*base, "--slug", "l2"], sqlite_url)
    assert r.output.splitlines()[-1] == "https://study.example.org/s/l2"
