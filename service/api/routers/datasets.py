"""Datasets of imported transitions: upload (multipart), list, get, export (CSV or .npz), delete."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, HTTPException, Query, UploadFile
from fastapi.responses import Response

from service.api.deps import PrincipalDep, SessionDep, StateDep
from service.api.errors import not_found
from service.api.schemas import DatasetOut, DbId
from service.runs.requests import RunSpecError
from service.settings import known_machines
from service.store import (
    DatasetInUse,
    create_dataset,
    dataset_named,
    delete_dataset,
    get_dataset,
    list_datasets,
    load_transitions,
    to_csv,
    to_npz,
)

router = APIRouter(prefix="/datasets", tags=["datasets"])
NAME_LENGTH = 256  # datasets.name is VARCHAR(256)
MACHINE_LENGTH = 128  # datasets.machine is VARCHAR(128)


@router.post("", status_code=201, responses={413: {"description": "file or its decoded content too large"}})
def upload(
    state: StateDep,
    session: SessionDep,
    _: PrincipalDep,
    file: Annotated[UploadFile, File(description="FERMI pickle (.pkl), .npz or .csv")],
    name: Annotated[str | None, Form(min_length=1, max_length=NAME_LENGTH)] = None,
    machine: Annotated[str | None, Form(min_length=1, max_length=MACHINE_LENGTH,
                                        description="the machine it was recorded on (its widths are checked)")] = None,
) -> DatasetOut:
    """Everything is checked before anything is stored: the name, the machine, the size in bytes, the decoded
    size (before decoding), the values and, for a machine, one observation and action value per actuator."""
    filename = file.filename or "upload"
    if name is None and len(filename) > NAME_LENGTH:
        raise HTTPException(422, detail=[{"loc": ["body", "name"], "type": "value_error",
                                          "msg": f"the file name has {len(filename)} characters and names the "
                                                 f"dataset unless `name` is given: give a name of at most "
                                                 f"{NAME_LENGTH}"}])
    name = name or filename
    actuators = None
    if machine is not None:
        machines = known_machines(state.settings)
        if machine not in machines:
            known = ", ".join(sorted(machines))
            raise RunSpecError(("body", "machine"), f"unknown machine '{machine}'; known: {known}")
        actuators = len(machines[machine].reference)
    if dataset_named(session, name) is not None:
        raise HTTPException(409, detail=f"a dataset named '{name}' exists already")
    limit = state.settings.max_upload_bytes
    content = file.file.read(limit + 1)
    if len(content) > limit:
        raise HTTPException(413, detail=f"the file is larger than {limit} bytes (BEAMTUNE_MAX_UPLOAD_BYTES)")
    dataset = create_dataset(state.engine, state.sessions, name, content, filename, machine=machine,
                             actuators=actuators, max_values=state.settings.max_upload_values)
    return DatasetOut.model_validate(dataset)


@router.get("")
def list_all(session: SessionDep) -> list[DatasetOut]:
    return [DatasetOut.model_validate(d) for d in list_datasets(session)]


@router.get("/{dataset_id}")
def get_one(dataset_id: DbId, session: SessionDep) -> DatasetOut:
    dataset = get_dataset(session, dataset_id)
    if dataset is None:
        raise not_found("dataset", dataset_id)
    return DatasetOut.model_validate(dataset)


@router.delete("/{dataset_id}", status_code=204)
def delete(dataset_id: DbId, session: SessionDep, _: PrincipalDep) -> Response:
    """The dataset and its transitions go; runs that trained on it keep their record. 409 while one reads it."""
    try:
        deleted = delete_dataset(session, dataset_id)
    except DatasetInUse as exc:
        raise HTTPException(409, detail=str(exc)) from None
    if not deleted:
        raise not_found("dataset", dataset_id)
    session.commit()
    return Response(status_code=204)


@router.get("/{dataset_id}/export", response_class=Response)
def export(
    dataset_id: DbId, state: StateDep, session: SessionDep,
    format: Annotated[str, Query(pattern="^(csv|npz)$")] = "npz",
) -> Response:
    if get_dataset(session, dataset_id) is None:
        raise not_found("dataset", dataset_id)
    data = load_transitions(state.engine, dataset_ids=[dataset_id])
    disposition = {"Content-Disposition": f'attachment; filename="dataset-{dataset_id}.{format}"'}
    if format == "csv":
        return Response(to_csv(data), media_type="text/csv", headers=disposition)
    return Response(to_npz(data), media_type="application/octet-stream", headers=disposition)
