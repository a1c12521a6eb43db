"""gRPC transport: a thin servicer over the engine, health service and reflection on.

Errors are mapped once (`_abort`): a ServiceError aborts the RPC with its status and the rich
details of wire/status.py (code, field, retry-after). In the `Drive` stream a rejected frame is
answered in-band (StepResponse.error, the same fields) and the stream goes on; only
session-level failures (unknown session, wrong key) end it.
"""
from __future__ import annotations

import logging
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from wire.v1 import policy_pb2 as pb
from wire.v1 import policy_pb2_grpc as pb_grpc

from wire import status as wire_status
from wire.errors import Code, ServiceError, invalid

from . import messages
from .engine import Engine, model_info
from .sessions import key_matches, owner_of

log = logging.getLogger("vldrive.grpc")
SERVICE = "vldrive.v1.Policy"


def _abort(context, e: ServiceError):
    """End the RPC with the error's status, message and rich details (raises)."""
    context.abort_with_status(wire_status.to_grpc_status(e))


class PolicyServicer(pb_grpc.PolicyServicer):
    TRANSPORT = "grpc"                          # the requests metric's transport label

    def __init__(self, engine: Engine):
        self.engine = engine

    # -- helpers
    def _owner(self, context) -> str | None:
        key = self.engine.settings.api_key
        if key is None:
            return None
        md = dict(context.invocation_metadata())
        token = md.get("x-api-key")
        auth = md.get("authorization", "")
        if token is None and auth.lower().startswith("bearer "):
            token = auth[7:]
        if token is None or not key_matches(token, key):
            raise ServiceError(Code.UNAUTHENTICATED, "authorization: missing or wrong API key")
        return owner_of(token)

    def _call(self, name, context, fn):
        try:
            out = fn(self._owner(context))
            self.engine.metrics.requests.labels(self.TRANSPORT, name, "OK").inc()
            return out
        except ServiceError as e:
            self.engine.metrics.requests.labels(self.TRANSPORT, name, e.grpc_status.name).inc()
            _abort(context, e)

    # -- unary
    def CreateSession(self, request, context):
        return self._call("CreateSession", context, lambda owner: messages.session_msg(
            self.engine.create_session(owner, request.vehicle_id, bytes(request.instruction),
                                       request.options.frame_window,
                                       request.options.lm_frame_stride)))

    def GetSession(self, request, context):
        return self._call("GetSession", context, lambda owner: messages.session_msg(
            self.engine.get_session(request.session_id, owner)))

    def CloseSession(self, request, context):
        return self._call("CloseSession", context, lambda owner: messages.close_msg(
            self.engine.close_session(request.session_id, owner)))

    def SetInstruction(self, request, context):
        return self._call("SetInstruction", context, lambda owner: messages.session_msg(
            self.engine.set_instruction(request.session_id, owner, bytes(request.instruction))))

    def AddNotice(self, request, context):
        return self._call("AddNotice", context, lambda owner: messages.session_msg(
            self.engine.add_notice(request.session_id, owner, bytes(request.notice))))

    def Step(self, request, context):
        def run(owner):
            fut = self.engine.step(request.session_id, owner, messages.step_input(request))
            return messages.step_response(fut.result())
        return self._call("Step", context, run)

    def GetModel(self, request, context):
        return self._call("GetModel", context,
                          lambda owner: messages.model_info_msg(model_info(self.engine)))

    # -- stream
    def Drive(self, request_iterator, context):
        try:
            owner = self._owner(context)
        except ServiceError as e:
            _abort(context, e)
        session_id = None
        for req in request_iterator:
            if session_id is None:
                session_id = req.session_id
                try:
                    self.engine.get_session(session_id, owner)
                except ServiceError as e:
                    _abort(context, e)
            elif req.session_id and req.session_id != session_id:
                yield pb.StepResponse(session_id=session_id, frame_index=req.frame_index,
                                      error=wire_status.error_msg(
                                          invalid("session_id", "one session per stream")))
                continue
            try:
                fut = self.engine.step(session_id, owner, messages.step_input(req))
                out = messages.step_response(fut.result())
                self.engine.metrics.requests.labels("grpc", "Drive", "OK").inc()
                yield out
            except ServiceError as e:
                self.engine.metrics.requests.labels("grpc", "Drive", e.grpc_status.name).inc()
                if e.code == Code.NOT_FOUND:          # the session is gone: end the stream
                    _abort(context, e)
                yield pb.StepResponse(session_id=session_id, frame_index=req.frame_index,
                                      error=wire_status.error_msg(e))


def build_server(engine: Engine, address: str, max_workers: int = 64) -> tuple[grpc.Server, int,
                                                                               health.HealthServicer]:
    """→ (server, bound port, health servicer). The receive limit fits the largest frame."""
    limit = engine.settings.max_body_bytes
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers,
                                                    thread_name_prefix="vldrive-grpc"),
                         options=[("grpc.max_receive_message_length", limit),
                                  ("grpc.max_send_message_length", 16 * 1024 * 1024)])
    pb_grpc.add_PolicyServicer_to_server(PolicyServicer(engine), server)
    # AlpaSim's egodriver contract on the same port and engine (imported here: it builds on
    # this module's servicer)
    from . import egodriver
    egodriver.add_to_server(engine, server)
    hs = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(hs, server)
    names = (pb.DESCRIPTOR.services_by_name["Policy"].full_name, egodriver.SERVICE,
             health.SERVICE_NAME, reflection.SERVICE_NAME)
    reflection.enable_server_reflection(names, server)
    port = server.add_insecure_port(address)
    hs.set(SERVICE, health_pb2.HealthCheckResponse.NOT_SERVING)
    hs.set("", health_pb2.HealthCheckResponse.NOT_SERVING)
    return server, port, hs


def set_serving(hs: health.HealthServicer, serving: bool) -> None:
    status = (health_pb2.HealthCheckResponse.SERVING if serving
              else health_pb2.HealthCheckResponse.NOT_SERVING)
    hs.set(SERVICE, status)
    hs.set("", status)
