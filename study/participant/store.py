"""The participants table as the request path reads and writes it: one typed row, one read.

Every statement here is built once with SQLAlchemy Core from the tables' own columns,
compiled once per database (`Sql`), and run on the driver's cursor of the request's
connection (`Db`): SQLAlchemy's execution context, compiled-cache lookup and result
objects cost as much CPU as the driver's own work for these, the hottest statements.
Each value goes through its column type's bind or result processor for that database
(UTC timestamps, JSON, booleans), so a row holds what the ORM would hand back.

A participant request runs each statement in autocommit: no BEGIN, COMMIT or row lock
(two round trips fewer). Each write is guarded by the progress index it was decided on
(`WHERE progress = <as read>`) and changes that index or nothing, so a write decided on a
state another request has moved on from changes no row and raises `Conflict`; the
request is then answered afresh from a new read (study.participant.api). An answer and
the progress it makes are one statement on PostgreSQL and one transaction on SQLite.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Hashable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import datetime
from typing import Any

from sqlalchemy import Column, Table, bindparam, insert, select, update
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import Session
from sqlalchemy.sql import ClauseElement, Update
from sqlalchemy.sql.compiler import SQLCompiler

from study import progress as steps
from study.errors import NotFound
from study.models import Participant, Response, Study
from study.snapshot import StudySnapshot, load_snapshot

PARTICIPANTS: Table = Participant.__table__  # type: ignore[assignment]
RESPONSES: Table = Response.__table__  # type: ignore[assignment]
_STUDIES: Table = Study.__table__  # type: ignore[assignment]
#: The columns no participant request reads after the join: who the participant is to
#: the recruiter, how they joined and when they passed the early steps. (The driver turns
#: every value of a row into a Python object, so each column read costs CPU.)
UNREAD = frozenset({"external_id", "recruiter_study_id", "recruiter_session_id", "simulated",
                    "bot_credential_id", "language", "joined_at", "consented_at",
                    "demographics_at"})
#: What a read selects: the participant's other columns, then the study's creation time.
_COLUMNS = tuple(column.name for column in PARTICIPANTS.c if column.name not in UNREAD)
_SELECTED: tuple[Column[Any], ...] = (*(PARTICIPANTS.c[name] for name in _COLUMNS),
                                      _STUDIES.c.created_at)
_STUDY_ID = _COLUMNS.index("study_id")
_READ = (
    select(*_SELECTED)
    .select_from(PARTICIPANTS.join(_STUDIES, _STUDIES.c.id == PARTICIPANTS.c.study_id))
    .where(PARTICIPANTS.c.token == bindparam("token"))
)
_MARK_SERVED = (
    update(PARTICIPANTS)
    .where(
        PARTICIPANTS.c.id == bindparam("pid"),
        PARTICIPANTS.c.progress == bindparam("at_step"),
        PARTICIPANTS.c.served_index.is_distinct_from(bindparam("at_index")),
    )
    .values(served_index=bindparam("at_index"), served_at=bindparam("now"))
)
STORED_ANSWER = select(RESPONSES).where(
    RESPONSES.c.participant_id == bindparam("pid"),
    RESPONSES.c.trial_index == bindparam("index"),
)
_PYFORMAT = re.compile(r"%\((\w+)\)s")


class Conflict(Exception):
    """The participant's progress moved on since it was read: nothing was written."""


class Sql:
    """One Core statement compiled for one database, with positional parameters.

    `binds` names each parameter in order with its type's bind processor, `columns` the
    selected columns, `results` their result processors (looked up on the first fetch).
    """

    def __init__(self, statement: ClauseElement, dialect: Dialect) -> None:
        """Compile the statement for the dialect and look its processors up once."""
        compiled = statement.compile(dialect=dialect)
        assert isinstance(compiled, SQLCompiler)
        text = str(compiled)
        if compiled.positional:
            names = tuple(compiled.positiontup or ())
        elif dialect.paramstyle == "pyformat":
            # psycopg takes %s with a tuple for less work than %(name)s with a dict.
            names = tuple(_PYFORMAT.findall(text))
            text = _PYFORMAT.sub("%s", text)
        else:
            raise ValueError(f"paramstyle {dialect.paramstyle!r} is not supported")
        self.text = text
        self.binds = tuple(
            (name, compiled.binds[name].type.dialect_impl(dialect).bind_processor(dialect))
            for name in names)
        self.dialect = dialect
        self.selected: tuple[Any, ...] = tuple(getattr(statement, "selected_columns", ()))
        self.columns = tuple(column.name for column in self.selected)
        self.results: tuple[Callable[[Any], Any] | None, ...] | None = None

    def parameters(self, values: Mapping[str, Any]) -> tuple[Any, ...]:
        """Return the statement's parameters in order, each through its bind processor."""
        return tuple(values[name] if process is None else process(values[name])
                     for name, process in self.binds)

    def row(self, values: Sequence[Any], cursor: Any) -> list[Any]:
        """Return a fetched row's values through their columns' result processors."""
        results = self.results
        if results is None:
            # Some processors depend on the driver's type of the column (numbers on
            # PostgreSQL), which the cursor's description names.
            dialect = self.dialect
            results = self.results = tuple(
                column.type.dialect_impl(dialect).result_processor(dialect, described[1])
                for column, described in zip(self.selected, cursor.description, strict=True))
        return [value if process is None or value is None else process(value)
                for process, value in zip(results, values, strict=True)]


class Record:
    """A fetched row: its columns by name, as attributes (as on a Core row or the model)."""

    def __init__(self, values: dict[str, Any]) -> None:
        """Hold a row's values by column name."""
        self.__dict__.update(values)

    def _asdict(self) -> dict[str, Any]:
        """Return the row's values by column name."""
        return dict(self.__dict__)


class Rows:
    """What `Db.execute` fetched: the rows of a select, as Core's Result hands them."""

    def __init__(self, rows: list[Record]) -> None:
        """Hold the fetched rows."""
        self.rows = rows

    def first(self) -> Record | None:
        """Return the first row, or None."""
        return self.rows[0] if self.rows else None

    def one(self) -> Record:
        """Return the only row (there must be exactly one)."""
        if len(self.rows) != 1:
            raise LookupError(f"expected one row, got {len(self.rows)}")
        return self.rows[0]


_compiled: dict[tuple[str, Hashable], Sql] = {}


class Db:
    """A participant request's connection: the driver's connection, its dialect, one cursor.

    Made by study.participant.api over an autocommit connection (`atomic` makes a
    transaction where two statements must commit together), or with `Db.of` over a
    SQLAlchemy connection or session, whose transaction the statements then join.
    """

    def __init__(self, driver: Any, dialect: Dialect, in_transaction: bool = False,
                 cursor: Any = None) -> None:
        """Use a driver connection of the dialect (in a transaction, or autocommit).

        A `cursor` lent by the caller is used for every statement and not closed.
        """
        self.driver, self.dialect = driver, dialect
        self.postgres = dialect.name == "postgresql"
        self.in_transaction = in_transaction
        self._cursor: Any = cursor
        self._lent = cursor is not None

    @classmethod
    def of(cls, connection: Any) -> Db:
        """Return a Db joining the transaction of a SQLAlchemy connection or ORM session."""
        if isinstance(connection, Session):
            connection = connection.connection()
        return cls(connection.connection.driver_connection, connection.dialect,
                   in_transaction=True)

    def sql(self, key: Hashable, build: Callable[[], ClauseElement]) -> Sql:
        """Return a statement compiled for this database, built and compiled on first use."""
        compiled = _compiled.get((self.dialect.name, key))
        if compiled is None:
            compiled = _compiled[(self.dialect.name, key)] = Sql(build(), self.dialect)
        return compiled

    def cursor(self) -> Any:
        """Return the request's cursor on the driver connection (one for every statement)."""
        if self._cursor is None:
            self._cursor = self.driver.cursor()
        return self._cursor

    def run(self, statement: Sql, values: Mapping[str, Any]) -> Any:
        """Run a compiled statement on the request's cursor and return the cursor."""
        cursor = self.cursor()
        cursor.execute(statement.text, statement.parameters(values))
        return cursor

    def execute(self, statement: ClauseElement, values: Mapping[str, Any]) -> Rows:
        """Run a Core select (compiled once per database) and return its rows."""
        compiled = self.sql(statement, lambda: statement)
        cursor = self.run(compiled, values)
        return Rows([Record(dict(zip(compiled.columns, compiled.row(row, cursor), strict=True)))
                     for row in cursor.fetchall()])

    @contextmanager
    def atomic(self) -> Iterator[None]:
        """Run the block's statements as one transaction (a no-op inside one already)."""
        if self.in_transaction or self.postgres:
            # PostgreSQL's multi-statement writes are one statement (store_answer).
            yield
            return
        # SQLite's driver connection is in autocommit (study.db); writers take the
        # write lock up front.
        self.cursor().execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self.driver.rollback()
            raise
        self.driver.commit()

    def close(self) -> None:
        """Close the cursor, unless it was lent (the connection goes back with its owner)."""
        if self._cursor is not None and not self._lent:
            self._cursor.close()
        self._cursor = None


class ParticipantRow:
    """A participant's columns (all but UNREAD) as read, with its study.

    `state` and `answered` are read off the progress index, as on the model (once per
    change: a request reads them several times).
    """

    id: int
    study_id: int
    token: str
    row: int
    progress: int
    age: int | None
    gender: str | None
    completion_code: str
    comments: str | None
    post_answers: list[str] | None
    clip_ids: list[str] | None
    lab: bool
    served_index: int | None
    served_at: datetime | None
    trials_completed_at: datetime | None
    finished_at: datetime | None
    lease_expires_at: datetime
    #: The step the participant is at (consent .. done).
    state: str
    #: How many trials are answered: the index of the next trial.
    answered: int

    def __init__(self, values: dict[str, Any], study: StudySnapshot) -> None:
        """Hold a participant's column values and its study's snapshot."""
        self.study = study
        self.stored(values)

    def stored(self, values: dict[str, Any]) -> None:
        """Take on column values that were just written to (or read from) the database."""
        self.__dict__.update(values)
        self.state = steps.state_of(self.progress, self.study.trial_count)
        self.answered = steps.answered_count(self.progress, self.finished_at is not None)


def read(db: Db, token: str) -> ParticipantRow:
    """Read a participant by token, with its study's snapshot."""
    statement = db.sql("read", lambda: _READ)
    cursor = db.run(statement, {"token": token})
    values = cursor.fetchone()
    if values is None:
        raise NotFound("unknown participant token")
    row = statement.row(values, cursor)
    study = load_snapshot(db, row[_STUDY_ID], row[-1])
    return ParticipantRow(dict(zip(_COLUMNS, row[:-1], strict=True)), study)


def _guarded_update(columns: tuple[str, ...]) -> Update:
    """Return the UPDATE of some columns of a participant still at the progress read."""
    return (
        update(PARTICIPANTS)
        .where(PARTICIPANTS.c.id == bindparam("pid"),
               PARTICIPANTS.c.progress == bindparam("seen"))
        .values({key: bindparam(f"p_{key}", type_=PARTICIPANTS.c[key].type)
                 for key in columns})
    )


def _parameters(participant: ParticipantRow, values: Mapping[str, Any],
                prefix: str = "p_") -> dict[str, Any]:
    """Return a guarded write's parameters: the row, the progress read, the values."""
    params = {f"{prefix}{key}": value for key, value in values.items()}
    params.update(pid=participant.id, seen=participant.progress)
    return params


def write(db: Db, participant: ParticipantRow, values: dict[str, Any]) -> None:
    """Update a participant's columns with one UPDATE; the row takes the values on.

    Raises Conflict, writing nothing, if the progress moved on since the read.
    """
    columns = tuple(values)
    statement = db.sql(("write", columns), lambda: _guarded_update(columns))
    if db.run(statement, _parameters(participant, values)).rowcount != 1:
        raise Conflict(participant.token)
    participant.stored(values)


def mark_served(db: Db, participant_id: int, index: int, now: datetime) -> None:
    """Record when trial `index` was first served, unless it was answered meanwhile."""
    # One conditional UPDATE: the WHERE clause is checked again under the row lock it
    # takes, so a concurrent answer is never stamped with a stale index.
    db.run(db.sql("mark_served", lambda: _MARK_SERVED), {
        "pid": participant_id, "at_index": index, "at_step": steps.trial_step(index),
        "now": now,
    })


def stored_answer(db: Db, participant_id: int, index: int) -> Record | None:
    """Return the stored answer to trial `index`, if there is one."""
    return db.execute(STORED_ANSWER, {"pid": participant_id, "index": index}).first()


def store_answer(db: Db, participant: ParticipantRow, answer: dict[str, Any],
                 values: dict[str, Any]) -> None:
    """Insert an answer's responses row and update the participant's columns with it.

    Raises Conflict, storing nothing, if the progress moved on since the read.
    """
    columns = tuple(key for key in answer if key != "participant_id")
    if db.postgres:
        # One statement: the guarded UPDATE, and the INSERT only of a row it changed
        # (PostgreSQL runs a data-modifying WITH once, to completion).
        statement = db.sql(("answer", columns, tuple(values)),
                           lambda: _answer_after_update(columns, tuple(values)))
        params = _parameters(participant, values)
        params.update({f"r_{key}": answer[key] for key in columns})
        if db.run(statement, params).rowcount != 1:
            raise Conflict(participant.token)
        participant.stored(values)
        return
    with db.atomic():
        write(db, participant, values)
        insert_answer = db.sql(("insert_answer", columns), lambda: insert(RESPONSES).values(
            {key: bindparam(key, type_=RESPONSES.c[key].type)
             for key in ("participant_id", *columns)}))
        db.run(insert_answer, {**answer, "participant_id": participant.id})


def _answer_after_update(answer: tuple[str, ...], values: tuple[str, ...]) -> ClauseElement:
    """Return the INSERT of an answer selecting from the guarded UPDATE of its participant.

    Built once per set of columns (a handful: the last trial, a lab participant).
    """
    progressed = _guarded_update(values).returning(PARTICIPANTS.c.id).cte("progressed")
    chosen = select(progressed.c.id, *(bindparam(f"r_{key}", type_=RESPONSES.c[key].type)
                                       for key in answer))
    return (insert(RESPONSES)
            .from_select(["participant_id", *answer], chosen, include_defaults=False)
            .add_cte(progressed))
