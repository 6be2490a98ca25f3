r"""A user-space link emulator: delay, loss and cuts between two network namespaces, at the IP level.

For kernels without ``sch_netem`` (``tc qdisc … netem`` fails), where a deployment still has to
be rehearsed over a slow, lossy or broken link. Linux only, as root.

How it works::

    namespace A                     this process                     namespace B
    app ─ TCP ─ IP ─ tun A ══ fd ──→ [delay, loss, cut] ──→ fd ══ tun B ─ IP ─ TCP ─ app
                         ←──────── [delay, loss, cut] ←────────

:class:`TunLink` opens two TUN devices (``/dev/net/tun``, ``IFF_TUN | IFF_NO_PI``: raw IP
packets) in the namespace it runs in, moves each into its namespace (``ip link set … netns …``;
the file descriptors stay valid across the move), gives them point-to-point addresses (A's
address peers with B's), and forwards every packet read from one to the other after
``delay_ms``, unless it is lost. The kernels on both sides run their real TCP over it, so loss
causes real retransmissions, delay real round trips, and a cut what a pulled cable causes:
silence, no RST, no ICMP, until the link is restored or a lease or keep-alive gives up.

What it emulates, per direction and independently: a fixed one-way delay (``delay_ms``),
Bernoulli loss (``loss``, per packet), a cut (every packet dropped, those queued included) and a
queue limit (``queue_limit`` packets waiting out their delay; past it, tail drop, like netem's
``limit``). What it does not: jitter, reordering, duplication, corruption, bandwidth limits; and
it adds its own cost, about 10 µs per packet in CPython (a clean link carried 4 MB, ~5,400
packets both ways, in 0.04 s on an idle core here), noise beside a 50 ms delay but not beside
a fast LAN; on a busy box it competes for CPU with the peers it carries.

Controlled at run time through :meth:`TunLink.set`, or, from another process, through a Unix
socket (:func:`serve_control` / :func:`control`; one JSON object per line each way).

Command line::

    python -m owdl_mesh.testing.netem link --a stu:10.99.0.2 --b :10.99.0.1 --delay-ms 50 \
        --loss 0.05 --control /tmp/netem.sock       # runs until SIGTERM/SIGINT
    python -m owdl_mesh.testing.netem set --control /tmp/netem.sock --cut
    python -m owdl_mesh.testing.netem set --control /tmp/netem.sock --restore --loss 0

``--a NS:ADDR`` puts tun A in namespace ``NS`` (``ip netns`` name) with address ``ADDR``; an empty
``NS`` leaves it in this process's own namespace (then the other side must be in a namespace).

Errors: bad settings raise :class:`~owdl_mesh.errors.ConfigError`; a link that cannot be set up
(not root, no ``/dev/net/tun``, no ``ip``, an unknown namespace) raises :class:`LinkUnavailable`
(code ``netem.unavailable``), with the system's own message.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import heapq
import json
import math
import os
import random
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from owdl_mesh.errors import ConfigError, OwdlError

__all__ = ["Impairment", "LinkEnd", "LinkUnavailable", "TunLink", "control", "main", "serve_control"]

_TUNSETIFF = 0x400454CA
_IFF_TUN = 0x0001
_IFF_NO_PI = 0x1000
_IFNAMSIZ = 16
_MAX_PACKET = 65535
_DIRECTIONS = ("a>b", "b>a")


class LinkUnavailable(OwdlError):
    """The emulated link cannot be set up here (not root, no TUN, no ``ip``, no such namespace)."""

    code = "netem.unavailable"


@dataclass(frozen=True, kw_only=True)
class Impairment:
    """What the link does to every packet, in each direction independently.

    Parameters
    ----------
    delay_ms:
        One-way delay added to every packet, milliseconds (≥ 0; a round trip gains twice it).
    loss:
        Probability in [0, 1] that a packet is dropped.
    cut:
        Drop every packet, including those already waiting out their delay.
    """

    delay_ms: float = 0.0
    loss: float = 0.0
    cut: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_ms) and 0.0 <= self.delay_ms <= 60_000.0):
            raise ConfigError(f"delay_ms must be in [0, 60000] (got {self.delay_ms!r})")
        if not (math.isfinite(self.loss) and 0.0 <= self.loss <= 1.0):
            raise ConfigError(f"loss must be in [0, 1] (got {self.loss!r})")
        if not isinstance(self.cut, bool):
            raise ConfigError(f"cut must be true or false (got {self.cut!r})")


@dataclass(frozen=True, kw_only=True)
class LinkEnd:
    """One end of the link: a TUN device named ``dev`` with address ``addr``, in namespace ``netns``.

    ``netns``: an ``ip netns`` name, or ``""`` for the namespace this process runs in.
    """

    netns: str
    dev: str
    addr: str

    def __post_init__(self) -> None:
        if not self.dev or len(self.dev.encode()) >= _IFNAMSIZ or "/" in self.dev or any(c.isspace() for c in self.dev):
            raise ConfigError(f"a device name must be 1-15 bytes without '/' or spaces (got {self.dev!r})")
        try:
            socket.inet_aton(self.addr)
        except OSError:
            raise ConfigError(f"addr must be an IPv4 address like 10.99.0.1 (got {self.addr!r})") from None
        if self.addr.count(".") != 3:
            raise ConfigError(f"addr must be an IPv4 address like 10.99.0.1 (got {self.addr!r})")


@dataclass
class _Counters:
    forwarded: int = 0
    lost: int = 0
    cut: int = 0
    overflow: int = 0
    bytes: int = 0


@dataclass
class _Direction:
    src: int
    dst: int
    counters: _Counters = field(default_factory=_Counters)
    # (due time, sequence, packet): a heap, so a delay lowered at run time lets new packets pass old ones
    queue: list[tuple[float, int, bytes]] = field(default_factory=list)


def _ip(*args: str) -> None:
    # `ip` from PATH as root's shell would find it; the arguments are ours, never a peer's
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30,  # noqa: S603, S607
                          check=False)  # the returncode is read just below, into a clear error
    if done.returncode != 0:
        raise LinkUnavailable(f"`ip {' '.join(args)}` failed: {done.stderr.strip() or done.returncode}")


def _open_tun(dev: str) -> int:
    try:
        fd = os.open("/dev/net/tun", os.O_RDWR | os.O_CLOEXEC)
    except OSError as e:
        raise LinkUnavailable(f"cannot open /dev/net/tun: {e.strerror}") from None
    try:
        fcntl.ioctl(fd, _TUNSETIFF, struct.pack("16sH", dev.encode(), _IFF_TUN | _IFF_NO_PI))
    except OSError as e:
        os.close(fd)
        raise LinkUnavailable(f"cannot create TUN device {dev!r}: {e.strerror} "
                              "(root or CAP_NET_ADMIN needed)") from None
    os.set_blocking(fd, False)
    return fd


class TunLink:
    """Two TUN devices joined by this process, with a run-time :class:`Impairment`.

    Parameters
    ----------
    a, b:
        The two ends; at least one in a named namespace (two ends in one namespace would talk
        through its loopback, not through this link).
    impairment:
        The starting impairment (default: a clean link).
    mtu:
        Both devices' MTU, bytes.
    queue_limit:
        Packets that may wait out their delay in each direction; more are dropped (counted as
        ``overflow``).
    seed:
        Seeds the loss draws, for a repeatable run.

    Use as a context manager, or :meth:`open` then :meth:`close`; forwarding runs on one daemon
    thread between the two. Closing the devices' descriptors removes the devices and their
    addresses in whichever namespace they are.
    """

    def __init__(self, a: LinkEnd, b: LinkEnd, *, impairment: Impairment | None = None, mtu: int = 1500,
                 queue_limit: int = 1000, seed: int | None = None) -> None:
        if not a.netns and not b.netns:
            raise ConfigError("at least one end of the link must be in a named network namespace")
        if a.dev == b.dev:
            raise ConfigError(f"the two ends need different device names (both {a.dev!r})")
        if a.addr == b.addr:
            raise ConfigError(f"the two ends need different addresses (both {a.addr})")
        if not 68 <= mtu <= _MAX_PACKET:
            raise ConfigError(f"mtu must be in [68, 65535] (got {mtu})")
        if queue_limit < 1:
            raise ConfigError(f"queue_limit must be >= 1 (got {queue_limit})")
        self.a, self.b = a, b
        self.mtu, self.queue_limit = mtu, queue_limit
        self._impairment = impairment or Impairment()
        self._rng = random.Random(seed)  # noqa: S311 - simulated loss, replayable by seed
        self._lock = threading.Lock()
        self._fds: list[int] = []
        self._dirs: dict[str, _Direction] = {}
        self._wake_r, self._wake_w = -1, -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0

    # -- set-up ---------------------------------------------------------------------------
    def open(self) -> TunLink:
        """Create, move, address and bring up both devices, then start forwarding."""
        if shutil.which("ip") is None:
            raise LinkUnavailable("the `ip` command (iproute2) is not installed")
        try:
            for end, peer in ((self.a, self.b), (self.b, self.a)):
                self._fds.append(_open_tun(end.dev))
                ns = ("-n", end.netns) if end.netns else ()
                if end.netns:
                    _ip("link", "set", end.dev, "netns", end.netns)
                _ip(*ns, "link", "set", "dev", end.dev, "mtu", str(self.mtu))
                _ip(*ns, "addr", "add", end.addr, "peer", peer.addr, "dev", end.dev)
                _ip(*ns, "link", "set", "dev", end.dev, "up")
            fa, fb = self._fds
            self._dirs = {"a>b": _Direction(fa, fb), "b>a": _Direction(fb, fa)}
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
            self._thread = threading.Thread(target=self._forward, name="netem", daemon=True)
            self._thread.start()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop forwarding and remove both devices (idempotent)."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        for fd in (*self._fds, self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._fds, self._wake_r, self._wake_w = [], -1, -1

    def __enter__(self) -> TunLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- control --------------------------------------------------------------------------
    @property
    def impairment(self) -> Impairment:
        """The impairment in effect now."""
        with self._lock:
            return self._impairment

    def set(self, *, delay_ms: float | None = None, loss: float | None = None,
            cut: bool | None = None) -> Impairment:
        """Change the fields given (others stay); returns the new impairment. Takes effect at once."""
        with self._lock:
            changes: dict[str, Any] = {k: v for k, v in (("delay_ms", delay_ms), ("loss", loss), ("cut", cut))
                                       if v is not None}
            self._impairment = replace(self._impairment, **changes)
            if self._impairment.cut:
                for d in self._dirs.values():
                    d.counters.cut += len(d.queue)
                    d.queue.clear()
            new = self._impairment
        self._wake()
        return new

    def stats(self) -> dict[str, Any]:
        """The impairment and, per direction (``a>b``, ``b>a``), packets forwarded, lost, cut,
        overflowed, bytes forwarded and packets queued now."""
        with self._lock:
            return {"impairment": asdict(self._impairment),
                    **{k: {**asdict(d.counters), "queued": len(d.queue)} for k, d in self._dirs.items()}}

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):  # a full pipe (BlockingIOError) wakes the loop as well
                os.write(self._wake_w, b"\0")

    # -- the forwarding loop --------------------------------------------------------------
    def _forward(self) -> None:
        by_src = {d.src: d for d in self._dirs.values()}
        while not self._stop.is_set():
            with self._lock:
                dues = [d.queue[0][0] for d in self._dirs.values() if d.queue]
            wait = max(0.0, min(dues) - time.monotonic()) if dues else None
            ready, _, _ = select.select([*by_src, self._wake_r], [], [], wait)
            if self._wake_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._wake_r, 4096)
            now = time.monotonic()
            for fd in ready:
                if fd in by_src and not self._take(by_src[fd], now):
                    del by_src[fd]  # the device went away (its namespace was deleted)
            self._deliver(time.monotonic())

    def _take(self, d: _Direction, now: float) -> bool:
        """Read what ``d``'s source has (256 packets at most); False when the device is gone."""
        for _ in range(256):  # bounded, so one busy direction cannot starve the other
            try:
                pkt = os.read(d.src, _MAX_PACKET)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False
            with self._lock:
                imp = self._impairment
                if imp.cut:
                    d.counters.cut += 1
                elif imp.loss > 0.0 and self._rng.random() < imp.loss:
                    d.counters.lost += 1
                elif len(d.queue) >= self.queue_limit:
                    d.counters.overflow += 1
                else:
                    self._seq += 1
                    heapq.heappush(d.queue, (now + imp.delay_ms / 1000.0, self._seq, pkt))
        return True

    def _deliver(self, now: float) -> None:
        for d in self._dirs.values():
            while True:
                with self._lock:
                    if not d.queue or d.queue[0][0] > now:
                        break
                    _, _, pkt = heapq.heappop(d.queue)
                try:
                    os.write(d.dst, pkt)
                except OSError:
                    with self._lock:
                        d.counters.overflow += 1  # the device refused it (down, or its queue full)
                    continue
                with self._lock:
                    d.counters.forwarded += 1
                    d.counters.bytes += len(pkt)


# -- control over a Unix socket -------------------------------------------------------------
def _apply(link: TunLink, request: dict[str, Any]) -> dict[str, Any]:
    unknown = set(request) - {"delay_ms", "loss", "cut"}
    if unknown:
        raise ConfigError(f"unknown control keys {sorted(unknown)} (expected delay_ms, loss, cut)")
    delay, loss, cut = request.get("delay_ms"), request.get("loss"), request.get("cut")
    if delay is not None and (isinstance(delay, bool) or not isinstance(delay, int | float)):
        raise ConfigError(f"delay_ms must be a number (got {delay!r})")
    if loss is not None and (isinstance(loss, bool) or not isinstance(loss, int | float)):
        raise ConfigError(f"loss must be a number (got {loss!r})")
    if cut is not None and not isinstance(cut, bool):
        raise ConfigError(f"cut must be true or false (got {cut!r})")
    link.set(delay_ms=None if delay is None else float(delay), loss=None if loss is None else float(loss), cut=cut)
    return link.stats()


def serve_control(link: TunLink, path: str) -> threading.Thread:
    """Answer control requests for ``link`` on a Unix stream socket at ``path``, on a daemon thread.

    Each connection sends one JSON object on one line — any of ``delay_ms``, ``loss``, ``cut``
    (``{}`` changes nothing) — and reads one line back: :meth:`TunLink.stats` after the change,
    or ``{"error": CODE, "message": TEXT}``. The socket file is replaced if it exists and removed
    when the thread ends (when the link's thread stops).
    """
    if os.path.exists(path):
        os.unlink(path)
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    os.chmod(path, 0o600)
    srv.listen(8)
    srv.settimeout(0.2)

    def loop() -> None:
        try:
            while not link._stop.is_set():
                try:
                    conn, _ = srv.accept()
                except TimeoutError:
                    continue
                with conn:
                    conn.settimeout(5.0)
                    try:
                        line = conn.makefile("rb").readline(65536)
                        request = json.loads(line or b"{}")
                        if not isinstance(request, dict):
                            raise ConfigError(f"a control request is a JSON object (got {line[:80]!r})")
                        reply: dict[str, Any] = _apply(link, request)
                    except OwdlError as e:
                        reply = {"error": e.code, "message": e.message}
                    except (ValueError, OSError) as e:
                        reply = {"error": "config", "message": f"bad control request: {e}"}
                    with contextlib.suppress(OSError):  # the client left
                        conn.sendall(json.dumps(reply).encode() + b"\n")
        finally:
            srv.close()
            if os.path.exists(path):
                os.unlink(path)

    t = threading.Thread(target=loop, name="netem-control", daemon=True)
    t.start()
    return t


def control(path: str, *, delay_ms: float | None = None, loss: float | None = None,
            cut: bool | None = None, timeout: float = 5.0) -> dict[str, Any]:
    """Change a running link's impairment through its control socket; returns its stats after.

    Raises :class:`~owdl_mesh.errors.ConfigError` when the link refused the change, and
    :class:`LinkUnavailable` when nothing answers at ``path``.
    """
    request = {k: v for k, v in (("delay_ms", delay_ms), ("loss", loss), ("cut", cut)) if v is not None}
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout)
            s.connect(path)
            s.sendall(json.dumps(request).encode() + b"\n")
            line = s.makefile("rb").readline(1 << 20)
    except OSError as e:
        raise LinkUnavailable(f"no link answers on {path}: {e.strerror or e}") from None
    reply: dict[str, Any] = json.loads(line)
    if "error" in reply:
        raise ConfigError(str(reply["message"]))
    return reply


# -- command line ---------------------------------------------------------------------------
def _end(text: str, dev: str) -> LinkEnd:
    ns, sep, addr = text.rpartition(":")
    if not sep:
        raise ConfigError(f"an end is NS:ADDR, e.g. stu:10.99.0.2 or :10.99.0.1 (got {text!r})")
    return LinkEnd(netns=ns, dev=dev, addr=addr)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m owdl_mesh.testing.netem",
                                description="Emulate a slow, lossy or cut link between two network namespaces "
                                "(user space, IP level; for kernels without sch_netem). Linux, root.")
    sub = p.add_subparsers(dest="verb", required=True)
    ln = sub.add_parser("link", help="set up the link and forward until SIGTERM/SIGINT")
    ln.add_argument("--a", required=True, metavar="NS:ADDR", help="end A: namespace (empty: this one) and address")
    ln.add_argument("--b", required=True, metavar="NS:ADDR", help="end B: namespace (empty: this one) and address")
    ln.add_argument("--dev-a", help="end A's device name (default: netem<pid>a)")
    ln.add_argument("--dev-b", help="end B's device name (default: netem<pid>b)")
    ln.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay, ms (default: 0)")
    ln.add_argument("--loss", type=float, default=0.0, help="packet loss probability per direction (default: 0)")
    ln.add_argument("--cut", action="store_true", help="start cut (every packet dropped)")
    ln.add_argument("--mtu", type=int, default=1500, help="MTU of both devices (default: 1500)")
    ln.add_argument("--queue-limit", type=int, default=1000,
                    help="packets waiting out their delay per direction before tail drop (default: 1000)")
    ln.add_argument("--seed", type=int, help="seed of the loss draws")
    ln.add_argument("--control", metavar="PATH", help="Unix socket to take run-time changes on")
    st = sub.add_parser("set", help="change a running link through its control socket (no change: print stats)")
    st.add_argument("--control", required=True, metavar="PATH")
    st.add_argument("--delay-ms", type=float)
    st.add_argument("--loss", type=float)
    g = st.add_mutually_exclusive_group()
    g.add_argument("--cut", dest="cut", action="store_const", const=True, help="drop every packet")
    g.add_argument("--restore", dest="cut", action="store_const", const=False, help="end a cut")
    return p


def _run_link(args: argparse.Namespace) -> int:
    tag = os.getpid() % 100_000
    a = _end(args.a, args.dev_a or f"netem{tag}a")
    b = _end(args.b, args.dev_b or f"netem{tag}b")
    imp = Impairment(delay_ms=args.delay_ms, loss=args.loss, cut=args.cut)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with TunLink(a, b, impairment=imp, mtu=args.mtu, queue_limit=args.queue_limit, seed=args.seed) as link:
        if args.control:
            serve_control(link, args.control)
        print(json.dumps({"event": "ready", "pid": os.getpid(), "a": asdict(a), "b": asdict(b),
                          "impairment": asdict(imp), "control": args.control}), flush=True)
        stop.wait()
        print(json.dumps({"event": "stopped", **link.stats()}), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit code (2 with one ``netem: error [CODE]: …`` line on failure)."""
    args = _parser().parse_args(argv)
    try:
        if args.verb == "link":
            return _run_link(args)
        print(json.dumps(control(args.control, delay_ms=args.delay_ms, loss=args.loss, cut=args.cut)))
        return 0
    except OwdlError as e:
        print(f"netem: error [{e.code}]: {e.message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
