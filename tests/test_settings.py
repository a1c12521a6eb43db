"""service/settings.py: flags and env, and the refusals that keep a server from starting open."""
import pytest
from fastapi.testclient import TestClient

from service.rest import create_app
from service.settings import ServerSettings

from service_helpers import make_engine


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.5", "::1", "localhost"])
def test_loopback_needs_no_key(host):
    assert ServerSettings(host=host).validate().api_key is None


@pytest.mark.parametrize("host", ["0.0.0.0", "10.1.2.3", "::", "vldrive.internal"])
def test_beyond_loopback_without_a_key_is_refused(host):
    with pytest.raises(ValueError) as e:
        ServerSettings(host=host).validate()
    assert str(e.value).startswith(f"api_key: refusing to serve on {host} without an API key")
    assert ServerSettings(host=host, api_key="k1,k2").validate().api_key == "k1,k2"
    assert ServerSettings(host=host, allow_unauthenticated=True).validate().api_key is None


def test_env_an_empty_key_is_no_key_and_booleans_parse():
    s = ServerSettings.from_env({"VLDRIVE_API_KEY": " , ", "VLDRIVE_HOST": "0.0.0.0",
                                 "VLDRIVE_ALLOW_UNAUTHENTICATED": "1"}).validate()
    assert s.api_key is None and s.allow_unauthenticated
    with pytest.raises(ValueError, match="api_key: refusing to serve on 0.0.0.0"):
        ServerSettings.from_env({"VLDRIVE_API_KEY": "", "VLDRIVE_HOST": "0.0.0.0"}).validate()
    with pytest.raises(ValueError, match="VLDRIVE_ALLOW_UNAUTHENTICATED: expected a boolean"):
        ServerSettings.from_env({"VLDRIVE_ALLOW_UNAUTHENTICATED": "maybe"})


def test_auth_metrics_needs_a_key():
    with pytest.raises(ValueError, match="auth_metrics: needs an API key"):
        ServerSettings(auth_metrics=True).validate()


@pytest.mark.parametrize("auth_metrics", [False, True])
def test_metrics_and_docs_behind_the_key_only_when_asked(auth_metrics):
    eng = make_engine(api_key="s3cret", auth_metrics=auth_metrics)
    try:
        c = TestClient(create_app(eng))
        for path in ("/metrics", "/openapi.json"):
            r = c.get(path)
            if auth_metrics:
                assert r.status_code == 401, (path, r.text)
                assert r.json()["error"]["code"] == "UNAUTHENTICATED"
                assert c.get(path, headers={"x-api-key": "s3cret"}).status_code == 200
                assert c.get(path, headers={"authorization": "Bearer nope"}).status_code == 401
            else:
                assert r.status_code == 200, (path, r.text)
        # health stays open for the orchestrator and the proxy; the API needs the key always
        assert c.get("/livez").status_code == 200
        assert c.get("/v1/model").status_code == 401
        assert c.get("/v1/model", headers={"x-api-key": "s3cret"}).status_code == 200
    finally:
        eng.stop()


def test_keys_never_reach_the_logs(caplog):
    import logging
    key, wrong = "k3y-never-logged", "wr0ng-never-logged"
    eng = make_engine(api_key=key)
    try:
        with caplog.at_level(logging.DEBUG):
            c = TestClient(create_app(eng))
            h = {"authorization": f"Bearer {key}"}
            sid = c.post("/v1/sessions", json={"instruction": "Turn left."}, headers=h).json()
            c.get(f"/v1/sessions/{sid['session_id']}", headers=h)
            assert c.get("/v1/model", headers={"x-api-key": wrong}).status_code == 401
            c.delete(f"/v1/sessions/{sid['session_id']}", headers=h)
        # the server's loggers (the test client's own httpx log names the URLs it fetched)
        text = "\n".join(r.getMessage() for r in caplog.records
                         if r.name.split(".")[0] in ("vldrive", "uvicorn", "service", "grpc"))
        assert "session created" in text                 # the logs were captured
        assert key not in text and wrong not in text
        assert sid["session_id"] not in text             # ids appear as digests only
    finally:
        eng.stop()
