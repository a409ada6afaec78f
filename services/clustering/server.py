"""The RoleClustering gRPC server: validation, auth, health, reflection, metrics, shutdown.

One code path for both deployments: ``rode serve-clustering`` runs it as its own process, and
``start_embedded_server`` runs the same server in-process on an ephemeral port for ``make run``.
"""

from __future__ import annotations

import hmac
import logging
import threading
import time
from collections.abc import Callable
from concurrent import futures
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

from rode.config import OutlierRule
from rode.envs.base import ActionKind
from rode.role_action_spaces import FitRequest
from services.clustering.proto import SERVICE_NAME, pb2, pb2_grpc
from services.clustering.worker import FitCancelled, WorkerPool

log = logging.getLogger(__name__)

TOKEN_ENV = "RODE_CLUSTERING_TOKEN"
AUTH_HEADER = "authorization"  # value: "Bearer <token>"
DEFAULT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024
# Health probes (k8s, docker) carry no token; everything else, reflection included, needs one.
_UNAUTHENTICATED_SERVICES = (health.SERVICE_NAME,)


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 50051  # 0 picks a free port
    metrics_port: int | None = None  # None: no metrics endpoint
    token: str | None = None
    tls_cert: str | None = None  # PEM paths; both or neither
    tls_key: str | None = None
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    workers: int = 1  # fit processes
    threads: int = 8  # gRPC handler threads


class Metrics:
    """prometheus-client metrics on a registry of their own, so several servers can coexist."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "rode_clustering_requests",
            "gRPC requests handled, by method and status code",
            ["method", "code"],
            registry=self.registry,
        )
        self.fit_seconds = Histogram(
            "rode_clustering_fit_seconds",
            "Wall time of successful FitRoles calls",
            buckets=(0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60),
            registry=self.registry,
        )
        self.last_silhouette = Gauge(
            "rode_clustering_last_silhouette",
            "Silhouette score of the most recent successful fit",
            registry=self.registry,
        )
        self.cancelled = Counter(
            "rode_clustering_fits_cancelled",
            "Fits killed because their deadline passed or the caller went away",
            registry=self.registry,
        )
        self.serving = Gauge(
            "rode_clustering_serving", "1 while the server reports SERVING", registry=self.registry
        )


def _field_error(context: grpc.ServicerContext, message: str) -> None:
    context.abort(grpc.StatusCode.INVALID_ARGUMENT, message)


def validate_request(request: Any) -> FitRequest:
    """The request's fit arguments, or ValueError naming the offending field."""
    m = request.action_representations
    if not request.HasField("action_representations"):
        raise ValueError("action_representations: missing")
    if m.rows < 2:
        raise ValueError(f"action_representations.rows: need at least 2 actions, got {m.rows}")
    if m.cols < 1:
        raise ValueError(f"action_representations.cols: must be >= 1, got {m.cols}")
    if m.rows * m.cols != len(m.values):
        raise ValueError(
            f"action_representations.values: has {len(m.values)} values but rows x cols = "
            f"{m.rows} x {m.cols} = {m.rows * m.cols}"
        )
    z = np.asarray(m.values, dtype=np.float64).reshape(m.rows, m.cols)
    bad = np.flatnonzero(~np.isfinite(z.ravel()))
    if len(bad):
        i = int(bad[0])
        raise ValueError(
            f"action_representations.values[{i}]: {m.values[i]} is not finite "
            f"({len(bad)} NaN or infinite values)"
        )
    if request.k > m.rows:
        raise ValueError(f"k: {request.k} is larger than the number of actions ({m.rows})")
    previous = []
    for i, space in enumerate(request.previous):  # an empty space is a masked role head
        for j, a in enumerate(space.actions):
            if a >= m.rows:
                raise ValueError(
                    f"previous[{i}].actions[{j}]: action {a} is out of range for {m.rows} actions"
                )
        previous.append(sorted(set(space.actions)))
    try:
        rule = OutlierRule(request.outlier_rule or OutlierRule.PAPER)
    except ValueError:
        valid = ", ".join(OutlierRule)
        raise ValueError(f"outlier_rule: {request.outlier_rule!r} is not one of {valid}") from None
    kinds = list(request.action_kinds)
    if kinds and len(kinds) != m.rows:
        raise ValueError(f"action_kinds: {len(kinds)} kinds for {m.rows} actions")
    for i, kind in enumerate(kinds):
        if kind not in tuple(ActionKind):
            raise ValueError(
                f"action_kinds[{i}]: {kind!r} is not one of {', '.join(tuple(ActionKind))}"
            )
    if rule == OutlierRule.AUTHORS and not kinds:
        raise ValueError("action_kinds: outlier_rule 'authors' needs the kind of every action")
    return FitRequest(
        z, int(request.k), int(request.seed), previous or None, rule, tuple(map(ActionKind, kinds))
    )


class RoleClusteringServicer(pb2_grpc.RoleClusteringServicer):
    """FitRoles on a worker pool; versions increase per run id, also across restarts."""

    def __init__(self, pool: WorkerPool, metrics: Metrics) -> None:
        self._pool = pool
        self._metrics = metrics
        self._versions: dict[str, int] = {}
        self._lock = threading.Lock()

    def FitRoles(self, request: Any, context: grpc.ServicerContext) -> Any:
        try:
            fit_request = validate_request(request)
        except ValueError as exc:
            _field_error(context, str(exc))
        start = time.perf_counter()
        try:
            fit = self._pool.fit(fit_request, context.time_remaining, context.is_active)
        except FitCancelled as exc:
            self._metrics.cancelled.inc()
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(exc))
        except ValueError as exc:  # the fitting code's own checks
            _field_error(context, f"action_representations: {exc}")
        except RuntimeError as exc:
            context.abort(grpc.StatusCode.INTERNAL, str(exc))
        self._metrics.fit_seconds.observe(time.perf_counter() - start)
        self._metrics.last_silhouette.set(fit.silhouette)
        with self._lock:
            version = max(self._versions.get(request.run_id, 0), request.previous_version) + 1
            self._versions[request.run_id] = version
        return pb2.FitRolesResponse(
            version=version,
            roles=[pb2.RoleSpace(actions=r) for r in fit.roles],
            labels=fit.labels.tolist(),
            silhouette=fit.silhouette,
            inertia=fit.inertia,
        )


def _wrap_unary(behavior: Callable[..., Any], record: Callable[[str], None]) -> Callable:
    def wrapped(request: Any, context: grpc.ServicerContext) -> Any:
        try:
            response = behavior(request, context)
        except BaseException:
            code = context.code()  # type: ignore[attr-defined]  # grpcio has it; its stubs do not
            record(code.name if code is not None else "UNKNOWN")
            raise
        code = context.code()  # type: ignore[attr-defined]  # as above
        record(code.name if code is not None else "OK")
        return response

    return wrapped


def _denied(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    """A handler of the same streaming kind as ``handler`` that rejects the call."""

    def deny(_request: Any, context: grpc.ServicerContext) -> Any:
        context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong token")

    kw = {
        "request_deserializer": handler.request_deserializer,
        "response_serializer": handler.response_serializer,
    }
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(deny, **kw)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(deny, **kw)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(deny, **kw)
    return grpc.unary_unary_rpc_method_handler(deny, **kw)


class AuthMetricsInterceptor(grpc.ServerInterceptor):
    """Checks the shared token and counts unary requests by method and final status code."""

    def __init__(self, token: str | None, metrics: Metrics) -> None:
        self._token = token.encode() if token else None
        self._metrics = metrics

    def _authorized(self, details: grpc.HandlerCallDetails) -> bool:
        if self._token is None:
            return True
        service = details.method.lstrip("/").split("/", 1)[0]
        if service in _UNAUTHENTICATED_SERVICES:
            return True
        for key, value in details.invocation_metadata or ():
            if key == AUTH_HEADER and isinstance(value, str) and value.startswith("Bearer "):
                return hmac.compare_digest(value[len("Bearer ") :].encode(), self._token)
        return False

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        method = handler_call_details.method
        if not self._authorized(handler_call_details):
            self._metrics.requests.labels(method, "UNAUTHENTICATED").inc()
            return _denied(handler)
        if handler.unary_unary is None:
            return handler

        def record(code: str) -> None:
            self._metrics.requests.labels(method, code).inc()

        return grpc.unary_unary_rpc_method_handler(
            _wrap_unary(handler.unary_unary, record),
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )


class ClusteringServer:
    """A started server; ``address`` is host:port as bound (the real port when 0 was asked)."""

    def __init__(self, config: ServerConfig) -> None:
        if bool(config.tls_cert) != bool(config.tls_key):
            raise ValueError("--tls-cert and --tls-key go together")
        self.config = config
        self.metrics = Metrics()
        self._pool = WorkerPool(config.workers)
        self.health = health.HealthServicer()
        options = [
            ("grpc.max_receive_message_length", config.max_message_bytes),
            ("grpc.max_send_message_length", config.max_message_bytes),
            ("grpc.so_reuseport", 0),
        ]
        self._server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=config.threads),
            interceptors=[AuthMetricsInterceptor(config.token, self.metrics)],
            options=options,
        )
        pb2_grpc.add_RoleClusteringServicer_to_server(
            RoleClusteringServicer(self._pool, self.metrics), self._server
        )
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self._server
        )
        bind = f"{config.host}:{config.port}"
        try:
            if config.tls_cert and config.tls_key:  # both or neither (checked above)
                with open(config.tls_key, "rb") as k, open(config.tls_cert, "rb") as c:
                    creds = grpc.ssl_server_credentials([(k.read(), c.read())])
                port = self._server.add_secure_port(bind, creds)
            else:
                port = self._server.add_insecure_port(bind)
        except RuntimeError as exc:
            self._pool.close()
            raise OSError(f"cannot bind {bind}: {exc}") from None
        self.address = f"{config.host}:{port}"
        self._metrics_http: Any = None
        self._stopped = threading.Event()

    def start(self) -> ClusteringServer:
        for service in (SERVICE_NAME, ""):
            self.health.set(service, health_pb2.HealthCheckResponse.NOT_SERVING)
        self._server.start()
        if self.config.metrics_port is not None:
            self._metrics_http, _ = start_http_server(
                self.config.metrics_port, addr=self.config.host, registry=self.metrics.registry
            )
        # The fit workers were warmed in __init__, so the server is ready now.
        for service in (SERVICE_NAME, ""):
            self.health.set(service, health_pb2.HealthCheckResponse.SERVING)
        self.metrics.serving.set(1)
        log.info("clustering service on %s", self.address)
        return self

    @property
    def metrics_port(self) -> int | None:
        return None if self._metrics_http is None else self._metrics_http.server_port

    def stop(self, grace_s: float = 5.0) -> None:
        """NOT_SERVING first, then let in-flight calls finish for up to ``grace_s``."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self.health.enter_graceful_shutdown()
        self.metrics.serving.set(0)
        self._server.stop(grace_s).wait()
        self._pool.close()
        if self._metrics_http is not None:
            self._metrics_http.shutdown()
            self._metrics_http.server_close()

    def wait(self) -> None:
        self._server.wait_for_termination()


def serve(config: ServerConfig) -> ClusteringServer:
    """Build and start a server from ``config``."""
    return ClusteringServer(config).start()


def start_embedded_server(
    token: str | None = None, workers: int = 1, metrics_port: int | None = None
) -> tuple[ClusteringServer, str]:
    """The in-process default: the same server on 127.0.0.1 and an ephemeral port."""
    server = serve(
        ServerConfig(
            host="127.0.0.1", port=0, token=token, workers=workers, metrics_port=metrics_port
        )
    )
    return server, server.address


__all__ = [
    "TOKEN_ENV",
    "ClusteringServer",
    "ServerConfig",
    "serve",
    "start_embedded_server",
    "validate_request",
]
