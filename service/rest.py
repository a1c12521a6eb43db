"""REST transport (FastAPI): decode → engine → encode; errors mapped once.

Bodies are JSON (binary payloads base64) or `application/x-protobuf` carrying the gRPC
messages (answers then come back as protobuf too), so frames need not be inflated.
"""
from __future__ import annotations

import asyncio
import logging
import json

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from google.protobuf.message import DecodeError
from pydantic import ValidationError

from wire.v1 import policy_pb2 as pb

from . import pbconvert
from .engine import Engine, model_info
from wire.errors import Code, ServiceError, invalid
from .metrics import CONTENT_TYPE_LATEST
from .schemas import (CloseJSON, CreateSessionJSON, ErrorJSON, SessionJSON, StepJSON,
                      StepResponseJSON, TextJSON)
from .sessions import key_matches, owner_of

log = logging.getLogger("vldrive.rest")
PROTO = "application/x-protobuf"
_ERRORS = {s: {"model": ErrorJSON} for s in (401, 404, 409, 413, 422, 429, 503, 504)}


def _error_response(e: ServiceError) -> JSONResponse:
    headers = {}
    if e.retry_after_s is not None:
        headers["Retry-After"] = str(max(1, round(e.retry_after_s)))
    return JSONResponse({"error": e.to_dict()}, status_code=e.http_status, headers=headers)


def _wants_proto(request: Request) -> bool:
    return (request.headers.get("content-type", "").startswith(PROTO)
            or PROTO in request.headers.get("accept", ""))


def create_app(engine: Engine) -> FastAPI:
    settings = engine.settings
    metrics = engine.metrics
    app = FastAPI(title="VLDrive policy server", version="1",
                  description="Stateful driving sessions: open a session with an instruction, "
                              "stream sensor frames, get waypoints and controls back.")
    app.state.engine = engine

    @app.middleware("http")
    async def guard(request: Request, call_next):
        path = request.url.path
        route = request.scope.get("route")
        try:
            if path.startswith("/v1/"):
                if settings.api_key is not None:
                    auth = request.headers.get("authorization", "")
                    token = request.headers.get("x-api-key")      # as gRPC accepts it
                    if token is None and auth.lower().startswith("bearer "):
                        token = auth[7:]
                    if token is None or not key_matches(token, settings.api_key):
                        raise ServiceError(Code.UNAUTHENTICATED,
                                           "authorization: missing or wrong API key")
                    request.state.owner = owner_of(token)
                else:
                    request.state.owner = None
                size = request.headers.get("content-length")
                if size is not None and int(size) > settings.max_body_bytes:
                    raise ServiceError(Code.PAYLOAD_TOO_LARGE,
                                       f"body: {size} bytes exceed the limit of "
                                       f"{settings.max_body_bytes}")
            response = await call_next(request)
        except ServiceError as e:
            response = _error_response(e)
        except Exception:                        # a bug: still an answer, and still counted
            log.exception("unhandled error on %s", path)
            response = _error_response(ServiceError(Code.INTERNAL, "internal error"))
        route = request.scope.get("route")
        name = getattr(route, "path", "unmatched")
        if name not in ("/metrics",):
            metrics.requests.labels("rest", name, str(response.status_code)).inc()
        return response

    @app.exception_handler(ServiceError)
    async def service_error(_request: Request, e: ServiceError):
        # (rejections are counted once, where they are decided: engine and session store)
        return _error_response(e)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_request: Request, e: RequestValidationError):
        err = e.errors()[0]
        loc = ".".join(str(x) for x in err["loc"] if x not in ("body",)) or "body"
        return _error_response(invalid(loc, err["msg"]))

    async def body(request: Request, model, message):
        """→ (pydantic model or None, protobuf message or None) from either body format.
        Parsing (JSON, base64, validation: ~2 ms for a frame) runs off the event loop."""
        ctype = request.headers.get("content-type", "")
        proto = ctype.startswith(PROTO)
        if ctype and not proto and ctype.split(";")[0].strip().lower() != "application/json":
            raise invalid("content-type", f"must be application/json or {PROTO}, got {ctype!r}")
        # read incrementally and stop at the limit: a chunked body carries no Content-Length
        # for the guard to check, and reading 400 MB whole before refusing it costs 400 MB
        chunks, n = [], 0
        async for chunk in request.stream():
            n += len(chunk)
            if n > settings.max_body_bytes:
                raise ServiceError(Code.PAYLOAD_TOO_LARGE, f"body: more than "
                                   f"{settings.max_body_bytes} bytes (the limit)")
            chunks.append(chunk)
        raw = b"".join(chunks)
        return await run_in_threadpool(parse_body, raw, proto, model, message)

    def parse_body(raw: bytes, proto: bool, model, message):
        if proto:
            msg = message()
            try:
                msg.ParseFromString(raw)
            except DecodeError as e:
                raise invalid("body", f"not a valid {message.DESCRIPTOR.full_name}: {e}") from None
            return None, msg
        try:
            data = json.loads(raw or b"{}")
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise invalid("body", f"not valid JSON: {e}") from None
        except RecursionError:
            raise invalid("body", "not valid JSON: nested too deeply") from None
        except ValueError as e:              # e.g. an integer of more than 4300 digits
            raise invalid("body", f"not valid JSON: {e}") from None
        try:
            return model.model_validate(data), None
        except ValidationError as e:
            err = e.errors()[0]
            loc = ".".join(str(x) for x in err["loc"]) or "body"
            raise invalid(loc, err["msg"]) from None

    def reply(request: Request, d: dict, to_msg):
        if _wants_proto(request):
            return Response(to_msg(d).SerializeToString(), media_type=PROTO)
        return d

    # ------------------------------------------------------------------ routes
    @app.post("/v1/sessions", response_model=SessionJSON, responses=_ERRORS, status_code=201,
              summary="Open a session", openapi_extra={"requestBody": {"content": {
                  "application/json": {"schema": CreateSessionJSON.model_json_schema()},
                  PROTO: {"schema": {"type": "string", "format": "binary",
                                     "description": "vldrive.v1.CreateSessionRequest"}}},
                  "required": False}})
    async def create_session(request: Request):
        j, m = await body(request, CreateSessionJSON, pb.CreateSessionRequest)
        if m is not None:
            args = (m.vehicle_id, bytes(m.instruction), m.options.frame_window,
                    m.options.lm_frame_stride)
        else:
            args = (j.vehicle_id, j.instruction, j.options.frame_window,
                    j.options.lm_frame_stride)
        d = await run_in_threadpool(engine.create_session, request.state.owner, *args)
        r = reply(request, d, pbconvert.session_msg)
        if isinstance(r, dict):
            return JSONResponse(r, status_code=201)
        r.status_code = 201
        return r

    @app.get("/v1/sessions/{session_id}", response_model=SessionJSON, responses=_ERRORS,
             summary="Session state summary")
    async def get_session(session_id: str, request: Request):
        return reply(request, engine.get_session(session_id, request.state.owner),
                     pbconvert.session_msg)

    @app.delete("/v1/sessions/{session_id}", response_model=CloseJSON, responses=_ERRORS,
                summary="Close a session")
    async def close_session(session_id: str, request: Request):
        d = engine.close_session(session_id, request.state.owner)
        return reply(request, d, lambda x: pb.CloseSessionResponse(**x))

    async def text_op(request: Request, session_id: str, kind: str):
        j, m = await body(request, TextJSON,
                          pb.SetInstructionRequest if kind == "instruction" else pb.AddNoticeRequest)
        if m is not None:
            raw = bytes(getattr(m, kind))
        else:
            raw = getattr(j, kind)
            if raw is None:
                raise invalid(kind, "field required")
        fn = engine.set_instruction if kind == "instruction" else engine.add_notice
        d = await run_in_threadpool(fn, session_id, request.state.owner, raw)
        return reply(request, d, pbconvert.session_msg)

    text_body = lambda name, msg: {"requestBody": {"content": {  # noqa: E731
        "application/json": {"schema": {"type": "object", "required": [name],
                                        "properties": {name: {"type": "string"}}}},
        PROTO: {"schema": {"type": "string", "format": "binary", "description": msg}}},
        "required": True}}

    @app.post("/v1/sessions/{session_id}/instruction", response_model=SessionJSON,
              responses=_ERRORS, summary="Set a new navigation instruction (clears the LM's "
              "frame cache, keeps the memory bank)",
              openapi_extra=text_body("instruction", "vldrive.v1.SetInstructionRequest"))
    async def set_instruction(session_id: str, request: Request):
        return await text_op(request, session_id, "instruction")

    @app.post("/v1/sessions/{session_id}/notice", response_model=SessionJSON, responses=_ERRORS,
              summary="Add a notice", openapi_extra=text_body("notice",
                                                              "vldrive.v1.AddNoticeRequest"))
    async def add_notice(session_id: str, request: Request):
        return await text_op(request, session_id, "notice")

    @app.post("/v1/sessions/{session_id}/steps", response_model=StepResponseJSON,
              responses=_ERRORS, summary="Step one sensor frame",
              openapi_extra={"requestBody": {"content": {
                  "application/json": {"schema": StepJSON.model_json_schema(
                      ref_template="#/components/schemas/{model}")},
                  PROTO: {"schema": {"type": "string", "format": "binary",
                                     "description": "vldrive.v1.StepRequest"}}},
                  "required": True}})
    async def step(session_id: str, request: Request):
        engine.check_room()                      # a full queue refuses before the body is read
        j, m = await body(request, StepJSON, pb.StepRequest)
        def submit():
            inp = pbconvert.step_input(m) if m is not None else j.to_input()
            return engine.step(session_id, request.state.owner, inp)
        fut = await run_in_threadpool(submit)
        # the step completes (or is dropped) as a whole even if this client goes away
        outcome = await asyncio.wrap_future(fut)
        if _wants_proto(request):
            return Response(pbconvert.step_response(outcome).SerializeToString(), media_type=PROTO)
        return outcome.to_dict()

    @app.get("/v1/model", summary="Preset, sensor spec and limits")
    async def get_model():
        return model_info(engine)

    @app.get("/livez", summary="The process is up")
    async def livez():
        return {"status": "ok"}

    @app.get("/readyz", summary="Model loaded and warmed up, not draining")
    async def readyz():
        if engine.ready.is_set() and not engine.draining:
            return {"status": "ready", "preset": engine.model.cfg.name}
        return JSONResponse({"status": "draining" if engine.draining else "starting"},
                            status_code=503)

    @app.get("/metrics", summary="Prometheus metrics")
    async def prom():
        return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)

    return app
