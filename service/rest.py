"""REST transport (FastAPI): decode → engine → encode; errors mapped once.

Bodies are the wire messages of protos/vldrive/v1/policy.proto, as JSON (protobuf's canonical
JSON mapping, wire/jsonmap.py: binary payloads base64) or as `application/x-protobuf` (answers
then come back as protobuf too), so frames need not be inflated. The OpenAPI document is
generated from the same descriptors (wire/openapi.py).
"""
from __future__ import annotations

import asyncio
import logging

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from google.protobuf.message import DecodeError

from wire import jsonmap, openapi
from wire import status as wire_status
from wire.errors import Code, ServiceError, invalid
from wire.v1 import policy_pb2 as pb

from . import live, messages
from .engine import Engine, model_info
from .metrics import CONTENT_TYPE_LATEST
from .sessions import key_matches, owner_of

log = logging.getLogger("vldrive.rest")
PROTO = "application/x-protobuf"
JSON = "application/json"
_ERRORS = {401: "missing or wrong API key", 404: "no such session",
           409: "frame index not increasing (FAILED_PRECONDITION) or another request for the "
                "session in flight (ABORTED)", 413: "body over the limit",
           422: "invalid argument (the message and `field` name it)",
           429: "session limit or queue full (Retry-After)", 503: "draining",
           504: "the step could not start before its deadline"}
_ERROR_RESPONSES = {s: openapi.error_response(d) for s, d in _ERRORS.items()}


def _error_response(e: ServiceError) -> Response:
    headers = {}
    if e.retry_after_s is not None:
        headers["Retry-After"] = wire_status.retry_after_header(e.retry_after_s)
    return Response(jsonmap.to_json(wire_status.error_response(e)), status_code=e.http_status,
                    headers=headers, media_type=JSON)


def _wants_proto(request: Request) -> bool:
    return (request.headers.get("content-type", "").startswith(PROTO)
            or PROTO in request.headers.get("accept", ""))


def _doc(summary: str, answer: type, request: type | None = None, required: bool = True,
         status: int = 200, answer_text: str = "the answer") -> dict:
    """Route keywords: the OpenAPI operation, its bodies from the wire messages."""
    extra: dict = {"responses": {str(status): openapi.response(answer, answer_text)}}
    if request is not None:
        extra["requestBody"] = openapi.request_body(request, required)
    return {"summary": summary, "responses": _ERROR_RESPONSES, "status_code": status,
            "openapi_extra": extra}


def create_app(engine: Engine) -> FastAPI:
    settings = engine.settings
    metrics = engine.metrics
    app = FastAPI(title="VLDrive policy server", version="1",
                  description="Stateful driving sessions: open a session with an instruction, "
                              "stream sensor frames, get waypoints and controls back.")
    app.state.engine = engine

    def document() -> dict:
        # paths from the routes, every schema from the .proto's descriptors
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version,
                              description=app.description, routes=app.routes)
            doc.setdefault("components", {})["schemas"] = {
                **doc.get("components", {}).get("schemas", {}), **openapi.schemas()}
            app.openapi_schema = doc
        return app.openapi_schema
    app.openapi = document

    @app.middleware("http")
    async def guard(request: Request, call_next):
        path = request.url.path
        route = request.scope.get("route")
        try:
            # /metrics and the API documents are open unless --auth-metrics puts them behind
            # the key too; /livez and /readyz stay open for the orchestrator and the proxy
            guarded = path.startswith("/v1/") or (
                settings.auth_metrics and path in ("/metrics", "/openapi.json", "/docs",
                                                   "/docs/oauth2-redirect", "/redoc"))
            if guarded:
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

    async def body(request: Request, message):
        """→ the request's `message`, from either body format. Parsing (JSON, base64,
        checks: a few ms for a frame) runs off the event loop."""
        ctype = request.headers.get("content-type", "")
        proto = ctype.startswith(PROTO)
        if ctype and not proto and ctype.split(";")[0].strip().lower() != JSON:
            raise invalid("content-type", f"must be {JSON} or {PROTO}, got {ctype!r}")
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
        return await run_in_threadpool(parse_body, raw, proto, message)

    def parse_body(raw: bytes, proto: bool, message):
        if proto:
            msg = message()
            try:
                msg.ParseFromString(raw)
            except DecodeError as e:
                raise invalid("body", f"not a valid {message.DESCRIPTOR.full_name}: {e}") from None
            return msg
        return jsonmap.parse(raw, message)

    def reply(request: Request, msg, status: int = 200) -> Response:
        if _wants_proto(request):
            return Response(msg.SerializeToString(), status_code=status, media_type=PROTO)
        return Response(jsonmap.to_json(msg), status_code=status, media_type=JSON)

    # ------------------------------------------------------------------ routes
    @app.post("/v1/sessions", **_doc("Open a session", pb.Session, pb.CreateSessionRequest,
                                     required=False, status=201,
                                     answer_text="the new session"))
    async def create_session(request: Request):
        m = await body(request, pb.CreateSessionRequest)
        d = await run_in_threadpool(engine.create_session, request.state.owner, m.vehicle_id,
                                    bytes(m.instruction), m.options.frame_window,
                                    m.options.lm_frame_stride)
        return reply(request, messages.session_msg(d), 201)

    @app.get("/v1/sessions/{session_id}", **_doc("Session state summary", pb.Session))
    async def get_session(session_id: str, request: Request):
        return reply(request, messages.session_msg(
            engine.get_session(session_id, request.state.owner)))

    @app.delete("/v1/sessions/{session_id}", **_doc("Close a session", pb.CloseSessionResponse))
    async def close_session(session_id: str, request: Request):
        return reply(request, messages.close_msg(
            engine.close_session(session_id, request.state.owner)))

    async def text_op(request: Request, session_id: str, kind: str):
        # the session is the URL's; a session_id in the body is ignored
        m = await body(request, pb.SetInstructionRequest if kind == "instruction"
                       else pb.AddNoticeRequest)
        fn = engine.set_instruction if kind == "instruction" else engine.add_notice
        d = await run_in_threadpool(fn, session_id, request.state.owner, bytes(getattr(m, kind)))
        return reply(request, messages.session_msg(d))

    @app.post("/v1/sessions/{session_id}/instruction",
              **_doc("Set a new navigation instruction (clears the LM's frame cache, keeps the "
                     "memory bank)", pb.Session, pb.SetInstructionRequest))
    async def set_instruction(session_id: str, request: Request):
        return await text_op(request, session_id, "instruction")

    @app.post("/v1/sessions/{session_id}/notice",
              **_doc("Add a notice", pb.Session, pb.AddNoticeRequest))
    async def add_notice(session_id: str, request: Request):
        return await text_op(request, session_id, "notice")

    @app.post("/v1/sessions/{session_id}/steps",
              **_doc("Step one sensor frame", pb.StepResponse, pb.StepRequest,
                     answer_text="waypoints, controls and timings of this frame"))
    async def step(session_id: str, request: Request):
        engine.check_room()                      # a full queue refuses before the body is read
        m = await body(request, pb.StepRequest)

        def submit():
            return engine.step(session_id, request.state.owner, messages.step_input(m))
        fut = await run_in_threadpool(submit)
        # the step completes (or is dropped) as a whole even if this client goes away
        outcome = await asyncio.wrap_future(fut)
        return reply(request, messages.step_response(outcome))

    @app.get("/v1/model", **_doc("Preset, sensor spec and limits", pb.ModelInfo))
    async def get_model(request: Request):
        return reply(request, messages.model_info_msg(model_info(engine)))

    @app.get("/livez", summary="The process is up")
    async def livez():
        return {"status": "ok"}

    @app.get("/readyz", summary="Model loaded and warmed up, not draining, state store up")
    async def readyz():
        if engine.ready.is_set() and not engine.draining:
            # with a journal, a replica that cannot reach it would answer every journalled
            # session 503: the proxy should send them elsewhere
            if engine.journal is not None and not await run_in_threadpool(engine.journal.ping):
                return JSONResponse({"status": "state store unreachable"}, status_code=503)
            return {"status": "ready", "preset": engine.model.cfg.name}
        return JSONResponse({"status": "draining" if engine.draining else "starting"},
                            status_code=503)           # (probes, not API messages)

    @app.get("/metrics", summary="Prometheus metrics")
    async def prom():
        return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)

    live.install(app, engine)                    # /ui and /v1/live/* (service/live.py)
    return app
