"""The OpenAPI document: generated from the .proto's descriptors, every $ref resolves, and it
passes a real validator (openapi-spec-validator)."""
import pytest
from fastapi.testclient import TestClient

from service.rest import PROTO, create_app
from wire import openapi
from wire.v1 import policy_pb2 as pb

from service_helpers import make_engine


@pytest.fixture(scope="module")
def spec():
    eng = make_engine()
    try:
        yield TestClient(create_app(eng)).get("/openapi.json").json()
    finally:
        eng.stop()


def _refs(node, out):
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "$ref":
                out.append(v)
            else:
                _refs(v, out)
    elif isinstance(node, list):
        for v in node:
            _refs(v, out)
    return out


def _resolve(doc, ref):
    assert ref.startswith("#/"), ref
    node = doc
    for part in ref[2:].split("/"):
        assert isinstance(node, dict) and part in node, f"{ref} does not resolve ({part})"
        node = node[part]
    return node


def test_every_ref_resolves(spec):
    refs = _refs(spec, [])
    assert len(refs) > 20
    for ref in refs:
        _resolve(spec, ref)


def test_passes_openapi_spec_validator(spec):
    from openapi_spec_validator import validate
    validate(spec)                      # raises on an invalid document


def test_schemas_are_the_proto_messages(spec):
    schemas = spec["components"]["schemas"]
    for name, desc in pb.DESCRIPTOR.message_types_by_name.items():
        s = schemas[name]
        assert s["title"] == desc.full_name
        assert set(s["properties"]) == {f.name for f in desc.fields}, name
    step = schemas["StepRequest"]
    assert step["required"] == ["frame_index", "speed", "cameras"]
    assert step["properties"]["instruction"]["type"] == "string"            # text, not base64
    assert "contentEncoding" not in step["properties"]["instruction"]
    assert step["properties"]["lidar"]["contentEncoding"] == "base64"
    assert step["properties"]["cameras"]["additionalProperties"] == {"$ref": openapi.REF + "Image"}
    assert step["properties"]["frame_index"]["description"] == "strictly increasing per session"
    model = schemas["ModelInfo"]["properties"]
    assert "sensor_spec_json" not in model and model["sensor_spec"] == {
        "allOf": [{"$ref": openapi.REF + "SensorSpec"}]}


def test_operations_carry_both_media_types(spec):
    paths = spec["paths"]
    for path, method, message in [
            ("/v1/sessions", "post", "CreateSessionRequest"),
            ("/v1/sessions/{session_id}/steps", "post", "StepRequest"),
            ("/v1/sessions/{session_id}/instruction", "post", "SetInstructionRequest"),
            ("/v1/sessions/{session_id}/notice", "post", "AddNoticeRequest")]:
        content = paths[path][method]["requestBody"]["content"]
        assert content["application/json"]["schema"] == {"$ref": openapi.REF + message}
        assert content[PROTO]["schema"]["format"] == "binary"
    assert paths["/v1/sessions"]["post"]["requestBody"]["required"] is False
    ok = paths["/v1/sessions/{session_id}/steps"]["post"]["responses"]
    assert ok["200"]["content"]["application/json"]["schema"] == {
        "$ref": openapi.REF + "StepResponse"}
    assert ok["422"]["content"]["application/json"]["schema"] == {
        "$ref": openapi.REF + "ErrorResponse"}
    assert paths["/v1/sessions"]["post"]["responses"]["201"]["content"][
        "application/json"]["schema"] == {"$ref": openapi.REF + "Session"}
    assert paths["/v1/model"]["get"]["responses"]["200"]["content"][
        "application/json"]["schema"] == {"$ref": openapi.REF + "ModelInfo"}
