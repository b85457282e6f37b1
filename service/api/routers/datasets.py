"""Datasets of imported transitions: upload (multipart), list, get, export (CSV or .npz)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, HTTPException, Query, UploadFile
from fastapi.responses import Response
from sqlalchemy import select

from service.api.deps import PrincipalDep, SessionDep, StateDep
from service.api.errors import not_found
from service.api.schemas import DatasetOut, DbId
from service.db.models import Dataset
from service.store import create_dataset, load_transitions, to_csv, to_npz

router = APIRouter(prefix="/datasets", tags=["datasets"])
MAX_UPLOAD = 512 * 1024 * 1024


@router.post("", status_code=201)
def upload(
    state: StateDep,
    session: SessionDep,
    _: PrincipalDep,
    file: Annotated[UploadFile, File(description="FERMI pickle (.pkl), .npz or .csv")],
    name: Annotated[str | None, Form(max_length=256)] = None,
    machine: Annotated[str | None, Form()] = None,
) -> DatasetOut:
    filename = file.filename or "upload"
    name = name or filename
    if session.scalar(select(Dataset.id).where(Dataset.name == name)) is not None:
        raise HTTPException(409, detail=f"a dataset named '{name}' exists already")
    content = file.file.read(MAX_UPLOAD + 1)
    if len(content) > MAX_UPLOAD:
        raise HTTPException(413, detail=f"file larger than {MAX_UPLOAD} bytes")
    dataset = create_dataset(state.engine, state.sessions, name, content, filename, machine=machine)
    return DatasetOut.model_validate(dataset)


@router.get("")
def list_datasets(session: SessionDep) -> list[DatasetOut]:
    return [DatasetOut.model_validate(d) for d in session.scalars(select(Dataset).order_by(Dataset.id)).all()]


@router.get("/{dataset_id}")
def get_dataset(dataset_id: DbId, session: SessionDep) -> DatasetOut:
    dataset = session.get(Dataset, dataset_id)
    if dataset is None:
        raise not_found("dataset", dataset_id)
    return DatasetOut.model_validate(dataset)


@router.get("/{dataset_id}/export", response_class=Response)
def export(
    dataset_id: DbId, state: StateDep, session: SessionDep,
    format: Annotated[str, Query(pattern="^(csv|npz)$")] = "npz",
) -> Response:
    dataset = session.get(Dataset, dataset_id)
    if dataset is None:
        raise not_found("dataset", dataset_id)
    data = load_transitions(state.engine, dataset_ids=[dataset_id])
    disposition = {"Content-Disposition": f'attachment; filename="dataset-{dataset_id}.{format}"'}
    if format == "csv":
        return Response(to_csv(data), media_type="text/csv", headers=disposition)
    return Response(to_npz(data), media_type="application/octet-stream", headers=disposition)
