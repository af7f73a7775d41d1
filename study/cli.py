"""Command-line commands contributed by study: db, serve, user and study groups."""

from __future__ import annotations

import sys
from typing import Any

import click


def _url(ctx_url: str | None) -> str:
    """Return the database URL from an option or the environment."""
    from study.db import default_database_url

    return ctx_url or default_database_url()


def _sessions(ctx_url: str | None) -> Any:
    """Return the session factory of the database an option (or the environment) names."""
    from study.db import session_factory

    return session_factory(_url(ctx_url))


#: Where `propcomm serve` and `propcomm demo` listen unless told otherwise.
DEFAULT_PORT = 5000


def _consent_options(command: Any) -> Any:
    """Add --researcher, --institution, --contact and --retention (the consent's blanks)."""
    from study.defaults import CONSENT_FIELD_HELP

    for name, wording in reversed(CONSENT_FIELD_HELP.items()):
        command = click.option(
            f"--{name}", name, default=None,
            help=f"fills {{{name}}} in the consent text: {wording}",
        )(command)
    return command


url_option = click.option(
    "--database-url",
    default=None,
    help="SQLAlchemy URL (default: DATABASE_URL or instance SQLite).",
)


@click.group("db")
def db_group() -> None:
    """Manage the study database schema."""


@db_group.command("upgrade")
@url_option
@click.option("--revision", default="head", show_default=True)
def db_upgrade(database_url: str | None, revision: str) -> None:
    """Apply the Alembic migrations."""
    from study.db import upgrade

    url = _url(database_url)
    upgrade(url, revision)
    click.echo(f"database at revision {revision}")


def check_rate_limit(value: str) -> str:
    """Return a join rate limit ("30 per minute", "5/second; 100/hour") if it parses."""
    from limits import parse_many

    try:
        parsed = parse_many(value)
    except ValueError:
        parsed = []
    if not parsed:
        raise click.BadParameter(
            f"{value!r} is not a rate limit; write e.g. '30 per minute' or '5/second; 200/hour'",
            param_hint="--join-rate-limit (env PROPCOMM_JOIN_RATE_LIMIT)",
        )
    return value


def _worker_classes() -> list[str]:
    """Return the gunicorn worker classes this install can run."""
    import importlib.util

    return ["gthread", *(["gevent"] if importlib.util.find_spec("gevent") else [])]


def _servers() -> list[str]:
    """Return the WSGI servers this install can run (docs/production.md compares them)."""
    import importlib.util

    # The last is the default: granian when installed (a pinned dependency), as measured.
    return ["gunicorn", *(["granian"] if importlib.util.find_spec("granian") else [])]


def granian_app() -> Any:
    """Build the app in a granian worker (the join limit comes through the environment)."""
    from study import create_app
    from study.serving import die_with_server

    die_with_server()
    return create_app()


def _run_granian(host: str, port: int, workers: int, threads: int, access_log: bool) -> None:
    """Serve the app with granian's WSGI interface: Rust HTTP, `threads` per worker."""
    from granian import Granian
    from granian.constants import Interfaces

    Granian(
        "study.cli:granian_app", factory=True, interface=Interfaces.WSGI, address=host,
        port=port, workers=workers, blocking_threads=threads, log_access=access_log,
        # WSGI has no websockets; asking for none keeps granian from saying so at every start.
        websockets=False,
        # As gunicorn's arbiter does: a worker that dies is started again.
        respawn_failed_workers=True, respawn_interval=0.5,
    ).serve()


@click.command("serve")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on (beyond loopback, put https in front: a warning "
                   "says so otherwise).")
@click.option("--port", default=DEFAULT_PORT, show_default=True, type=int,
              help="Port to listen on (the same as `propcomm demo`'s); one in use is refused.")
@click.option("--server", type=click.Choice(_servers()), default=_servers()[-1],
              show_default=True, envvar="PROPCOMM_SERVER", show_envvar=True,
              help="WSGI server: granian (measured leaner, docs/production.md section 8) "
                   "or gunicorn.")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1))
@click.option("--threads", default=4, show_default=True, type=click.IntRange(min=1),
              help="Threads per worker (gunicorn gevent: connections per worker x 250).")
@click.option("--worker-class", type=click.Choice(_worker_classes()), default="gthread",
              show_default=True, help="gunicorn worker class (see docs/production.md).")
@click.option("--join-rate-limit", envvar="PROPCOMM_JOIN_RATE_LIMIT", default="30 per minute",
              show_default=True, show_envvar=True,
              help="Joins allowed per client address, per worker (a lab behind one address "
                   "or a load test raises it).")
@click.option("--access-log/--no-access-log", default=True, show_default=True,
              help="Log every request to standard output.")
def serve(host: str, port: int, server: str, workers: int, threads: int, worker_class: str,
          join_rate_limit: str, access_log: bool) -> None:
    """Run the study platform under gunicorn or granian (apply `propcomm db upgrade` first)."""
    from study.serving import check_port_free, mark_server, plain_http_warning

    limit = check_rate_limit(join_rate_limit)
    check_port_free(host, port)
    warning = plain_http_warning(host)
    if warning:
        click.secho(f"warning: {warning}", fg="yellow", err=True)
    mark_server()
    if server == "granian":
        if worker_class != "gthread":
            raise click.BadParameter("granian runs its own threads; --worker-class is "
                                     "gunicorn's", param_hint="--worker-class")
        # The workers build the app from the environment, as create_app reads it.
        import os

        os.environ["PROPCOMM_JOIN_RATE_LIMIT"] = limit
        click.echo(f"serving on http://{host}:{port} with {workers} granian workers x "
                   f"{threads} threads; joins limited to {limit} per client address")
        _run_granian(host, port, workers, threads, access_log)
        return

    from gunicorn.app.base import BaseApplication

    from study import create_app

    class _Server(BaseApplication):  # type: ignore[misc]
        """Gunicorn application serving the Flask app."""

        def load_config(self) -> None:
            self.cfg.set("bind", f"{host}:{port}")
            self.cfg.set("workers", workers)
            self.cfg.set("worker_class", worker_class)
            self.cfg.set("threads", threads)
            if worker_class == "gevent":
                self.cfg.set("worker_connections", 250 * threads)
            if access_log:
                self.cfg.set("accesslog", "-")

        def load(self) -> Any:
            from study.serving import die_with_server

            die_with_server()
            return create_app({"JOIN_RATE_LIMIT": limit})

    click.echo(f"serving on http://{host}:{port} with {workers} {worker_class} workers; "
               f"joins limited to {limit} per client address")
    _Server().run()


@click.group("user")
def user_group() -> None:
    """Manage experimenter accounts."""


@user_group.command("create")
@click.argument("email")
@url_option
def user_create(email: str, database_url: str | None) -> None:
    """Create an experimenter; the password is read from stdin."""
    from study.dashboard.auth import create_user

    password = sys.stdin.readline().rstrip("\r\n")
    try:
        with _sessions(database_url)() as session, session.begin():
            user = create_user(session, email, password)
            created = user.email
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"created user {created}")


@user_group.command("password")
@click.argument("email")
@url_option
def user_password(email: str, database_url: str | None) -> None:
    """Set an experimenter's password (read from stdin) and end their open sessions."""
    from study.dashboard.auth import set_password

    password = sys.stdin.readline().rstrip("\r\n")
    try:
        with _sessions(database_url)() as session, session.begin():
            set_password(session, email, password)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"new password set for {email.strip().lower()}; their open sessions ended")


class _StudyGroup(click.Group):
    """The study commands, importing `study design` (trial types, NumPy) only when asked for."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        """Return the study commands' names, `design` among them."""
        return sorted({*self.commands, "design"})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        """Return the named study command, adding `design` the first time it is asked for."""
        if cmd_name == "design" and cmd_name not in self.commands:
            from study.design_cli import design_command

            self.add_command(design_command)
        return self.commands.get(cmd_name)


@click.group("study", cls=_StudyGroup)
def study_group() -> None:
    """Create, list, open, close and export studies."""


@study_group.command("create")
@click.option("--kind", required=True, help="rating, recognition or element-recognition")
@click.option("--slug", required=True)
@click.option("--clips", "manifest", required=True, help="clip manifest JSON")
@click.option("--title", default=None)
@click.option("--planned-n", type=int, default=None)
@click.option("--lease-minutes", type=int, default=60, show_default=True)
@click.option("--plausible", is_flag=True, help="also ask for every plausible property")
@click.option(
    "--offer-groups", is_flag=True,
    help="recognition: also offer the catalogue's property groups (e.g. 'hot or cold')",
)
@click.option("--completion-url", default=None)
@click.option("--consent-file", type=click.Path(exists=True, dir_okay=False), default=None)
@click.option("--properties", default="", help="comma-separated subset of properties")
@click.option(
    "--prompt", "prompts", multiple=True, help="a post-study question (repeat; default: two)"
)
@click.option(
    "--exclusion-policy", "policy_file", type=click.Path(dir_okay=False), default=None,
    help="JSON file of exclusion rules (defaults: docs/formats.md); analysis applies them",
)
@click.option(
    "--catch-trials", type=int, default=0, show_default=True,
    help="instructed-response trials per participant",
)
@click.option(
    "--language", default="en", show_default=True,
    help="language of participant pages (en, ja); ?lang= overrides it per participant",
)
@click.option(
    "--interview", "interview", multiple=True,
    help="a lab session's interview question (repeat, in the order asked)",
)
@click.option("--owner", default=None,
              help="email of the experimenter who owns the study (default: the only one; "
                   "required when there are several)")
@click.option("--adaptive", is_flag=True,
              help="rating: give each participant the clips whose ratings most help the plans")
@click.option("--clips-per-participant", type=int, default=None,
              help="adaptive: clips each participant rates (default: a third of the clips)")
@_consent_options
@click.option("--draft-consent", is_flag=True,
              help="allow the consent's blanks unfilled, for a pilot with bots or colleagues "
                   "(participants would read {researcher} as written)")
@click.option("--base-url", default=None,
              help="where participants reach the server, for the printed link (default: "
                   f"PROPCOMM_PUBLIC_URL, else http://127.0.0.1:{DEFAULT_PORT}, where "
                   "`propcomm serve` and `propcomm demo` listen by default)")
@url_option
def study_create(
    kind: str, slug: str, manifest: str, title: str | None, planned_n: int | None,
    lease_minutes: int, plausible: bool, offer_groups: bool, completion_url: str | None,
    consent_file: str | None,
    properties: str, prompts: tuple[str, ...], policy_file: str | None, catch_trials: int,
    language: str, interview: tuple[str, ...], owner: str | None, adaptive: bool,
    clips_per_participant: int | None, draft_consent: bool,
    base_url: str | None, database_url: str | None, **consent: str | None,
) -> None:
    """Create a study from a clip manifest and print its participant link."""
    from study.studies import (
        StudyError,
        StudySettings,
        consent_from_file,
        create_study,
        exclusion_policy_from_file,
        planned_n_warning,
        text_warnings,
    )

    try:
        settings = StudySettings(
            kind=kind, slug=slug, manifest=manifest, title=title, planned_n=planned_n,
            lease_minutes=lease_minutes, plausible=plausible, completion_url=completion_url,
            consent_text=consent_from_file(consent_file),
            properties=tuple(p.strip() for p in properties.split(",") if p.strip()),
            post_prompts=prompts, exclusion_policy=exclusion_policy_from_file(policy_file),
            catch_trials=catch_trials, offer_groups=offer_groups, language=language,
            interview_questions=interview, owner=owner,
            consent_details={k: v for k, v in consent.items() if v},
            require_filled_consent=not draft_consent,
            adaptive=adaptive, clips_per_participant=clips_per_participant,
        )
        with _sessions(database_url)() as session, session.begin():
            study = create_study(session, settings)
            rows, trials, warning = study.rows, study.trial_count, planned_n_warning(study)
            policy = dict(study.exclusion_policy or {})
            per, n_clips = (study.adaptive or {}).get("clips_per_participant"), len(study.clips)
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc
    catch = f" ({catch_trials} of them catch trials)" if catch_trials else ""
    chosen = f", adaptive: {per} of {n_clips} clips each" if per else ""
    click.echo(f"created {kind} study {slug!r}: {trials} trials{catch}, {rows} design rows"
               f"{chosen}")
    rules = ", ".join(f"{k} {'off' if v is None else v}" for k, v in policy.items())
    click.echo(f"exclusion policy (analysis applies it; the export keeps every answer): {rules}")
    for line in ([warning] if warning else []) + text_warnings(settings):
        click.echo(f"warning: {line}", err=True)
    click.echo(f"{_base_url(base_url)}/s/{slug}")


def _base_url(given: str | None) -> str:
    """Return the server's address for printed links, without a trailing slash."""
    import os

    chosen = given or os.environ.get("PROPCOMM_PUBLIC_URL") or f"http://127.0.0.1:{DEFAULT_PORT}"
    return chosen.rstrip("/")


@study_group.command("share")
@click.option("--slug", required=True)
@click.option("--with", "email", required=True, help="the experimenter's email")
@url_option
def study_share(slug: str, email: str, database_url: str | None) -> None:
    """Let another experimenter see and run a study in the dashboard."""
    from study.studies import StudyError, share_study

    try:
        with _sessions(database_url)() as session, session.begin():
            done = share_study(session, slug, email)
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(done)


@study_group.command("list")
@url_option
def study_list(database_url: str | None) -> None:
    """List studies with their state and participant counts."""
    from sqlalchemy import select

    from study.models import Study

    with _sessions(database_url)() as session:
        for s in session.scalars(select(Study).order_by(Study.slug)):
            done = sum(p.trials_completed_at is not None for p in s.participants)
            click.echo(
                f"{s.slug}\t{s.kind}\t{s.state}\t{len(s.participants)} joined\t{done} completed"
                f"\t{s.rows} rows\t{s.title}"
            )


def _set_state(slug: str, state: str, database_url: str | None) -> None:
    """Open or close a study from the command line."""
    from study.studies import StudyError, set_state

    try:
        with _sessions(database_url)() as session, session.begin():
            set_state(session, slug, state)
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"study {slug!r} is {state}")


def _slug_argument(command: Any) -> Any:
    """Take the study as --slug S, as every study command does, or as a bare SLUG."""
    command = click.argument("slug_arg", metavar="[SLUG]", required=False)(command)
    return click.option("--slug", default=None, help="the study's slug")(command)


def _one_slug(slug: str | None, slug_arg: str | None) -> str:
    """Return the slug given as --slug or as the argument, refusing neither or two."""
    if slug and slug_arg and slug != slug_arg:
        raise click.UsageError(f"two slugs given ({slug_arg!r} and --slug {slug!r}); give one")
    chosen = slug or slug_arg
    if not chosen:
        raise click.UsageError("name the study: --slug SLUG")
    return chosen


@study_group.command("open")
@_slug_argument
@url_option
def study_open(slug: str | None, slug_arg: str | None, database_url: str | None) -> None:
    """Open a study to new participants."""
    _set_state(_one_slug(slug, slug_arg), "open", database_url)


@study_group.command("close")
@_slug_argument
@url_option
def study_close(slug: str | None, slug_arg: str | None, database_url: str | None) -> None:
    """Close a study to new participants (those already in may finish)."""
    _set_state(_one_slug(slug, slug_arg), "closed", database_url)


@study_group.command("export")
@click.option("--slug", required=True)
@click.option("--out", required=True, type=click.Path(file_okay=False))
@url_option
def study_export(slug: str, out: str, database_url: str | None) -> None:
    """Write ratings, recognition, participants, stimuli and codebook CSVs and study.json."""
    from study.export import export_frames, write_export
    from study.studies import StudyError

    try:
        frames = export_frames(_url(database_url), slug)
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc
    for path in write_export(frames, out):
        size = "settings" if path.suffix == ".json" else f"{len(frames[path.stem])} rows"
        click.echo(f"{path}\t{size}")


@study_group.command("stimuli")
@click.option("--slug", required=True)
@click.option(
    "--out", type=click.Path(file_okay=False), default=None,
    help="copy every clip and poster here under its public name (to upload to a CDN)",
)
@url_option
def study_stimuli(slug: str, out: str | None, database_url: str | None) -> None:
    """List the public names the participant's browser sees for a study's clips."""
    from study.stimuli import copy_public_files, study_stimulus_map
    from study.studies import StudyError

    try:
        mapping = study_stimulus_map(_url(database_url), slug)
        copied = copy_public_files(_url(database_url), slug, out) if out else []
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc
    for public, clip_id in sorted(mapping.items(), key=lambda kv: kv[1]):
        click.echo(f"{public}\t{clip_id}")
    if out:
        click.echo(f"copied {len(copied)} files to {out}", err=True)

