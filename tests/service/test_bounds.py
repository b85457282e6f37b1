"""Bounded input: what PostgreSQL refused with a 500, or a job failed on
later, or a small upload expanded into gigabytes, is a 4xx with a message at the API, the same on both
backends, and nothing is stored.

Embedded mode (jobs in threads of the API process) over SQLite and PostgreSQL (the `db_url` fixture).
"""

from __future__ import annotations

import io
import pickle
import tracemalloc
import zipfile
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from agents.data import InvalidBufferError
from benchmarks.upload_bomb import npz_with_raw_member, pickle_with_big_value
from service.api.app import create_app
from service.settings import Settings
from service.store import from_csv, from_npz
from tests.service import toy_agent
from tests.service.test_store import FERMI

toy_agent.register()
API = "/api/v1"
TRAIN = {"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit", "budget": 5}
INT32_MAX = 2**31 - 1  # PostgreSQL INTEGER, the id columns of runs, policies, datasets and schedules
INT64_MAX = 2**63 - 1  # BIGINT: OFFSET


def _client(db_url: str, **settings: Any) -> Iterator[TestClient]:
    app = create_app(Settings(database_url=db_url, redis_url=None, **settings))
    with TestClient(app) as c:
        yield c


@pytest.fixture
def client(db_url: str) -> Iterator[TestClient]:
    yield from _client(db_url)


def _counts(client: TestClient) -> tuple[int, int, int]:
    """Runs, datasets and schedules stored: a refused request must leave all three unchanged."""
    return (client.get(f"{API}/runs").json()["total"], len(client.get(f"{API}/datasets").json()),
            len(client.get(f"{API}/schedules").json()))


def _loc(response: Any) -> list[Any]:
    loc: list[Any] = response.json()["detail"][0]["loc"]
    return loc


# -- case 6: ids and offsets beyond the database's integer ranges ----------------------------------
def _id_routes(client: TestClient) -> list[tuple[str, str, str]]:
    """(method, path template, id parameter) of every operation with an integer path parameter."""
    found = []
    for path, operations in client.get("/openapi.json").json()["paths"].items():
        for method, operation in operations.items():
            for param in operation.get("parameters", []):
                if param["in"] == "path" and param["schema"].get("type") == "integer":
                    found.append((method.upper(), path, param["name"]))
    return found


def test_every_id_route_answers_422_beyond_int32_and_404_within(client: TestClient) -> None:
    routes = _id_routes(client)
    templates = {path for _, path, _ in routes}
    # the routes listed here; a new id route is covered without being named here
    assert {f"{API}/runs/{{run_id}}", f"{API}/runs/{{run_id}}/events", f"{API}/policies/{{policy_id}}",
            f"{API}/datasets/{{dataset_id}}", f"{API}/schedules/{{schedule_id}}"} <= templates
    for method, path, name in routes:
        for value in (INT32_MAX + 1, 2**63, -1, 0):
            r = client.request(method, path.replace(f"{{{name}}}", str(value)))
            assert r.status_code == 422, (method, path, value, r.status_code, r.text)
            assert ["path", name] in [e["loc"] for e in r.json()["detail"]], (method, path, r.text)
        if method in ("GET", "DELETE"):
            r = client.request(method, path.replace(f"{{{name}}}", str(INT32_MAX)))
            assert r.status_code == 404, (method, path, r.status_code, r.text)


def test_offsets_and_id_filters_are_bounded(client: TestClient) -> None:
    for path in ("/runs", "/policies", "/audit", f"/runs/{INT32_MAX}/episodes"):
        r = client.get(f"{API}{path}", params={"offset": INT64_MAX + 1})
        assert r.status_code == 422 and _loc(r) == ["query", "offset"], (path, r.text)
    for path in ("/runs", "/policies", "/audit"):
        r = client.get(f"{API}{path}", params={"offset": INT64_MAX})
        assert r.status_code == 200 and r.json()["items"] == [], (path, r.text)
    r = client.get(f"{API}/audit", params={"run": INT32_MAX + 1})
    assert r.status_code == 422 and _loc(r) == ["query", "run"]


@pytest.mark.parametrize(("path", "body", "field"), [
    ("/runs", {**TRAIN, "dataset": INT32_MAX + 1}, "dataset"),
    ("/runs", {"kind": "verify", "machine": "fermi-sim", "policy": INT32_MAX + 1}, "policy"),
    ("/runs", {**TRAIN, "budget": INT32_MAX + 1}, "budget"),
    ("/runs", {**TRAIN, "checkpoint_every": 2**63}, "checkpoint_every"),
    ("/machines/fermi-sim/correct", {"policy": INT32_MAX + 1}, "policy"),
    ("/machines/fermi-sim/active-policy", {"policy": INT32_MAX + 1}, "policy"),
])
def test_ids_in_bodies_are_bounded(client: TestClient, path: str, body: dict[str, Any], field: str) -> None:
    before = _counts(client)
    r = client.post(f"{API}{path}", json=body)
    assert r.status_code == 422 and _loc(r) == ["body", field], r.text
    assert _counts(client) == before


def test_every_integer_the_api_takes_has_a_maximum(client: TestClient) -> None:
    """The schema guard: a new integer parameter or body field without bounds fails here, not on PostgreSQL."""
    schema = client.get("/openapi.json").json()
    components = schema["components"]["schemas"]
    unbounded = []

    def check(where: str, prop: dict[str, Any]) -> None:
        for option in prop.get("anyOf", [prop]):
            if option.get("type") == "integer" and "maximum" not in option:
                unbounded.append(where)
            if option.get("type") == "array":
                check(f"{where}[]", option.get("items", {}))

    request_models = set()
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            for param in operation.get("parameters", []):
                check(f"{method} {path} {param['name']}", param["schema"])
            for content in operation.get("requestBody", {}).get("content", {}).values():
                ref = content["schema"].get("$ref", "")
                request_models.add(ref.rsplit("/", 1)[-1])
    for name in request_models - {""}:
        for field, prop in components[name].get("properties", {}).items():
            check(f"{name}.{field}", prop)
    assert request_models >= {"RunCreate", "CorrectRequest", "PromoteRequest", "ScheduleCreate"}
    assert unbounded == []


@pytest.mark.parametrize("seed", [1e30, 10**30, -1, 2**32])
def test_seeds_are_bounded(client: TestClient, seed: Any) -> None:
    """Accepted before, the seed failed in the job (numpy and torch take 0 .. 2**32-1)."""
    before = _counts(client)
    for path, body in (("/runs", {**TRAIN, "seed": seed}),
                       ("/machines/fermi-sim/correct", {"max_steps": 5, "seed": seed})):
        r = client.post(f"{API}{path}", json=body)
        assert r.status_code == 422 and _loc(r) == ["body", "seed"], (path, r.text)
    assert _counts(client) == before


# -- case 7: other 500s ------------------------------------------------------------------------------
@pytest.mark.parametrize("raw", [b"Infinity", b"-Infinity", b"NaN", b"1e999"])
def test_non_finite_json_is_refused_everywhere(client: TestClient, raw: bytes) -> None:
    before = _counts(client)
    bodies = {
        "/runs": b'{"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit", "params": {"max_action": %s}}',
        "/schedules": b'{"name": "n", "machine": "fermi-sim", "cron": "0 2 * * *", "algorithm": "quadfit", '
                      b'"budget": 5, "params": {"explore_scale": %s}}',
        "/machines/fermi-sim/correct": b'{"max_steps": 5, "seed": %s}',
    }
    for path, template in bodies.items():
        r = client.post(f"{API}{path}", content=template % raw, headers={"content-type": "application/json"})
        assert r.status_code == 422, (path, r.text)
        assert "finite" in r.json()["detail"][0]["msg"], r.text
    assert _counts(client) == before


def test_non_finite_params_as_strings_are_refused_naming_the_field(client: TestClient) -> None:
    """pydantic reads the string 'Infinity' as a float: the params check refuses what a config lets through."""
    r = client.post(f"{API}/runs", json={**TRAIN, "params": {"max_action": "Infinity"}})  # the toy agent's config
    assert r.status_code == 422 and _loc(r) == ["body", "params", "max_action"], r.text
    r = client.post(f"{API}/runs", json={**TRAIN, "algorithm": "naf2", "params": {"reward_scale": "Infinity"}})
    assert r.status_code == 422 and _loc(r) == ["body", "params", "reward_scale"], r.text
    r = client.post(f"{API}/runs", json={**TRAIN, "params": {"max_action": 0.05}})
    assert r.status_code == 202, r.text  # finite values still pass


def test_names_and_lengths_are_checked_before_storing(client: TestClient) -> None:
    before = _counts(client)
    fermi = FERMI.read_bytes()
    r = client.post(f"{API}/datasets", files={"file": ("x" * 300 + ".pkl", fermi)})
    assert r.status_code == 422 and _loc(r) == ["body", "name"] and "304 characters" in r.text, r.text
    r = client.post(f"{API}/datasets", files={"file": (FERMI.name, fermi)}, data={"machine": "m" * 200})
    assert r.status_code == 422 and _loc(r) == ["body", "machine"], r.text
    r = client.post(f"{API}/datasets", files={"file": (FERMI.name, fermi)}, data={"name": "n" * 257})
    assert r.status_code == 422 and _loc(r) == ["body", "name"], r.text
    r = client.post(f"{API}/schedules", json={"name": "s", "machine": "fermi-sim", "algorithm": "quadfit",
                                              "budget": 5, "cron": "0 " + " " * 200 + "2 * * *"})
    assert r.status_code == 422 and _loc(r) == ["body", "cron"], r.text
    assert _counts(client) == before
    r = client.post(f"{API}/datasets", files={"file": ("x" * 300 + ".pkl", fermi)}, data={"name": "short"})
    assert r.status_code == 201, r.text  # a long file name is fine when a name is given


@pytest.mark.parametrize("cron", ["0 0 31 2 *", "0 0 30 2 *", "0 0 31 4,6,9,11 *"])
def test_a_cron_that_never_fires_is_422(client: TestClient, cron: str) -> None:
    r = client.post(f"{API}/schedules", json={"name": "never", "machine": "fermi-sim", "algorithm": "quadfit",
                                              "budget": 5, "cron": cron})
    assert r.status_code == 422 and _loc(r) == ["body", "cron"] and "never fires" in r.text, r.text
    assert client.get(f"{API}/schedules").json() == []
    r = client.post(f"{API}/schedules", json={"name": "leap", "machine": "fermi-sim", "algorithm": "quadfit",
                                              "budget": 5, "cron": "0 0 29 2 *"})
    assert r.status_code == 201, r.text  # rare but real: every leap year


def _fermi(rows: dict[str, int], width: int = 4) -> bytes:
    return pickle.dumps({"obs1": np.zeros((rows.get("obs1", 3), width)), "acts": np.zeros((rows.get("acts", 3), width)),
                         "rews": np.zeros(rows.get("rews", 3)), "obs2": np.zeros((rows.get("obs2", 3), width)),
                         "done": np.zeros(rows.get("done", 3))})


@pytest.mark.parametrize("key", ["obs1", "acts", "rews", "obs2", "done"])
def test_fermi_pickle_with_unequal_row_counts_is_422(client: TestClient, key: str) -> None:
    r = client.post(f"{API}/datasets", files={"file": ("rows.pkl", _fermi({key: 2}))})
    assert r.status_code == 422 and "rows" in r.json()["detail"], r.text
    assert client.get(f"{API}/datasets").json() == []


# -- case 8: uploads bounded in bytes and in decoded size, widths checked against the machine ----------
def _peak_mb(call: Any) -> tuple[Any, float]:
    tracemalloc.start()
    try:
        result = call()
        return result, tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def test_pickle_of_repeated_references_is_refused_before_it_expands(client: TestClient) -> None:
    """11 KB of pickle that unpickled into a (25, 1000, 1000) array: 685 MB at peak, 69 MB stored."""
    row = [0.0] * 1000
    block = [row] * 1000
    bomb = pickle.dumps({"obs1": [block] * 25, "acts": [block] * 25, "rews": [0.0] * 25, "obs2": [block] * 25,
                         "done": [0.0] * 25})
    assert len(bomb) < 20_000
    r, peak = _peak_mb(lambda: client.post(f"{API}/datasets", files={"file": ("bomb.pkl", bomb)}))
    assert r.status_code == 413 and "75,000,050 numbers" in r.json()["detail"], r.text
    assert "BEAMTUNE_MAX_UPLOAD_VALUES" in r.json()["detail"]
    assert peak < 50, f"{peak:.0f} MB at peak for a refused upload"
    assert client.get(f"{API}/datasets").json() == []


def _npz_bomb(values: int) -> bytes:
    """An .npz whose obs member expands to `values` float64 zeros, written without holding them."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for key, shape in (("obs", (values // 4, 4)), ("actions", (1, 4)), ("rewards", (1,)), ("next_obs", (1, 4)),
                           ("terminated", (1,)), ("truncated", (1,))):
            with archive.open(f"{key}.npy", "w", force_zip64=True) as member:
                head = io.BytesIO()
                np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": shape})
                member.write(head.getvalue())
                left = int(np.prod(shape)) * 8
                chunk = bytes(1 << 20)
                while left:
                    member.write(chunk[:min(left, len(chunk))])
                    left -= min(left, len(chunk))
    return out.getvalue()


def test_npz_that_expands_is_refused_from_its_headers(client: TestClient) -> None:
    """584 KB of .npz expanded to 600 MB before anything was checked."""
    bomb = _npz_bomb(30_000_000)  # 240 MB of zeros
    assert len(bomb) < 1_000_000
    r, peak = _peak_mb(lambda: client.post(f"{API}/datasets", files={"file": ("bomb.npz", bomb)}))
    assert r.status_code == 413 and "30,000,011 numbers" in r.json()["detail"], r.text
    assert peak < 50, f"{peak:.0f} MB at peak for a refused upload"
    assert client.get(f"{API}/datasets").json() == []


def test_uploads_are_capped_in_bytes_and_csv_rows(db_url: str) -> None:
    for client in _client(db_url, max_upload_bytes=20_000, max_upload_values=1_000, max_json_bytes=10_000):
        csv = ("obs_0,action_0,reward,next_obs_0,terminated,truncated\n" + "0.5,0.1,-0.2,0.6,0,0\n" * 100).encode()
        r = client.post(f"{API}/datasets", files={"file": ("rows.csv", csv)})  # 600 numbers: fits
        assert r.status_code == 201 and r.json()["n_transitions"] == 100, r.text
        r = client.post(f"{API}/datasets", files={"file": ("more.csv", csv + b"0.5,0.1,-0.2,0.6,0,0\n" * 100)})
        assert r.status_code == 413 and "1,000 allowed" in r.json()["detail"], r.text
        r = client.post(f"{API}/datasets", files={"file": ("big.csv", csv + b"0" * 20_000)})
        assert r.status_code == 413 and "BEAMTUNE_MAX_UPLOAD_BYTES" in r.json()["detail"], r.text
        # far beyond the cap: refused from the declared length, before the body is read
        r = client.post(f"{API}/datasets", files={"file": ("huge.csv", csv + b"0" * 2_000_000)})
        assert r.status_code == 413 and "BEAMTUNE_MAX_UPLOAD_BYTES" in r.json()["detail"], r.text
        # chunked (no declared length): refused once the bytes read pass the cap
        r = client.post(f"{API}/datasets", content=iter([b"0" * 65_536] * 32),
                        headers={"content-type": "multipart/form-data; boundary=x"})
        assert r.status_code == 413 and "BEAMTUNE_MAX_UPLOAD_BYTES" in r.json()["detail"], r.text
        r = client.post(f"{API}/runs", json={**TRAIN, "params": {"explore_scale": 0.5}, "x": "y" * 50_000})
        assert r.status_code == 413 and "BEAMTUNE_MAX_JSON_BYTES" in r.json()["detail"], r.text
        r = client.post(f"{API}/runs", content=iter([b'{"kind": "train", "x": "', b"y" * 50_000, b'"}']),
                        headers={"content-type": "application/json"})
        assert r.status_code == 413 and "BEAMTUNE_MAX_JSON_BYTES" in r.json()["detail"], r.text
        assert [d["name"] for d in client.get(f"{API}/datasets").json()] == ["rows.csv"]


def test_widths_are_checked_against_the_machine(client: TestClient) -> None:
    three = _fermi({}, width=3)
    r = client.post(f"{API}/datasets", files={"file": ("three.pkl", three)}, data={"machine": "fermi-sim"})
    assert r.status_code == 422 and "machine 'fermi-sim' has 4 actuators" in r.json()["detail"], r.text
    r = client.post(f"{API}/datasets", files={"file": ("three.pkl", three)}, data={"machine": "nowhere"})
    assert r.status_code == 422 and _loc(r) == ["body", "machine"], r.text  # case 10: a machine that does not exist
    assert client.get(f"{API}/datasets").json() == []
    # without a machine the widths are checked when a training run would use it
    dataset = client.post(f"{API}/datasets", files={"file": ("three.pkl", three)}).json()
    before = _counts(client)
    r = client.post(f"{API}/runs", json={**TRAIN, "dataset": dataset["id"]})
    assert r.status_code == 422 and _loc(r) == ["body", "dataset"] and "4 actuators" in r.text, r.text
    assert _counts(client) == before
    r = client.post(f"{API}/datasets", files={"file": (FERMI.name, FERMI.read_bytes())}, data={"machine": "fermi-sim"})
    assert r.status_code == 201, r.text


# -- case 10: accepted at the API, failing later --------------------------------------------------------
@pytest.mark.parametrize(("body", "field"), [
    ({"algorithm": "naf2", "params": {"hidden_sizes": [0]}}, ["body", "params", "hidden_sizes", 0]),
    ({"algorithm": "naf2", "params": {"hidden_sizes": [-1]}}, ["body", "params", "hidden_sizes", 0]),
    ({"algorithm": "naf2", "params": {"hidden_sizes": [1e7, 1e7]}}, ["body", "params", "hidden_sizes", 0]),
    ({"algorithm": "naf2", "params": {"hidden_sizes": [8] * 5}}, ["body", "params", "hidden_sizes"]),
    ({"algorithm": "naf2", "params": {"buffer_size": 1e15}}, ["body", "params", "buffer_size"]),
    ({"algorithm": "naf", "params": {"batch_size": 10**9}}, ["body", "params", "batch_size"]),
    ({"algorithm": "ae-dyna-sac", "params": {"net_arch": [10**7]}}, ["body", "params", "net_arch", 0]),
    ({"algorithm": "ae-dyna-sac", "params": {"epoch_steps": 10**7, "max_epochs": 1000}},
     ["body", "params", "epoch_steps"]),
    ({"algorithm": "me-trpo", "params": {"net_arch": [0, 64]}}, ["body", "params", "net_arch", 0]),
])
def test_agent_params_are_range_checked_before_a_run_is_queued(
    client: TestClient, body: dict[str, Any], field: list[Any]
) -> None:
    before = _counts(client)
    r = client.post(f"{API}/runs", json={**TRAIN, **body})
    assert r.status_code == 422, r.text
    assert _loc(r) == field, r.text
    assert _counts(client) == before


@pytest.mark.parametrize(("algorithm", "params", "field", "words"), [
    ("ae-dyna-sac", {"initial_steps": 20, "ensemble": {"validation_fraction": 0.99}},
     ["body", "params", "ensemble", "validation_fraction"], "no row to train on"),
    ("me-trpo", {"n_steps": 100_000, "n_envs": 4096}, ["body", "params", "n_steps"], "GiB"),
])
def test_a_config_that_would_fail_in_its_job_is_refused_before_a_run_exists(
    client: TestClient, algorithm: str, params: dict[str, Any], field: list[Any], words: str
) -> None:
    """Each field in its range, the config as a whole not: one failed in its first model fit after 49 real writes,
    the other allocated 6.1 GiB per rollout array. Refused at the API: no run, no job, no write to the machine;
    and as a schedule's params, before the schedule could create such runs."""
    before, writes = _counts(client), client.get(f"{API}/audit").json()["total"]
    r = client.post(f"{API}/runs", json={**TRAIN, "algorithm": algorithm, "params": params})
    assert r.status_code == 422 and _loc(r) == field, r.text
    assert words in r.json()["detail"][0]["msg"] and len(r.content) < 4096, r.text
    r = client.post(f"{API}/schedules", json={"name": "nightly", "machine": "fermi-sim", "algorithm": algorithm,
                                              "budget": 5, "cron": "0 3 * * *", "params": params})
    assert r.status_code == 422 and _loc(r) == field, r.text
    assert _counts(client) == before and client.get(f"{API}/audit").json()["total"] == writes


def test_the_bounds_admit_every_default() -> None:
    """pydantic does not validate defaults: a bound that excluded a tuned default would pass unnoticed,
    and then refuse the default when it comes back as a param (a saved config, a schedule's params)."""
    from agents.registry import ALGORITHMS, config_class

    for name in ALGORITHMS:
        cls = config_class(name)
        defaults = cls().model_dump()
        assert cls.model_validate(defaults).model_dump() == defaults, name


# -- uploads whose refusal repeated the upload, or whose loader read another member than the one checked ----
def test_npz_raw_member_named_like_a_key_is_refused_by_its_name(client: TestClient) -> None:
    """Valid <key>.npy members plus a raw `obs`: the size check read `obs.npy`, numpy's loader took `obs`
    (600 MiB of zeros from a 612 KB file) and the 422 repeated it."""
    bomb = npz_with_raw_member(64 << 20)
    assert len(bomb) < 200_000
    r = client.post(f"{API}/datasets", files={"file": ("bomb.npz", bomb)})
    assert r.status_code == 422 and len(r.content) < 4096, r.text[:300]
    assert "'obs'" in r.json()["detail"] and "<key>.npy" in r.json()["detail"], r.text
    assert client.get(f"{API}/datasets").json() == []


def test_a_refused_pickle_names_its_key_and_never_repeats_the_value(client: TestClient) -> None:
    """A 5 MB non-numeric value gave a 26 MB 422 (numpy's message quotes the value)."""
    r = client.post(f"{API}/datasets", files={"file": ("big.pkl", pickle_with_big_value(5_000_000))})
    assert r.status_code == 422 and len(r.content) < 4096, r.text[:300]
    assert "'obs1'" in r.json()["detail"] and "bytes of length 5,000,000" in r.json()["detail"], r.text


def test_field_errors_name_the_field_without_its_value(client: TestClient) -> None:
    """FastAPI's 422 carries each refused value as `input`: a 500 KB `name` came back whole."""
    r = client.post(f"{API}/datasets", files={"file": ("rows.csv", b"x")}, data={"name": "n" * 500_000})
    assert r.status_code == 422 and len(r.content) < 4096, r.text[:300]
    error = r.json()["detail"][0]
    assert error["loc"] == ["body", "name"] and "input" not in error and "256" in error["msg"], error


def _opened_members(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Every member name a zipfile.ZipFile opens from here on."""
    opened: list[str] = []
    real = zipfile.ZipFile.open

    def spy(self: zipfile.ZipFile, name: Any, *args: Any, **kwargs: Any) -> Any:
        opened.append(name.filename if isinstance(name, zipfile.ZipInfo) else name)
        return real(self, name, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", spy)
    return opened


def _npz(members: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return out.getvalue()


def _npy(array: Any) -> bytes:
    out = io.BytesIO()
    np.lib.format.write_array(out, np.asarray(array))
    return out.getvalue()


VALID = {f"{key}.npy": _npy(np.zeros((1, 4) if key in ("obs", "actions", "next_obs") else (1,)))
         for key in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")}


def test_the_npz_loader_reads_only_members_it_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    valid, bomb = _npz(VALID), npz_with_raw_member(1 << 20)
    opened = _opened_members(monkeypatch)
    assert len(from_npz(valid, max_values=100)) == 1
    assert set(opened) == set(VALID)  # each by its exact name
    opened.clear()
    with pytest.raises(InvalidBufferError, match="'obs'"):
        from_npz(bomb, max_values=100)
    assert opened == []  # refused from the directory: no member was opened, the raw `obs` least of all


def test_an_npz_member_whose_header_lies_about_its_size_is_refused_unread(monkeypatch: pytest.MonkeyPatch) -> None:
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": (1, 4)})
    liar = head.getvalue() + bytes(8 << 20)  # says 4 numbers, holds 8 MB
    reads: list[int] = []
    real_read = zipfile.ZipExtFile.read

    def counted(self: zipfile.ZipExtFile, n: int = -1) -> bytes:
        data = real_read(self, n)
        reads.append(len(data))
        return data

    monkeypatch.setattr(zipfile.ZipExtFile, "read", counted)
    with pytest.raises(InvalidBufferError, match=r"'obs.npy' says shape \(1, 4\) of <f8 \(32 bytes of data\)"):
        from_npz(_npz({**VALID, "obs.npy": liar}), max_values=100)
    assert sum(reads) < 1 << 16  # headers only
    with pytest.raises(InvalidBufferError, match=r"'obs\.npy' holds 'O'-kind values"):
        from_npz(_npz({**VALID, "obs.npy": _npy(np.array([None] * 4, dtype=object))}), max_values=100)
    with pytest.raises(InvalidBufferError, match=r"no readable \.npy header"):
        from_npz(_npz({**VALID, "obs.npy": b"\x93NUMPY\x01\x00\xff\xff{'descr'"}), max_values=100)


def test_an_npz_with_duplicate_members_is_refused() -> None:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as archive, pytest.warns(UserWarning, match="Duplicate name"):
        for name, data in VALID.items():
            archive.writestr(name, data)
        archive.writestr("obs.npy", _npy(np.zeros((1000, 4))))
    with pytest.raises(InvalidBufferError, match=r"duplicate members: 'obs\.npy'"):
        from_npz(out.getvalue(), max_values=100)


# -- CSV: lone \r line ends, and fields beyond the csv module's limit ---------------------------------------
CSV_ROWS = "obs_0,action_0,reward,next_obs_0,terminated,truncated\n0.5,0.1,-0.2,0.6,0,0\n0.6,0.2,-0.1,0.7,1,0\n"


def test_csv_with_lone_cr_line_ends_reads_as_with_lf() -> None:
    lf = from_csv(CSV_ROWS.encode())
    for ending in ("\r", "\r\n"):
        other = from_csv(CSV_ROWS.replace("\n", ending).encode(), max_values=12)
        assert len(other) == 2 and np.array_equal(other.obs, lf.obs) and np.array_equal(other.rewards, lf.rewards)


def test_csv_with_an_over_long_field_is_refused_with_its_line() -> None:
    long = CSV_ROWS + '"' + "1" * 200_000 + '",0,0,0,0,0\n'
    with pytest.raises(InvalidBufferError, match="CSV line 4 is malformed: field larger than field limit"):
        from_csv(long.encode())
    with pytest.raises(InvalidBufferError, match=r"row 2 \(line 3\) has a non-numeric value in column 'reward'"):
        from_csv(CSV_ROWS.replace("-0.1", "x" * 100_000).encode())


def test_csv_line_ends_and_malformed_files_through_the_api(client: TestClient) -> None:
    r = client.post(f"{API}/datasets", files={"file": ("cr.csv", CSV_ROWS.replace("\n", "\r").encode())})
    assert r.status_code == 201 and r.json()["n_transitions"] == 2, r.text
    long = CSV_ROWS + '"' + "1" * 200_000 + '",0,0,0,0,0\n'
    r = client.post(f"{API}/datasets", files={"file": ("long.csv", long.encode())})
    assert r.status_code == 422 and "line 4" in r.json()["detail"] and len(r.content) < 4096, r.text[:300]
    assert [d["name"] for d in client.get(f"{API}/datasets").json()] == ["cr.csv"]
