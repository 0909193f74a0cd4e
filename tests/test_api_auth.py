"""Access control: each role against each route class, and the loopback-only rule."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from api.cli import check_bind
from mollsvc.cli import UsageError
from tests.api_helpers import make_app

ADMIN, ANALYST, VEHICLE, OTHER_VEHICLE = "adm-token", "ana-token", "veh-token", "veh2-token"


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory):
    data_dir = tmp_path_factory.mktemp("auth")
    # create the mission first, without tokens, then serve it with tokens bound to it
    with TestClient(make_app(data_dir)) as open_client:
        mission = open_client.post("/missions", json={"scene": "dubai-sample"}).json()["id"]
        other = open_client.post("/missions", json={"scene": "dubai-sample"}).json()["id"]
    tokens = {
        ADMIN: {"role": "admin"},
        ANALYST: {"role": "analyst"},
        VEHICLE: {"role": "vehicle", "mission": mission},
        OTHER_VEHICLE: {"role": "vehicle", "mission": other},
    }
    with TestClient(make_app(data_dir, tokens=tokens)) as client:
        yield client, mission


ROUTES = {
    "create mission": ("post", "/missions", {"json": {"scene": "dubai-sample"}}),
    "push samples": (
        "post",
        "/missions/{m}/samples",
        {"json": {"batch_id": "auth-{who}", "samples": []}},
    ),
    "read mission": ("get", "/missions/{m}", {}),
    "read prior": ("get", "/missions/{m}/prior?x=318600&y=2777400&radius=10", {}),
    "list scenes": ("get", "/scenes", {}),
    "read scene": ("get", "/scenes/dubai-sample", {}),
    "metrics": ("get", "/metrics", {}),
    "health": ("get", "/healthz", {}),
    "start export job": ("post", "/missions/{m}/exports/costmap", {"json": {}}),
    "apply offset": (
        "post",
        "/missions/{m}/alignment/apply",
        {"json": {"offset_x": 0.0, "offset_y": 0.0}},
    ),
    "list jobs": ("get", "/jobs", {}),
    # allowed, these reach validation: the mission has no examples, the waypoints are bad
    "start alignment job": ("post", "/missions/{m}/alignment", {"json": {}}),
    "start route job": (
        "post",
        "/routes",
        {"json": {"mission": "{m}", "waypoints": {"coordinates": [[0, 0]]}}},
    ),
}
ALLOWED_STATUS = {"start alignment job": 422, "start route job": 422}

# who → route → allowed
ALLOWED = {
    None: {"health"},
    ADMIN: set(ROUTES),
    ANALYST: {
        "read mission",
        "read prior",
        "list scenes",
        "read scene",
        "metrics",
        "health",
        "start export job",
        "list jobs",
        "start alignment job",
        "start route job",
    },
    VEHICLE: {"push samples", "read mission", "read prior", "health", "start route job"},
    OTHER_VEHICLE: {"health"},
}


@pytest.mark.parametrize("who", list(ALLOWED), ids=lambda w: w or "anonymous")
@pytest.mark.parametrize("route", list(ROUTES))
def test_role_matrix(setup, who, route) -> None:
    client, mission = setup
    method, path, kwargs = ROUTES[route]
    headers = {"Authorization": f"Bearer {who}"} if who else {}
    kwargs = {k: _fill(v, who, mission) for k, v in kwargs.items()}
    r = getattr(client, method)(path.format(m=mission), headers=headers, **kwargs)
    if route in ALLOWED[who] and route in ALLOWED_STATUS:
        assert r.status_code == ALLOWED_STATUS[route], (route, who, r.status_code, r.text)
    elif route in ALLOWED[who]:
        assert r.status_code < 400, (route, who, r.status_code, r.text)
    else:
        assert r.status_code == (401 if who is None else 403), (route, who, r.status_code)


def _fill(value: object, who: str | None, mission: str) -> object:
    if isinstance(value, dict):
        return {k: _fill(v, who, mission) for k, v in value.items()}
    if isinstance(value, str):
        return value.replace("{who}", who or "anon").replace("{m}", mission)
    return value


def test_unknown_token_is_401(setup) -> None:
    client, mission = setup
    r = client.get(f"/missions/{mission}", headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401


def test_access_token_query_parameter_for_map_clients(setup) -> None:
    client, mission = setup
    assert client.get(f"/missions/{mission}?access_token={ANALYST}").status_code == 200


def test_vehicle_lists_only_its_own_mission(setup) -> None:
    client, mission = setup
    ids = client.get("/missions", headers={"Authorization": f"Bearer {VEHICLE}"}).json()
    assert ids == [mission]


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.10"])
def test_without_tokens_only_loopback_may_be_bound(host) -> None:
    with pytest.raises(UsageError, match="loopback"):
        check_bind(host, has_tokens=False)
    check_bind(host, has_tokens=True)


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1"])
def test_loopback_is_always_allowed(host) -> None:
    check_bind(host, has_tokens=False)


def test_serve_refuses_a_public_address_without_tokens(tmp_path, capsys, monkeypatch) -> None:
    from api.cli import main

    monkeypatch.delenv("MOLLSVC_TOKENS", raising=False)
    assert main(["serve", "--data-dir", str(tmp_path), "--host", "0.0.0.0"]) == 2
    assert "loopback" in capsys.readouterr().err
