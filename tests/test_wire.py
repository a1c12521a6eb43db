"""The wire package: the JSON mapping's strictness and spellings, the one code table, errors
as gRPC rich details, ModelInfo's messages round-tripping the dicts they describe."""
import base64
import math

import grpc
import pytest
from google.rpc import error_details_pb2, status_pb2

from wire import jsonmap
from wire import status as wire_status
from wire.errors import (CODE_FOR_GRPC, GRPC_STATUS, HTTP_STATUS, Code, ServiceError,
                         code_for_http, invalid)
from wire.v1 import policy_pb2 as pb


def refused(body, cls=pb.StepRequest) -> ServiceError:
    with pytest.raises(ServiceError) as e:
        jsonmap.from_dict(body, cls)
    assert e.value.code == Code.INVALID_ARGUMENT
    assert e.value.message.startswith(f"{e.value.field}: ")
    return e.value


STEP = {"frame_index": 3, "speed": 1.5, "cameras": {}}


def test_both_spellings_text_fields_and_base64():
    m = jsonmap.from_dict({"frameIndex": 4, "speed": 1, "cameras": {"front": {"encoded": "QUJD"}},
                           "deadlineMs": 20, "instruction": "Turn left.",
                           "lidar": base64.b64encode(b"\0" * 16).decode()}, pb.StepRequest)
    assert (m.frame_index, m.deadline_ms, m.instruction) == (4, 20.0, b"Turn left.")
    assert m.cameras["front"].encoded == b"ABC" and m.lidar == b"\0" * 16
    # a lone surrogate arrives as the invalid UTF-8 it stands for (the server names the field)
    m = jsonmap.from_dict({**STEP, "notice": "bad \udc80"}, pb.StepRequest)
    assert m.notice == b"bad \xed\xb2\x80"
    # NaN / Infinity literals reach the field (the server refuses them by name)
    assert math.isnan(jsonmap.from_dict({**STEP, "speed": math.nan}, pb.StepRequest).speed)
    assert jsonmap.from_dict({**STEP, "speed": -math.inf}, pb.StepRequest).speed == -math.inf


@pytest.mark.parametrize("body,field,message", [
    ({**STEP, "frame_index": True}, "frame_index", "Input should be a valid integer"),
    ({**STEP, "frame_index": "2"}, "frame_index", "Input should be a valid integer"),
    ({**STEP, "frame_index": 2.0}, "frame_index", "Input should be a valid integer"),
    ({**STEP, "frame_index": 2 ** 63}, "frame_index",
     "Input should be less than or equal to 9223372036854775807"),
    ({**STEP, "frame_index": -2 ** 63 - 1}, "frame_index",
     "Input should be greater than or equal to -9223372036854775808"),
    ({"speed": 1, "cameras": {}}, "frame_index", "Field required"),
    ({**STEP, "speed": None}, "speed", "Field required"),
    ({**STEP, "speed": "fast"}, None, None),          # the parser's own refusal: names the body
    ({**STEP, "speed": True}, "speed", "Input should be a valid number"),
    ({**STEP, "speed": 1e39}, "speed", "1e+39 is out of range for float32 (|value| <= 3.4e38)"),
    ({**STEP, "lidar": "%%%"}, "lidar", "not valid base64"),
    ({**STEP, "lidar": 5}, "lidar", "not valid base64"),
    ({**STEP, "instruction": 5}, "instruction", "Input should be a valid string"),
    ({**STEP, "instrucion": "x"}, "instrucion", "unknown field of vldrive.v1.StepRequest"),
    ({**STEP, "frameIndex": 4}, "frameIndex", "given twice (as 'frame_index' and 'frameIndex')"),
    ({**STEP, "cameras": []}, "cameras", "Input should be an object"),
    ({**STEP, "cameras": {"front": None}}, "cameras.front", "must not be null"),
    ({**STEP, "cameras": {"front": {"raw": {"height": -1}}}}, "cameras.front.raw.height",
     "Input should be greater than or equal to 0"),
    ({**STEP, "cameras": {"front": {"raw": {"heigth": 1}}}}, "cameras.front.raw.heigth",
     "unknown field of vldrive.v1.RawImage"),
    ({**STEP, "cameras": {"front": {"encoded": "", "raw": {}}}}, "cameras.front",
     "at most one of encoded, raw"),
    ([1], "body", "Input should be an object"),
])
def test_strictness_names_the_field(body, field, message):
    e = refused(body)
    if field is None:
        assert e.field == "body" and "vldrive.v1.StepRequest" in e.message
    else:
        assert (e.field, e.message) == (field, f"{field}: {message}")


def test_hostile_json():
    for raw, start in [(b"[" * 100_000, "body: not valid JSON: nested too deeply"),
                       (b'{"frame_index": ' + b"9" * 5000 + b"}", "body: not valid JSON: "),
                       (b"{", "body: not valid JSON: "), (b"\xff", "body: not valid JSON: ")]:
        with pytest.raises(ServiceError) as e:
            jsonmap.parse(raw, pb.StepRequest)
        assert e.value.message.startswith(start) and e.value.field == "body"
    assert jsonmap.parse(b"", pb.CreateSessionRequest) == pb.CreateSessionRequest()


def test_answers_keep_every_field_snake_case_and_numbers():
    d = jsonmap.to_dict(pb.Session(session_id="s", frames_seen=3, last_frame_index=-1))
    assert d["frames_seen"] == 3 and d["last_frame_index"] == -1 and d["memory_bytes"] == 0
    assert d["notices"] == [] and d["instruction"] == "" and "options" not in d
    big = 2 ** 60 + 1                                  # not exact in a double: a string
    assert jsonmap.to_dict(pb.StepResponse(frame_index=big))["frame_index"] == str(big)
    # text fields print as strings, and the lenient parser (the SDK's) ignores unknown fields
    req = pb.StepRequest(instruction=b"Turn left.", lidar=b"\x01")
    d = jsonmap.to_dict(req)
    assert d["instruction"] == "Turn left." and d["lidar"] == "AQ=="
    assert jsonmap.from_dict({**d, "new_field": 1}, pb.StepRequest, strict=False) == req
    e = jsonmap.to_dict(wire_status.error_response(invalid("speed", "bad")))
    assert e == {"error": {"code": "INVALID_ARGUMENT", "message": "speed: bad", "field": "speed"}}


def test_one_code_table_both_ways():
    assert set(HTTP_STATUS) == set(GRPC_STATUS) == set(Code)
    for code in Code:
        if code is not Code.PAYLOAD_TOO_LARGE:
            assert CODE_FOR_GRPC[GRPC_STATUS[code]] is code
    assert CODE_FOR_GRPC[grpc.StatusCode.RESOURCE_EXHAUSTED] is Code.RESOURCE_EXHAUSTED
    assert code_for_http(409) is Code.FAILED_PRECONDITION     # the server's bodies say ABORTED
    assert code_for_http(413) is Code.PAYLOAD_TOO_LARGE and code_for_http(502) is Code.UNAVAILABLE
    assert code_for_http(418) is Code.INVALID_ARGUMENT and code_for_http(599) is Code.INTERNAL


def test_rich_status_details_round_trip():
    e = ServiceError(Code.PAYLOAD_TOO_LARGE, "body: too big", field="body", retry_after_s=2.5)
    st = wire_status.to_grpc_status(e)
    assert st.code == grpc.StatusCode.RESOURCE_EXHAUSTED and st.details == "body: too big"
    md = dict(st.trailing_metadata)
    assert md["retry-after"] == "2"                   # for clients that read no details
    rich = status_pb2.Status.FromString(md[wire_status.DETAILS_KEY])
    info = error_details_pb2.ErrorInfo()
    assert rich.details[0].Unpack(info) and (info.reason, info.domain) == (
        "PAYLOAD_TOO_LARGE", "vldrive.v1")
    err = wire_status.from_grpc(st.code, st.details, st.trailing_metadata)
    assert (err.code, err.message, err.field, err.retry_after_s) == (
        "PAYLOAD_TOO_LARGE", "body: too big", "body", 2.5)
    plain = wire_status.from_grpc(*(lambda s: (s.code, s.details, s.trailing_metadata))(
        wire_status.to_grpc_status(ServiceError(Code.INTERNAL, "internal error"))))
    assert not plain.HasField("field") and not plain.HasField("retry_after_s")
    # a status that is not the server's (no details, or details of another status) is None
    assert wire_status.from_grpc(grpc.StatusCode.UNAVAILABLE, "down", ()) is None
    assert wire_status.from_grpc(grpc.StatusCode.INTERNAL, "x", st.trailing_metadata) is None


def test_model_info_messages_hold_the_dicts():
    """Every preset's sensor spec goes into SensorSpec and comes back as the same dict (the
    SDK's ModelInfo.sensor_spec), so the simulator reads what the server publishes."""
    from service.messages import model_info_msg
    from sim.client import ModelInfo
    from vldrive.config import PRESETS, sensor_spec

    limits = {"max_sessions": 64, "session_ttl_s": 300.0, "max_batch": 8, "queue_size": 256,
              "default_deadline_ms": 1000.0, "max_body_bytes": 2 ** 33, "max_frame_window": 40,
              "max_lm_frame_stride": 8, "max_text_tokens": 128, "default_frame_window": 40,
              "default_lm_frame_stride": 2, "end_threshold": 0.5}
    for name, make in PRESETS.items():
        spec = sensor_spec(make())
        d = {"preset": name, "dtype": "fp32", "checkpoint": None, "parameters": 12345,
             "sensor_spec": spec, "limits": dict(limits)}
        m = model_info_msg(d)
        info = ModelInfo.from_pb(pb.ModelInfo.FromString(m.SerializeToString()))
        assert info.sensor_spec == spec and info.limits == limits, name
        assert info.checkpoint is None and info.parameters == 12345
        assert ModelInfo.from_json(jsonmap.to_dict(m)) == info
    # a key the .proto does not describe fails loudly instead of vanishing
    with pytest.raises(ServiceError) as e:
        model_info_msg({**d, "sensor_spec": {**spec, "new_key": 1}})
    assert e.value.field == "new_key"
