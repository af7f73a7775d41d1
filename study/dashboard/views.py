"""Experimenter dashboard: create, monitor, open/close, inspect, export and delete."""

from __future__ import annotations

import base64
import io
import json
import zipfile
from dataclasses import asdict, dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from flask import (
    Blueprint,
    Flask,
    abort,
    current_app,
    flash,
    jsonify,
    redirect,
    render_template,
    send_file,
    url_for,
)
from flask.typing import ResponseReturnValue
from flask_login import current_user, login_required
from flask_wtf import FlaskForm
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from wtforms import BooleanField, IntegerField, SelectField, StringField, TextAreaField
from wtforms.fields.choices import SelectChoice
from wtforms.validators import URL, DataRequired, Length, NumberRange, Optional

from study.access import owned_study, visible_studies
from study.dashboard.figure_cache import (
    Figure,
    FigureCache,
    answer_stamp,
    answer_summary,
    stability_figure,
)
from study.db import transaction
from study.defaults import CONSENT_FIELD_HELP
from study.export import export_names, frames_for, participant_label, study_settings
from study.lab.pages import StartLabForm
from study.lab.sessions import lab_sessions, notes_of
from study.languages import DEFAULT_LANGUAGE, LANGUAGE_NAMES, LANGUAGES
from study.models import LabSession, Participant, Study, utcnow
from study.studies import (
    StudyError,
    StudySettings,
    create_study,
    planned_n_warning,
    text_warnings,
)
from study.trial_types import KINDS, TRIAL_TYPES, answer_text

bp = Blueprint("dashboard", __name__, url_prefix="/dashboard")
#: Every export table a study may have: each trial type's answer file, then the common ones.
EXPORTS = (*(kind.export_name for kind in TRIAL_TYPES.values()), "participants", "stimuli",
           "interview", "lab_events", "codebook")
MAX_ROWS_SHOWN = 60
FIGURES = "propcomm.figures"


class ActionForm(FlaskForm):
    """A button that only carries the CSRF token."""


class StudyForm(FlaskForm):
    """Settings of a new study."""

    kind = SelectField("Kind", choices=list(KINDS))
    slug = StringField("Slug (a-z, 0-9, -)", validators=[DataRequired(), Length(2, 64)])
    title = StringField("Title", validators=[Optional(), Length(max=200)])
    manifest = StringField("Clip manifest (path on the server)", validators=[DataRequired()])
    planned_n = IntegerField("Planned N", validators=[Optional(), NumberRange(1, 100000)])
    lease_minutes = IntegerField("Lease (minutes)", default=60, validators=[NumberRange(1, 1440)])
    properties = StringField(
        "Properties (comma-separated subset; blank: every property in the manifest)",
        validators=[Optional(), Length(max=200)],
    )
    plausible = BooleanField("Also ask for every plausible property (recognition)")
    offer_groups = BooleanField(
        "Also offer the catalogue's property groups, e.g. \"hot or cold\", as answers "
        "(recognition)"
    )
    completion_url = StringField(
        "Completion URL (redirect when done; {code} becomes the participant's code)",
        validators=[Optional(), URL(require_tld=False)],
    )
    consent_text = TextAreaField(
        "Consent text (blank: the default of the study's language; {researcher}, "
        "{institution}, {contact} and {retention} are filled from the fields below)",
        validators=[Length(max=20000)],
    )
    researcher = StringField(f"Researcher ({CONSENT_FIELD_HELP['researcher']})",
                             validators=[Optional(), Length(max=200)])
    institution = StringField(f"Institution ({CONSENT_FIELD_HELP['institution']})",
                              validators=[Optional(), Length(max=200)])
    contact = StringField(f"Contact ({CONSENT_FIELD_HELP['contact']})",
                          validators=[Optional(), Length(max=200)])
    retention = StringField(f"Data retention ({CONSENT_FIELD_HELP['retention']})",
                            validators=[Optional(), Length(max=200)])
    post_prompts = TextAreaField(
        "Post-study questions, one per line (blank: default)", validators=[Length(max=6000)]
    )
    language = SelectField(
        "Language of the participant pages (?lang= overrides it per participant)",
        choices=[SelectChoice(code, f"{LANGUAGE_NAMES.get(code, code)} ({code})")
                 for code in LANGUAGES],
        default=DEFAULT_LANGUAGE,
    )
    interview_questions = TextAreaField(
        "Interview questions of lab sessions, one per line (blank: none)",
        validators=[Length(max=6000)],
    )


@dataclass(frozen=True)
class RowProgress:
    """How far one design row has filled."""

    row: int
    started: int
    completed: int
    active: int
    abandoned: int


def study_exports(study: Study) -> list[str]:
    """Return the export tables of one study: its own answer file, the common ones, lab ones."""
    return export_names(study)


def progress(study: Study) -> list[RowProgress]:
    """Count started, completed, active and abandoned participants per design row."""
    now = utcnow()
    counts: dict[int, list[int]] = {}
    for p in study.participants:
        c = counts.setdefault(p.row, [0, 0, 0, 0])
        c[0] += 1
        if p.trials_completed_at is not None:
            c[1] += 1
        elif p.lease_expires_at > now:
            c[2] += 1
        else:
            c[3] += 1
    shown = range(study.rows) if study.rows <= MAX_ROWS_SHOWN else sorted(counts)
    return [RowProgress(r, *counts.get(r, [0, 0, 0, 0])) for r in shown]


def compute_figures(database_url: str, slug: str) -> list[Figure]:
    """Return an adaptive study's plan stability, then every dashboard-figure plug-in's figures.

    Each is a (title, base64 PNG, error) triple.
    """
    out: list[Figure] = []
    try:
        stability = stability_figure(database_url, slug)
    except Exception as exc:  # as a plug-in's: the page shows what failed, not a 500
        stability = ("Plan stability", None, f"{type(exc).__name__}: {exc}")
    if stability is not None:
        out.append(stability)
    for ep in sorted(entry_points(group="propcomm.dashboard_figures"), key=lambda e: e.name):
        try:
            for title, png in ep.load()(database_url, slug):
                out.append((title, base64.b64encode(png).decode("ascii"), None))
        except Exception as exc:  # a broken plug-in must not take the dashboard down
            out.append((f"{ep.name} figures", None, f"{type(exc).__name__}: {exc}"))
    return out


def figures(slug: str) -> list[Figure]:
    """Compute a study's figures now, on the request path (the pages use the cache)."""
    return compute_figures(current_app.config["DATABASE_URL"], slug)


@bp.record_once
def _make_figure_cache(state: Any) -> None:
    """Give the app its figure cache in the instance folder, shared by its workers."""
    app: Flask = state.app
    app.extensions[FIGURES] = FigureCache(
        Path(app.instance_path) / "figures",
        # Looked up at call time, so a test can replace the plug-ins.
        lambda url, slug: compute_figures(url, slug),
        background=bool(app.config["FIGURES_IN_BACKGROUND"]),
        min_interval_s=float(app.config["FIGURES_MIN_INTERVAL_S"]),
    )


def figure_cache() -> FigureCache:
    """Return the app's figure cache."""
    cache: FigureCache = current_app.extensions[FIGURES]
    return cache


def simulated_counts(session: Session, study_ids: list[int]) -> dict[int, int]:
    """Count the simulated participants of each of these studies that has any."""
    query = (
        select(Participant.study_id, func.count())
        .where(Participant.simulated.is_(True), Participant.study_id.in_(study_ids))
        .group_by(Participant.study_id)
    )
    return {sid: int(n) for sid, n in session.execute(query)}


@bp.get("/")
@login_required
def index() -> ResponseReturnValue:
    """List the studies the experimenter owns or is a member of."""
    with transaction(write=False) as session:
        studies = list(session.scalars(
            visible_studies(current_user).order_by(Study.created_at.desc())
        ))
        ids = [s.id for s in studies]
        joined = {
            sid: int(n)
            for sid, n in session.execute(
                select(Participant.study_id, func.count())
                .where(Participant.study_id.in_(ids)).group_by(Participant.study_id)
            )
        }
        simulated = simulated_counts(session, ids)
        summary = [(s, int(joined.get(s.id, 0)), simulated.get(s.id, 0)) for s in studies]
        return render_template(
            "dashboard/index.html", studies=summary, form=ActionForm(),
            simulated_total=sum(simulated.values()),
            simulated_studies=sum(1 for n in simulated.values() if n),
        )


@bp.route("/studies/new", methods=["GET", "POST"])
@login_required
def new_study() -> ResponseReturnValue:
    """Create a study from a clip manifest."""
    form = StudyForm()
    if form.validate_on_submit():
        settings = StudySettings(
            kind=form.kind.data or "",
            slug=(form.slug.data or "").strip(),
            manifest=(form.manifest.data or "").strip(),
            title=form.title.data or None,
            planned_n=form.planned_n.data,
            lease_minutes=form.lease_minutes.data or 60,
            plausible=bool(form.plausible.data),
            offer_groups=bool(form.offer_groups.data),
            completion_url=form.completion_url.data or None,
            consent_text=form.consent_text.data or None,
            post_prompts=tuple((form.post_prompts.data or "").splitlines()),
            properties=tuple(
                p.strip().lower() for p in (form.properties.data or "").split(",") if p.strip()
            ),
            language=form.language.data or DEFAULT_LANGUAGE,
            interview_questions=tuple((form.interview_questions.data or "").splitlines()),
            owner=current_user.email,
            consent_details={name: getattr(form, name).data or "" for name in CONSENT_FIELD_HELP},
            require_filled_consent=True,
        )
        try:
            with transaction() as session:
                study = create_study(session, settings)
                slug = study.slug
        except StudyError as exc:
            field = getattr(form, exc.field if exc.field != "clips" else "manifest", None)
            if field is not None:
                field.errors = [*field.errors, str(exc)]
            else:
                flash(str(exc), "error")
        else:
            flash(f"Study {slug!r} created and open.", "info")
            for warning in text_warnings(settings):
                flash(f"Warning: {warning}.", "error")
            return redirect(url_for("dashboard.study_page", slug=slug))
    return render_template("dashboard/new.html", form=form)


@bp.get("/studies/<slug>")
@login_required
def study_page(slug: str) -> ResponseReturnValue:
    """Show a study's links, live progress per row, participants and figures."""
    with transaction(write=False) as session:
        study = _study_or_404(session, slug)
        stamp, counts = answer_summary(session, study)
        rows = progress(study)
        people = [(participant_label(p), p, counts.get(p.id, 0)) for p in study.participants]
        simulated = sum(1 for p in study.participants if p.simulated)
        link = url_for("participant.join_page", slug=slug, _external=True)
        public = current_app.config.get("PUBLIC_URL")
        if public:
            link = public.rstrip("/") + url_for("participant.join_page", slug=slug)
        prolific = (
            f"{link}?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}&STUDY_ID={{{{%STUDY_ID%}}}}"
            f"&SESSION_ID={{{{%SESSION_ID%}}}}"
        )
        warning = planned_n_warning(study)
        # A file read; only with FIGURES_IN_BACKGROUND off does it compute, in its own session.
        shown, fresh = figure_cache().get(current_app.config["DATABASE_URL"], slug, stamp)
        # Rendered inside the transaction: the template may read lazily loaded attributes.
        return render_template(
            "dashboard/study.html", study=study, rows=rows, people=people, link=link,
            prolific=prolific, warning=warning, figures=shown.figures if shown else [],
            figure_set=shown, figures_fresh=fresh, answers=stamp.answers, simulated=simulated,
            form=ActionForm(), exports=study_exports(study), now=utcnow(),
            lab_form=StartLabForm(), labs=[(participant_label(lab.participant), lab, counts.get(
                lab.participant_id, 0)) for lab in lab_sessions(session, study)],
        )


@bp.get("/studies/<slug>/figures.json")
@login_required
def figures_json(slug: str) -> ResponseReturnValue:
    """Report the study's figures and whether they fit its answers, which the page polls."""
    with transaction(write=False) as session:
        stamp = answer_stamp(session, _study_or_404(session, slug))
    shown, fresh = figure_cache().get(current_app.config["DATABASE_URL"], slug, stamp)
    figures = shown.figures if shown else []
    return jsonify(
        fresh=fresh,
        answers_now=stamp.answers,
        answers=shown.answers if shown else None,
        computed_at=shown.computed_at if shown else None,
        figures=[{"title": t, "png": p, "error": e} for t, p, e in figures],
    )


@bp.get("/studies/<slug>/progress.json")
@login_required
def progress_json(slug: str) -> ResponseReturnValue:
    """Report live progress per design row, which the study page polls."""
    with transaction(write=False) as session:
        study = _study_or_404(session, slug)
        rows = [asdict(r) for r in progress(study)]
        state = study.state
    return jsonify(slug=slug, state=state, rows=rows)


def _study_or_404(session: Session, slug: str) -> Study:
    """Return the study if the experimenter owns or shares it, else answer 404."""
    return owned_study(session, slug, current_user)


@bp.post("/studies/<slug>/<any(open, close):action>")
@login_required
def set_state(slug: str, action: str) -> ResponseReturnValue:
    """Open or close a study to new participants."""
    ActionForm().validate_on_submit() or abort(400)
    with transaction() as session:
        _study_or_404(session, slug).state = "open" if action == "open" else "closed"
    return redirect(url_for("dashboard.study_page", slug=slug))


def _participant_or_404(session: Session, slug: str, pid: int) -> Participant:
    """Return a participant of the study or answer 404."""
    study = _study_or_404(session, slug)
    person = next((p for p in study.participants if p.id == pid), None)
    if person is None:
        abort(404)
    return person


@bp.get("/studies/<slug>/participants/<int:pid>")
@login_required
def participant_page(slug: str, pid: int) -> ResponseReturnValue:
    """Show one participant's answers."""
    with transaction(write=False) as session:
        person = _participant_or_404(session, slug, pid)
        lab = session.scalars(
            select(LabSession).where(LabSession.participant_id == person.id)
        ).first() if person.lab else None
        return render_template(
            "dashboard/participant.html", study=person.study, person=person,
            label=participant_label(person), form=ActionForm(), answer_text=answer_text,
            lab=lab, notes=notes_of(session, person) if person.lab else [],
        )


@bp.post("/studies/<slug>/participants/<int:pid>/delete")
@login_required
def delete_participant(slug: str, pid: int) -> ResponseReturnValue:
    """Delete one participant and every answer they gave."""
    ActionForm().validate_on_submit() or abort(400)
    with transaction() as session:
        person = _participant_or_404(session, slug, pid)
        label = participant_label(person)
        session.delete(person)
    flash(f"Deleted {label} and their answers.", "info")
    return redirect(url_for("dashboard.study_page", slug=slug))


@bp.get("/studies/<slug>/export/<name>.csv")
@login_required
def export_csv(slug: str, name: str) -> ResponseReturnValue:
    """Download one export table as CSV."""
    if name not in EXPORTS:
        abort(404)
    with transaction(write=False) as session:
        study = _study_or_404(session, slug)
        if name not in study_exports(study):
            abort(404)  # another trial type's answer file: this study has none
        frame = frames_for(session, study)[name]
    data = io.BytesIO(frame.to_csv(index=False).encode("utf-8"))
    return send_file(data, mimetype="text/csv", as_attachment=True, download_name=f"{name}.csv")


@bp.get("/studies/<slug>/export.zip")
@login_required
def export_zip(slug: str) -> ResponseReturnValue:
    """Download every export table in one zip."""
    with transaction(write=False) as session:
        study = _study_or_404(session, slug)
        frames = frames_for(session, study)
        settings = study_settings(study)
        names = study_exports(study)
    data = io.BytesIO()
    with zipfile.ZipFile(data, "w", zipfile.ZIP_DEFLATED) as archive:
        # Only the study's own answer file: an empty file of another kind misleads readers.
        for name in names:
            archive.writestr(f"{name}.csv", frames[name].to_csv(index=False))
        # The same study.json as `propcomm study export`: the settings analysis reads.
        archive.writestr("study.json", json.dumps(settings, indent=2, ensure_ascii=False) + "\n")
    data.seek(0)
    return send_file(
        data, mimetype="application/zip", as_attachment=True, download_name=f"{slug}-export.zip"
    )
