"""Datasets of imported transitions: create (parse, check, store), read, list, delete."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

from sqlalchemy import Engine, delete, func, select, update
from sqlalchemy.orm import Session, sessionmaker

from service.db.models import Dataset, Run, TransitionRow
from service.store.codec import F64
from service.store.formats import check_width, detect_format, read_buffer
from service.store.transitions import insert_transitions


class DatasetInUse(ValueError):
    """A dataset that a queued or running offline training still reads cannot be deleted."""


def create_dataset(
    engine: Engine,
    sessions: sessionmaker[Session],
    name: str,
    content: bytes,
    filename: str,
    machine: str | None = None,
    *,
    actuators: int | None = None,
    max_values: int | None = None,
) -> Dataset:
    """Parse an uploaded buffer (pickle, .npz or CSV) and store it as a dataset of imported transitions.

    Everything is checked before anything is stored: the decoded size (`max_values` numbers, before
    decoding), the values, and with `actuators` (the machine's count) the observation and action widths.
    """
    fmt = detect_format(filename)
    data = read_buffer(content, fmt, max_values=max_values)
    if actuators is not None:
        check_width(data, actuators, f"machine '{machine}'" if machine else "the machine")
    with sessions() as session:
        dataset = Dataset(name=name, machine=machine, format=fmt, n_transitions=len(data),
                          sha256=hashlib.sha256(content).hexdigest())
        session.add(dataset)
        session.commit()
    insert_transitions(engine, data, dataset_id=dataset.id, machine=machine)
    return dataset


def get_dataset(session: Session, dataset_id: int) -> Dataset | None:
    return session.get(Dataset, dataset_id)


def dataset_named(session: Session, name: str) -> Dataset | None:
    return session.scalar(select(Dataset).where(Dataset.name == name))


def list_datasets(session: Session) -> Sequence[Dataset]:
    return session.scalars(select(Dataset).order_by(Dataset.id)).all()


def delete_dataset(session: Session, dataset_id: int) -> bool:
    """Delete a dataset and its transitions (False: there was none). Finished runs that trained on it keep
    their record (their `dataset_id` is cleared); an active one keeps the dataset alive."""
    from service.db.models import ACTIVE_STATUSES

    if session.get(Dataset, dataset_id) is None:
        return False
    busy = session.scalar(select(func.count()).where(Run.dataset_id == dataset_id, Run.status.in_(ACTIVE_STATUSES)))
    if busy:
        raise DatasetInUse(f"dataset {dataset_id} is read by {busy} queued or running run(s)")
    session.execute(update(Run).where(Run.dataset_id == dataset_id).values(dataset_id=None))
    session.execute(delete(TransitionRow).where(TransitionRow.dataset_id == dataset_id))
    session.execute(delete(Dataset).where(Dataset.id == dataset_id))
    return True


def dataset_width(session: Session, dataset_id: int) -> tuple[int, int] | None:
    """Observation and action widths of a stored dataset (from its first transition; None if it has none)."""
    row = session.execute(select(TransitionRow.obs, TransitionRow.action).where(TransitionRow.dataset_id == dataset_id)
                          .order_by(TransitionRow.id).limit(1)).first()
    if row is None:
        return None
    return len(row.obs) // F64.itemsize, len(row.action) // F64.itemsize
