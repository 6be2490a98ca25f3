"""Prometheus metrics of the long-running commands: ``--metrics HOST:PORT``.

Each command that runs for days (``owdl peer teacher``, ``owdl peer student``, ``owdl
router``) can serve its metrics over HTTP for a Prometheus server to scrape, with the
``prometheus_client`` library, from a registry of its own (never the library's global one,
so two peers in one process do not collide)::

    metrics = TeacherMetrics(robot="t1", fleet="lab")
    peer = TeacherPeer(session, ..., observer=metrics)      # counts as it serves
    metrics.watch(peer)                                     # gauges read at scrape time
    server = serve_metrics(metrics.registry, "127.0.0.1:9464")

Conventions (docs/deployment.md, "Watching a fleet"): every name starts ``owdl_``;
counters end ``_total``; durations are ``_seconds`` histograms; sizes are ``_bytes``.
Label values come from bounded sets only — ops, outcomes, the stable error codes of
:mod:`owdl_mesh.errors` (a code a remote peer made up is counted as ``other``), window
resources. A requester id is a label only where the operator asks for it
(``per_requester=True``, ``--metrics-per-requester``): a fleet's students are unbounded.

=========================================================  ===================================
teacher metric                                             what
=========================================================  ===================================
``owdl_teacher_transfers_total{outcome, code}``            transfers ended: ``served`` (samples
                                                           left), ``failed`` (the questioner's
                                                           run failed), ``refused`` (policy,
                                                           caps, decode); ``code`` is the error
                                                           code or ``none``
``owdl_teacher_requests_total{op}``                        requests decoded, by op
``owdl_teacher_questions_answered_total``                  rows answered (localize + transfers)
``owdl_teacher_request_bytes_total``                       request payload bytes received
``owdl_teacher_reply_bytes_total``                         sample-set bytes sent
``owdl_teacher_busy_refusals_total{op}``                   ``mesh.busy`` refusals (queue full)
``owdl_teacher_sandbox_kills_total{reason}``               questioner children stopped: the
                                                           ``sandbox.*`` code, or ``cancelled``
``owdl_teacher_localize_seconds``, ``…_transfer_seconds``  service time histograms (queue wait
                                                           excluded)
``owdl_teacher_queue_depth{op}``                           requests waiting
``owdl_teacher_workers_busy{op}``, ``…_workers{op}``       workers serving / configured
``owdl_teacher_sandbox_pool_ready``                        warm sandbox children ready
``owdl_teacher_ledger_rows``                               rows in the teacher's ledger
``owdl_teacher_unacknowledged_replies``                    served replies awaiting a receipt
``owdl_teacher_window_used{resource}``                     sliding-window allowance in use,
                                                           summed over requesters
``owdl_ledger_verify_ok``, ``…_verify_failures_total``     the ledger's hash chain, re-verified
                                                           at most every ``verify_every_s``
=========================================================  ===================================

A student exports ``owdl_student_stages_total{outcome}``, ``owdl_student_teachers_met_total``,
``owdl_student_refusals_total{code}``, ``owdl_student_samples_learned_total`` and
``owdl_student_top1`` (after each evaluated stage); a router ``owdl_router_sessions{kind}``.
Every command exports ``owdl_info{robot, fleet, role, version}`` = 1 and the process
collector's ``process_*``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.exposition import start_http_server
from prometheus_client.process_collector import ProcessCollector
from prometheus_client.registry import Collector

from owdl_mesh import errors
from owdl_mesh.errors import ConfigError, OwdlError
from owdl_mesh.spec import OPS

__all__ = ["TeacherMetrics", "StudentMetrics", "RouterMetrics", "MetricsServer", "serve_metrics",
           "parse_address", "known_code"]

#: Service-time buckets, seconds: a localize batch takes milliseconds, a transfer up to minutes.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
                   10.0, 30.0, 60.0, 120.0, 300.0, 600.0)
#: Why a teacher stops a questioner child: the sandbox's codes, or its student left.
KILL_REASONS = ("sandbox.timeout", "sandbox.memory", "sandbox.violation", "sandbox.protocol", "cancelled")
#: How often a scrape may re-verify the ledger's whole hash chain, seconds.
VERIFY_EVERY_S = 300.0

_CODES: frozenset[str] = frozenset(
    c for c in (getattr(getattr(errors, name), "code", None) for name in errors.__all__)
    if isinstance(c, str))


def known_code(code: str | None) -> str:
    """``code`` as a label value: a stable code of :mod:`owdl_mesh.errors`, ``none``, or
    ``other`` (a remote peer's code is its own text; as a label it would be unbounded)."""
    if not code:
        return "none"
    return code if code in _CODES else "other"


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) of ``--metrics``; ConfigError otherwise."""
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ConfigError(f"--metrics takes HOST:PORT, e.g. 127.0.0.1:9464 (got {text!r})")
    return host, int(port)


class MetricsServer:
    """The HTTP endpoint a Prometheus server scrapes (``/metrics``); :meth:`close` stops it."""

    def __init__(self, registry: CollectorRegistry, address: str) -> None:
        host, port = parse_address(address)
        try:
            self._server, self._thread = start_http_server(port, addr=host, registry=registry)
        except OSError as exc:
            raise ConfigError(f"--metrics {address}: cannot listen there: {exc.strerror or exc}") from None
        self.port = int(self._server.server_port)
        self.address = f"{host}:{self.port}"

    def close(self) -> None:
        """Stop serving and join the server's thread (up to 5 s)."""
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)


def serve_metrics(registry: CollectorRegistry, address: str) -> MetricsServer:
    """Serve ``registry`` on ``address`` (``HOST:PORT``; port 0 picks a free one)."""
    return MetricsServer(registry, address)


def _registry(role: str, robot: str, fleet: str) -> CollectorRegistry:
    from owdl_mesh import __version__

    disable_created_metrics()  # type: ignore[no-untyped-call]  # no ``*_created`` series: Prometheus gets a counter's start from its resets
    reg = CollectorRegistry(auto_describe=True)
    ProcessCollector(registry=reg)
    info = Gauge("owdl_info", "This process: its robot id, fleet, role and owdl version (always 1).",
                 ["robot", "fleet", "role", "version"], registry=reg)
    info.labels(robot, fleet, role, __version__).set(1)
    return reg


class TeacherMetrics:
    """A teacher peer's metrics: the observer a :class:`~owdl_mesh.mesh.TeacherPeer` calls,
    and a collector that reads its queues, pool, ledger and window at scrape time.

    Parameters
    ----------
    robot, fleet: the ``owdl_info`` labels.
    per_requester: also count transfers by requester id (an unbounded label: opt in only
        for a fleet whose students are few and known).
    verify_every_s: the least time between two verifications of the ledger's chain.
    registry: where the metrics live (default: a new one of their own).
    """

    def __init__(self, *, robot: str, fleet: str, per_requester: bool = False,
                 verify_every_s: float = VERIFY_EVERY_S,
                 registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else _registry("teacher", robot, fleet)
        self.per_requester = per_requester
        r = self.registry
        self.transfers = Counter("owdl_teacher_transfers", "Transfers ended, by outcome and error code.",
                                 ["outcome", "code"], registry=r)
        for outcome in ("served", "failed", "refused"):  # present (at 0) before the first one
            self.transfers.labels(outcome, "none" if outcome == "served" else "other")
        self.by_requester = (Counter("owdl_teacher_requester_transfers",
                                     "Transfers ended, by requester id (opted in).",
                                     ["requester", "outcome"], registry=r) if per_requester else None)
        self.requests = Counter("owdl_teacher_requests", "Requests decoded, by op.", ["op"], registry=r)
        self.questions = Counter("owdl_teacher_questions_answered",
                                 "Question rows answered (localize batches and transfers).", registry=r)
        self.request_bytes = Counter("owdl_teacher_request_bytes", "Request payload bytes received.",
                                     registry=r)
        self.reply_bytes = Counter("owdl_teacher_reply_bytes", "Sample-set bytes sent in replies.",
                                   registry=r)
        self.busy = Counter("owdl_teacher_busy_refusals", "mesh.busy refusals: the op's queue was full.",
                            ["op"], registry=r)
        self.kills = Counter("owdl_teacher_sandbox_kills",
                             "Questioner children stopped, by reason (sandbox.* code, cancelled).",
                             ["reason"], registry=r)
        self.localize_s = Histogram("owdl_teacher_localize_seconds", "Service time of a localize request.",
                                    buckets=LATENCY_BUCKETS, registry=r)
        self.transfer_s = Histogram("owdl_teacher_transfer_seconds", "Service time of a transfer request.",
                                    buckets=LATENCY_BUCKETS, registry=r)
        for op in OPS:  # every series present (at 0) from the first scrape
            self.requests.labels(op)
            if op != "card":
                self.busy.labels(op)
        for reason in KILL_REASONS:
            self.kills.labels(reason)
        self.verify_failures = Counter("owdl_ledger_verify_failures",
                                       "Verifications of the ledger's hash chain that failed.", registry=r)
        self.verify_every_s = float(verify_every_s)
        self._peer: Any = None
        self._verified: tuple[float, bool] | None = None
        self._lock = threading.Lock()
        r.register(_Live(self._collect))

    # -- the observer a TeacherPeer calls ----------------------------------------------
    def request(self, op: str, nbytes: int) -> None:
        """One request of ``op`` decoded, ``nbytes`` of payload."""
        self.requests.labels(op).inc()
        self.request_bytes.inc(nbytes)

    def refused_busy(self, op: str) -> None:
        """One request of ``op`` refused ``mesh.busy`` (its queue was full)."""
        self.busy.labels(op).inc()

    def served(self, op: str, seconds: float, reply: Any, requester: str) -> None:
        """One request handled: ``reply`` is the service's :class:`~owdl_mesh.service.Reply`."""
        usage = getattr(reply, "usage", None)
        if usage is not None:
            self.questions.inc(usage.questions)
        if op == "localize":
            self.localize_s.observe(seconds)
            return
        if op != "transfer":
            return
        self.transfer_s.observe(seconds)
        doc = getattr(reply, "doc", None)
        if reply.error is not None:
            outcome, code = "refused", known_code(reply.error.code)
        elif getattr(doc, "ok", False):
            outcome, code = "served", "none"
            self.reply_bytes.inc(int(getattr(doc, "reply_bytes", 0)))
        else:
            outcome, code = "failed", known_code(getattr(doc, "error_code", None))
        self.transfers.labels(outcome, code).inc()
        if self.by_requester is not None:
            self.by_requester.labels(requester, outcome).inc()
        if code.startswith("sandbox.") and code != "sandbox.unavailable":
            self.kills.labels(code).inc()
        elif code == "mesh.cancelled":
            self.kills.labels("cancelled").inc()

    # -- gauges read off the peer at scrape time -----------------------------------------
    def watch(self, peer: Any) -> None:
        """Read queue depth, workers, pool, ledger and window of ``peer`` at each scrape."""
        with self._lock:
            self._peer = peer

    def _collect(self) -> Iterator[Metric]:
        with self._lock:
            peer = self._peer
        if peer is None:
            return
        depth = GaugeMetricFamily("owdl_teacher_queue_depth", "Requests waiting, by op.", labels=["op"])
        busy = GaugeMetricFamily("owdl_teacher_workers_busy", "Workers serving a request, by op.",
                                 labels=["op"])
        workers = GaugeMetricFamily("owdl_teacher_workers", "Workers configured, by op.", labels=["op"])
        for op, load in peer.load().items():
            depth.add_metric([op], load["queued"])
            busy.add_metric([op], load["running"])
            workers.add_metric([op], load["workers"])
        yield from (depth, busy, workers)
        pool = getattr(getattr(peer.service.runner, "pool", None), "ready", None)
        if isinstance(pool, int):
            yield GaugeMetricFamily("owdl_teacher_sandbox_pool_ready",
                                    "Warm sandbox children started and locked down.", value=pool)
        yield GaugeMetricFamily("owdl_teacher_unacknowledged_replies",
                                "Served replies still waiting for the student's delivery receipt.",
                                value=peer.service.awaiting_receipt)
        window = GaugeMetricFamily("owdl_teacher_window_used",
                                   "Sliding-window allowance in use, summed over requesters.",
                                   labels=["resource"])
        for resource, used in _window_used(peer.service).items():
            window.add_metric([resource], used)
        yield window
        ledger = peer.service.ledger
        if ledger is not None:
            yield from self._ledger(ledger)

    def _ledger(self, ledger: Any) -> Iterator[Metric]:
        try:
            rows = ledger.row_count()
        except OwdlError:
            rows = None
        if rows is not None:
            yield GaugeMetricFamily("owdl_teacher_ledger_rows", "Rows in the teacher's ledger.", value=rows)
        now = time.monotonic()
        with self._lock:
            due = self._verified is None or now - self._verified[0] >= self.verify_every_s
        if due:
            try:
                ledger.verify()
                ok = True
            except OwdlError:
                ok = False
                self.verify_failures.inc()
            with self._lock:
                self._verified = (now, ok)
        assert self._verified is not None  # noqa: S101 - narrows for mypy; set just above
        yield GaugeMetricFamily("owdl_ledger_verify_ok",
                                "1 when the ledger's hash chain verified at the last check, else 0.",
                                value=1 if self._verified[1] else 0)


def _window_used(service: Any) -> dict[str, int]:
    """Σ over requesters of what each policy window holds now (questions, samples, bytes,
    requests); zeros where no window limit is set."""
    used = {"questions": 0, "samples": 0, "bytes": 0, "requests": 0}
    for mod in service.mods:
        window = getattr(mod, "window", None)
        total = getattr(window, "total_used", None)
        if callable(total):
            u, n = total()
            used["questions"] += u.questions
            used["samples"] += u.samples
            used["bytes"] += u.bytes
            used["requests"] += n
    return used


class StudentMetrics:
    """A student's metrics, fed by the :class:`~owdl_mesh.learning.ContinualLearner`'s events
    (:meth:`on_event`)."""

    def __init__(self, *, robot: str, fleet: str, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else _registry("student", robot, fleet)
        r = self.registry
        self.stages = Counter("owdl_student_stages", "Stages done, by outcome (learned or failed).",
                              ["outcome"], registry=r)
        for outcome in ("learned", "failed"):
            self.stages.labels(outcome)
        self.met = Counter("owdl_student_teachers_met", "Teachers met (a stage started with one).",
                           registry=r)
        self.refusals = Counter("owdl_student_refusals",
                                "Transfers a teacher refused or that failed, by error code.", ["code"],
                                registry=r)
        self.refusals.labels("other")
        self.samples = Counter("owdl_student_samples_learned", "Samples bought and distilled.", registry=r)
        self.top1 = Gauge("owdl_student_top1", "Top-1 accuracy on --test after the latest stage.",
                          registry=r)
        self.stage = Gauge("owdl_student_stage", "The latest stage started (0: own data only).",
                           registry=r)
        self._bought = 0

    def on_event(self, ev: Any) -> None:
        """Count one learner event (``stage_start``, ``transfer``, ``evaluate``, ``stage_end``)."""
        data = ev.data
        if ev.name == "stage_start":
            self.met.inc()
            self.stage.set(ev.stage)
            self._bought = 0
        elif ev.name == "transfer" and data.get("ok"):
            self._bought = int(data.get("samples") or 0)  # learned once the stage ends ok
        elif ev.name == "transfer_failed":  # a refusal, a failed run, or nothing to learn
            self.refusals.labels(known_code(data.get("code"))).inc()
        elif ev.name == "evaluate" and data.get("top1") is not None:
            self.top1.set(float(data["top1"]))
        elif ev.name == "stage_end":
            ok = bool(data.get("ok"))
            self.stages.labels("learned" if ok else "failed").inc()
            if ok:
                self.samples.inc(self._bought)
            self._bought = 0


class RouterMetrics:
    """A router's metrics: the Zenoh sessions linked to it, read at scrape time."""

    def __init__(self, session: Any, *, robot: str, fleet: str,
                 registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else _registry("router", robot, fleet)
        self.session = session
        self.registry.register(_Live(self._collect))

    def _collect(self) -> Iterator[Metric]:
        g = GaugeMetricFamily("owdl_router_sessions",
                              "Peer and router sessions linked to this router (Zenoh lists no clients).",
                              labels=["kind"])
        info = self.session.info
        g.add_metric(["peer"], len(list(info.peers_zid())))
        g.add_metric(["router"], len(list(info.routers_zid())))
        yield g


class _Live(Collector):
    """A collector whose metrics a function reads off live state at each scrape."""

    def __init__(self, read: Any) -> None:
        self._read = read

    def collect(self) -> Iterator[Metric]:
        yield from self._read()

    def describe(self) -> Iterator[Metric]:
        return iter(())  # names depend on the state; the registry must not call collect early
