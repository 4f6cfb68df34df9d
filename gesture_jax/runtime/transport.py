"""The transport between the runtime's nodes: pynng sockets, bounded and verified (ch. 3.2.3; SPEC 7).

The thesis linked its processes with nanomsg's scalability protocols
(ch. 3.2.3); nng is nanomsg's maintained successor with the same protocols,
and pynng its Python binding. Every message on the wire is one size-prefixed
flatbuffer of ``messages`` (no framing of our own), and every received one
is verified before it is used.

Two patterns:

  * **Frames, request-reply** (ch. 3.2.3: the skeleton extractor asks for
    the newest frame when it is free). ``FrameServer`` (the frame source;
    rep) holds a slot of one frame: ``offer`` replaces the frame it holds,
    and a frame replaced before anyone asked for it is dropped and counted
    as stale. ``serve_once`` answers one request with the frame it holds; a
    request that finds the slot empty waits, across calls, for the next
    ``offer`` or until its client gives up (the request says how long it
    waits). ``FrameClient.request`` (the extractor; req) asks and returns
    the verified frame buffer, or ``None`` on timeout.
  * **Streams, pub/sub** (skeletons, gestures, status): ``Publisher.send``
    and ``Subscriber.recv``. A publisher never blocks: nng drops a message
    for a subscriber whose queue is full, and a subscriber's queue keeps
    the newest messages (nng's ``sub:prefnew``, on by default).

Boundedness. Each socket's queues hold ``queue`` messages (pynng
``recv_buffer_size`` / ``send_buffer_size``, nng's ``recv-buffer`` /
``send-buffer``), and nng refuses messages larger than ``recv_max_size``
(``recv-size-max``: twice the kind's ``messages.MAX_BYTES``) by closing that
connection, which the dialer then re-establishes. So a flood costs at most
``queue`` messages of bounded size per socket; the frame source holds one
frame whatever the capture rate.

Verification. A received buffer goes through ``messages.decode``, which is
``messages.verify`` (size, identifier, structure, contents) returning the
decoded message. A rejected buffer is counted in ``stats`` under its reason
(``REJECT_REASONS``) and skipped, and the receiver goes on waiting.
Buffers over ``recv_max_size`` never reach Python and are not counted.

Addresses: ``addresses`` (ipc in the run's private ``sockets`` folder by
default; every ipc folder must be the user's own, mode 0700: ``ipc``;
``check_address`` refuses beyond loopback unless ``allow_remote``). The
producer listens, so a consumer may start first (its dial is retried); a
listener refuses an ipc path someone else holds (``ipc.check_socket_path``).
Timeouts are seconds (``TransportConfig``); every receive has one and returns
``None`` when it passes. All classes are context managers.

Why one module: the four socket kinds share ``_Endpoint``'s limits, the
verification and its counters, and the address rules; apart, those private
pieces would have to become public API.

Example::

    from gesture_jax.runtime import messages, transport

    addrs = transport.addresses({}, run_dir=run_dir)    # ipc under run_dir
    with transport.FrameServer(addrs['frames']) as server, \\
         transport.FrameClient(addrs['frames']) as client:
      server.offer(messages.encode(frame))              # capture loop
      ...                                               # server.serve_once(0.1) in its thread
      buf = client.request(timeout=0.5)                 # the newest frame, or None
    with transport.Publisher(addrs['gesture']) as pub, \\
         transport.Subscriber(addrs['gesture'], kinds=('gesture',)) as sub:
      pub.send('gesture', messages.encode(gesture))
      buf = sub.recv(timeout=0.1)                       # verified bytes, or None
      sub.stats                                         # {'delivered': 1, 'truncated': 0, ...}
"""

from __future__ import annotations

import ipaddress
import math
import pathlib
import struct
import threading
import time
from typing import Mapping, NamedTuple, Sequence

import pynng

from gesture_jax.runtime import frame_ring, ipc, messages

STREAMS = messages.STREAMS  # The streams between the nodes and the kinds each carries.
# Why a received buffer was rejected (the order of messages.decode's checks).
REJECT_REASONS = ('oversized', 'truncated', 'wrong_schema', 'malformed')
SCHEMES = ('ipc', 'inproc', 'tcp')
# An ipc address is a Unix socket path: sockaddr_un's sun_path holds 108
# bytes with the terminating NUL.
MAX_IPC_PATH_BYTES = 107
# A frame request: how long the client waits for the reply (seconds,
# float64). The server answers the requests in the order they arrive.
REQUEST = struct.Struct('<d')
MAX_REQUEST_WAIT = 3600.0
# The server expires a request this much (at most a quarter of its wait)
# before its client gives up, for the time the request took to arrive.
EXPIRY_MARGIN = 0.02
# The largest message a FrameServer or Publisher accepts (a Publisher
# receives nothing).
MAX_REQUEST_BYTES = 64


class TransportConfig(NamedTuple):
  """Timeouts (seconds) and queue sizes shared by the sockets.

  Attributes:
    recv_timeout: the default wait of ``recv``, ``request`` and
      ``serve_once``.
    send_timeout: the longest a send may wait for its queue.
    queue: messages buffered per socket and direction (nng's
      ``recv-buffer`` / ``send-buffer``).
    reconnect: the dialer's first retry interval (nng's
      ``reconnect-time-min``); retries back off to 10 times that.
    allow_remote: accept addresses beyond loopback.
    peer_requests_per_s, peer_burst: each frame client's request rate, and
      the burst above it, that a ``FrameServer`` accepts while several
      clients are connected (a token bucket per connection); a request
      beyond them is refused unanswered.
    greedy_refusals: after this many refused requests the server closes
      that client's connection (a greedy peer; it may dial again).
    frames: how frames travel (``frame_ring``): 'ring' (written once into
      the source's shared-memory ring, a reference sent), 'inline' (in
      ``Frame`` messages), or 'auto' (the ring, or inline when it cannot be
      made or ``allow_remote`` is set).
    ring_slots: the frames the ring holds (how far a reader may lag).
    ring_dir: where ring files live (a tmpfs).
  """
  recv_timeout: float = 0.5
  send_timeout: float = 0.1
  queue: int = 4
  reconnect: float = 0.05
  allow_remote: bool = False
  peer_requests_per_s: float = 100.0
  peer_burst: int = 20
  greedy_refusals: int = 200
  frames: str = 'auto'
  ring_slots: int = 8
  ring_dir: str = '/dev/shm'

  @classmethod
  def from_mapping(cls, mapping: Mapping | None) -> TransportConfig:
    """A config from a mapping of some of the fields; ValueError on unknown keys."""
    mapping = dict(mapping or {})
    unknown = sorted(set(mapping) - set(cls._fields))
    if unknown:
      raise ValueError(f'unknown transport settings {unknown} (known: {", ".join(cls._fields)})')
    config = cls(**mapping)
    for name in ('recv_timeout', 'send_timeout', 'reconnect'):
      value = getattr(config, name)
      if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f'{name} = {value!r} must be a finite number of seconds >= 0')
    if not (isinstance(config.queue, int) and 1 <= config.queue <= 8192):
      raise ValueError(f'queue = {config.queue!r} must be an integer in [1, 8192] (nng\'s limit)')
    rate = config.peer_requests_per_s
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
      raise ValueError(f'peer_requests_per_s = {rate!r} must be a positive number of requests')
    for name in ('peer_burst', 'greedy_refusals'):
      value = getattr(config, name)
      if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        raise ValueError(f'{name} = {value!r} must be an integer >= 1')
    frame_ring.check_settings(config._asdict())
    return config


# ----------------------------------------------------------------------------
# Addresses
# ----------------------------------------------------------------------------


def check_address(address: str, allow_remote: bool = False) -> str:
  """Checks that ``address`` stays on this machine, and returns it.

  Accepted: ``ipc://<path>`` (path at most ``MAX_IPC_PATH_BYTES`` bytes),
  ``inproc://<name>``, and ``tcp://<host>:<port>`` with a loopback host
  (``127.0.0.0/8``, ``[::1]``, ``localhost``). With ``allow_remote``, any
  tcp host, including the wildcards ``0.0.0.0``, ``*`` and the empty host.

  Raises:
    ValueError: naming the address and what is wrong: an unknown scheme, a
      malformed address, or a host beyond loopback without ``allow_remote``.
  """
  if not isinstance(address, str) or '://' not in address:
    raise ValueError(f'address {address!r} is not <scheme>://<location> '
                     f'(schemes: {", ".join(SCHEMES)})')
  scheme, location = address.split('://', 1)
  if scheme not in SCHEMES:
    raise ValueError(f'address {address!r}: unknown scheme {scheme!r} '
                     f'(schemes: {", ".join(SCHEMES)})')
  if not location:
    raise ValueError(f'address {address!r} has an empty {scheme} location')
  if scheme == 'ipc' and len(location.encode()) > MAX_IPC_PATH_BYTES:
    raise ValueError(f'address {address!r}: the ipc path is {len(location.encode())} bytes, '
                     f'more than a Unix socket path holds ({MAX_IPC_PATH_BYTES})')
  if scheme == 'tcp':
    host = _tcp_host(address, location)
    if not allow_remote and not _is_loopback(host):
      raise ValueError(f'address {address!r} reaches beyond loopback (host {host or "*"!r}); '
                       'use 127.0.0.1 or ipc, or set allow_remote')
  return address


def _tcp_host(address: str, location: str) -> str:
  host, sep, port = location.rpartition(':')
  if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
    raise ValueError(f'address {address!r} is not tcp://<host>:<port> with a port in [0, 65535]')
  if host.startswith('[') and host.endswith(']'):
    host = host[1:-1]
  return host


def _is_loopback(host: str) -> bool:
  if host == 'localhost':
    return True
  try:
    return ipaddress.ip_address(host).is_loopback
  except ValueError:  # a wildcard, or a name we do not resolve
    return False


def addresses(config: Mapping[str, str] | None, *, run_dir: str | pathlib.Path,
              allow_remote: bool = False) -> dict[str, str]:
  """The address of each of ``STREAMS``: from ``config``, else ipc under ``run_dir``.

  The streams join processes: ``inproc://`` and tcp port 0 are refused.

  Args:
    config: stream name -> address, for the streams that are not the
      default ``ipc://<run_dir>/sockets/<stream>.ipc`` ('' or None: the
      default). The folder of every ipc address is made (mode 0700) or
      checked (``ipc.private_dir``).
    run_dir: the run directory; created if missing.
    allow_remote: passed to ``check_address``.

  Returns:
    ``{stream: address}`` for every stream, each checked.

  Raises:
    ValueError: an unknown stream name, or an address ``check_address``
      refuses or that does not cross processes (naming the stream).
    PermissionError: an ipc folder of another user, or one others may enter.
  """
  config = {k: (None if v in ('', None) else v) for k, v in dict(config or {}).items()}
  unknown = sorted(set(config) - set(STREAMS))
  if unknown:
    raise ValueError(f'unknown streams {unknown} in the addresses (streams: {", ".join(STREAMS)})')
  run_dir = pathlib.Path(run_dir).absolute()
  result = {}
  for stream in STREAMS:
    address = config.get(stream)
    if address is None:
      address = f'ipc://{run_dir / "sockets" / stream}.ipc'
    try:
      result[stream] = _check_across_processes(check_address(address, allow_remote))
      if address.startswith('ipc://'):
        ipc.private_dir(pathlib.Path(address[len('ipc://'):]).parent)
    except (ValueError, PermissionError) as e:
      raise type(e)(f'addresses.{stream}: {e}') from None
  return result


def _check_across_processes(address: str) -> str:
  scheme, location = address.split('://', 1)
  if scheme == 'inproc':
    raise ValueError(f'address {address!r} only joins threads of one process; the runtime\'s '
                     'nodes are processes: use ipc:// or tcp://127.0.0.1:<port>')
  if scheme == 'tcp' and int(location.rpartition(':')[2]) == 0:
    raise ValueError(f'address {address!r}: port 0 lets the system pick a port the other nodes '
                     'cannot know; give a port in [1, 65535]')
  return address


# ----------------------------------------------------------------------------
# Verification and counting
# ----------------------------------------------------------------------------


def reject_reason(error: ValueError) -> str:
  """The ``REJECT_REASONS`` entry for an error of ``messages.decode``."""
  text = str(error).split(': ', 1)[-1]
  for reason in ('oversized', 'truncated'):
    if text.startswith(reason):
      return reason
  if text.startswith('wrong schema'):
    return 'wrong_schema'
  return 'malformed'


def _verify(buf: bytes, kinds: Sequence[str], stats: dict, max_bytes: int | None = None):
  """Verifies ``buf`` as one of ``kinds``, counting it in ``stats``; its message, or None.

  ``max_bytes`` is the limit of ``kinds[0]``; the others have their defaults.
  """
  kind = kinds[0]
  if len(kinds) > 1:
    try:
      found = messages.identify(buf)
    except ValueError:
      found = None
    if found in kinds:
      kind = found
  try:
    message = messages.decode(buf, kind, max_bytes if kind == kinds[0] else None)
  except ValueError as e:
    stats[reject_reason(e)] += 1
    return None
  stats['delivered'] += 1
  return message


def _send(socket, buf) -> None:
  """Sends ``bytes`` or any buffer (a ``bytearray`` from ``messages.encode``) with one copy.

  pynng's ``send`` takes only ``bytes``; converting a 2 MB frame to bytes
  would copy it once more before nng copies it into its message.
  """
  if isinstance(buf, bytes):
    socket.send(buf)
  else:
    socket.send_msg(pynng.Message(pynng.ffi.from_buffer(buf)))


def _new_stats(*names: str) -> dict[str, int]:
  return dict.fromkeys(names + REJECT_REASONS, 0)


def _ms(seconds: float) -> int:
  return max(0, math.ceil(seconds * 1000))


class _Endpoint:
  """A pynng socket with our limits, closed by ``close`` or on leaving a ``with``."""

  def __init__(self, socket_class, address: str, config: TransportConfig, *, listen: bool,
               max_bytes: int, **kwargs):
    self.address = check_address(address, config.allow_remote)
    self.config = config
    self._socket = socket_class(recv_timeout=_ms(config.recv_timeout),
                                send_timeout=_ms(config.send_timeout),
                                recv_buffer_size=config.queue, send_buffer_size=config.queue,
                                recv_max_size=max_bytes, reconnect_time_min=_ms(config.reconnect),
                                reconnect_time_max=_ms(10 * config.reconnect), **kwargs)
    try:
      if listen:
        if self.address.startswith('ipc://'):
          ipc.check_socket_path(self.address[len('ipc://'):])
        self._socket.listen(self.address)
      else:
        self._socket.dial(self.address, block=False)  # retried until the peer listens
    except BaseException:
      self._socket.close()
      raise

  @property
  def peers(self) -> int:
    """The number of connected peers."""
    return len(self._socket.pipes)

  def wait_for_peers(self, count: int = 1, timeout: float | None = None) -> bool:
    """Waits until ``count`` peers are connected; False if ``timeout`` passed first."""
    deadline = time.monotonic() + (self.config.recv_timeout if timeout is None else timeout)
    while self.peers < count:
      if time.monotonic() >= deadline:
        return False
      time.sleep(0.002)
    return True

  def _recv(self, timeout: float) -> bytes | None:
    """One message within ``timeout`` seconds, or None."""
    msg = self._recv_msg(timeout)
    return None if msg is None else msg.bytes

  def _recv_msg(self, timeout: float) -> pynng.Message | None:
    self._socket.recv_timeout = _ms(max(0.0, timeout))
    try:
      # recv_msg, not recv: pynng's recv fails on an empty message.
      return self._socket.recv_msg()
    except pynng.Timeout:
      return None

  def close(self) -> None:
    self._socket.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc_info) -> None:
    self.close()


# ----------------------------------------------------------------------------
# Frames: request-reply with a slot of one
# ----------------------------------------------------------------------------


class FrameServer(_Endpoint):
  """The frame source's side: holds the newest frame and hands it out on request.

  ``offer`` (the capture loop) and ``serve_once`` / ``serve`` (one serving
  thread, or the same loop) may run in different threads.

  A request carries how long its client waits (``REQUEST``). One request is
  answered at a time, in the order they arrive from every client (nng
  reads the connections in turn), and no later request takes its place: a
  client cannot push another's request out by asking more often. A
  request that expired unanswered (``EXPIRY_MARGIN`` early) is dropped
  rather than answered, so that no frame goes to a client that stopped
  listening. While several clients are connected, each may ask
  ``peer_requests_per_s`` times a second (with a burst of ``peer_burst``);
  requests beyond that are refused unanswered, and after
  ``greedy_refusals`` of them the connection is closed.

  Attributes:
    stats: ``offered``; ``sent`` (replies); ``stale``, frames replaced
      before any request took them; ``expired``, requests whose client gave
      up before a frame came; ``bad_requests``, requests that were not a
      ``REQUEST`` (ignored); ``refused``, requests over their client's
      rate; ``greedy_peers``, connections closed for it.
  """

  def __init__(self, address: str, config: TransportConfig = TransportConfig()):
    super().__init__(pynng.Rep0, address, config, listen=True, max_bytes=MAX_REQUEST_BYTES)
    self.stats = dict.fromkeys(
        ('offered', 'sent', 'stale', 'expired', 'bad_requests', 'refused', 'greedy_peers'), 0)
    self._buckets: dict[int, list] = {}  # connection id -> [tokens, at, refused]
    self._slot: bytes | None = None
    self._fresh = threading.Condition()
    self._expiry: float | None = None  # when the request waiting for a reply expires
    self._closed = False

  @property
  def stale(self) -> int:
    return self.stats['stale']

  @property
  def held_bytes(self) -> int:
    """The size of the frame held (0 when the slot is empty): never more than one frame."""
    slot = self._slot
    return 0 if slot is None else len(slot)

  def offer(self, frame_buffer) -> None:
    """Holds ``frame_buffer`` (a Frame or FrameRef message) as the newest frame, dropping the one held.

    A ``bytes`` or ``bytearray`` buffer (what ``messages.encode`` returns) is
    held as is, not copied: do not modify it after offering it. Anything
    else is copied.

    Raises:
      ValueError: the buffer is not a frame message (by its identifier).
    """
    kind = messages.identify(frame_buffer)
    if kind not in STREAMS['frames']:
      raise ValueError(f'offer takes frame or frame_ref messages, got a {kind} one')
    frame = frame_buffer if isinstance(frame_buffer, (bytes, bytearray)) else bytes(frame_buffer)
    with self._fresh:
      if self._slot is not None:
        self.stats['stale'] += 1
      self._slot = frame
      self.stats['offered'] += 1
      self._fresh.notify()

  def serve_once(self, timeout: float | None = None) -> bool:
    """Answers one request with the newest frame, waiting at most ``timeout`` seconds.

    Waits for a request (unless one is waiting from an earlier call), then
    for a frame if the slot is empty. A request still unanswered when
    ``timeout`` passes stays for the next call, until it expires.

    Returns:
      Whether a frame was sent.

    Raises:
      pynng.Closed: the server was closed.
    """
    deadline = time.monotonic() + (self.config.recv_timeout if timeout is None else timeout)
    while True:
      if self._expiry is None and not self._take_request(deadline - time.monotonic()):
        return False
      now = time.monotonic()
      if self._expiry <= now:
        self.stats['expired'] += 1
        self._expiry = None
        continue
      with self._fresh:
        self._fresh.wait_for(lambda: self._slot is not None or self._closed,
                             min(deadline, self._expiry) - now)
        if self._closed:
          raise pynng.Closed(f'the frame server at {self.address} is closed', 7)
        frame = self._slot
        if frame is None:
          if time.monotonic() >= deadline:
            return False
          continue  # the request expired first
        self._slot = None
      self._expiry = None
      try:
        _send(self._socket, frame)
      except pynng.Timeout:
        return False
      self.stats['sent'] += 1
      return True

  def _take_request(self, timeout: float) -> bool:
    """Receives the next acceptable request within ``timeout``; True if one was taken."""
    deadline = time.monotonic() + timeout
    while (msg := self._recv_msg(deadline - time.monotonic())) is not None:
      try:
        (wait,) = REQUEST.unpack(msg.bytes)
      except struct.error:
        wait = math.nan
      if not 0 <= wait <= MAX_REQUEST_WAIT:  # also NaN
        self.stats['bad_requests'] += 1
        continue
      if not self._within_rate(msg.pipe):
        continue
      # Expire early rather than late: a frame sent after the client gave up
      # would be lost, while one held past an early expiry goes out on the
      # next request.
      self._expiry = time.monotonic() + wait - min(EXPIRY_MARGIN, wait / 4)
      return True
    return False

  def _within_rate(self, pipe) -> bool:
    """The token bucket of ``pipe``'s connection: takes a token, or counts a refusal.

    A client alone asks as often as it likes (the extractor at the capture
    rate, a benchmark flat out); the buckets apply while several share the
    server.
    """
    if pipe is None or len(self._socket.pipes) < 2:
      return True
    now, c = time.monotonic(), self.config
    if pipe.id not in self._buckets and len(self._buckets) >= 64:  # forget closed connections
      live = {p.id for p in self._socket.pipes}
      self._buckets = {k: v for k, v in self._buckets.items() if k in live}
    bucket = self._buckets.setdefault(pipe.id, [float(c.peer_burst), now, 0])
    bucket[0] = min(float(c.peer_burst), bucket[0] + (now - bucket[1]) * c.peer_requests_per_s)
    bucket[1] = now
    if bucket[0] >= 1.0:
      bucket[0] -= 1.0
      return True
    self.stats['refused'] += 1
    bucket[2] += 1
    if bucket[2] >= c.greedy_refusals:
      self.stats['greedy_peers'] += 1
      del self._buckets[pipe.id]
      pipe.close()
    return False

  def serve(self, stop: threading.Event, poll: float = 0.05) -> None:
    """Serves requests until ``stop`` is set or the server is closed."""
    while not stop.is_set():
      try:
        self.serve_once(poll)
      except pynng.Closed:
        return

  def close(self) -> None:
    super().close()
    with self._fresh:
      self._slot, self._closed = None, True
      self._fresh.notify_all()


class FrameClient(_Endpoint):
  """The skeleton extractor's side: asks for the newest frame when it is free.

  Attributes:
    stats: ``delivered`` (verified frames), ``timeouts``, and the
      ``REJECT_REASONS`` counts of rejected replies.
  """

  def __init__(self, address: str, config: TransportConfig = TransportConfig(),
               max_bytes: int | None = None):
    self.max_bytes = messages.MAX_BYTES['frame'] if max_bytes is None else max_bytes
    super().__init__(pynng.Req0, address, config, listen=False, max_bytes=2 * self.max_bytes)
    self.stats = _new_stats('delivered', 'timeouts')
    # The decoded message of the last frame ``request`` returned (no need to decode it again).
    self.message = None

  def request(self, timeout: float | None = None) -> bytes | None:
    """The newest frame, a verified size-prefixed Frame buffer; None after ``timeout`` seconds.

    A rejected reply is counted and also returns None (the request is spent).
    """
    self.message = None
    timeout = self.config.recv_timeout if timeout is None else timeout
    deadline = time.monotonic() + timeout
    # With no server connected, req0's send waits for one: at most this long.
    self._socket.send_timeout = max(1, _ms(min(self.config.send_timeout, timeout)))
    try:
      self._socket.send(REQUEST.pack(min(timeout, MAX_REQUEST_WAIT)))
    except pynng.Timeout:
      self.stats['timeouts'] += 1
      return None
    buf = self._recv(deadline - time.monotonic())
    if buf is None:
      self.stats['timeouts'] += 1
      return None
    self.message = _verify(buf, STREAMS['frames'], self.stats, self.max_bytes)
    return None if self.message is None else buf


# ----------------------------------------------------------------------------
# Streams: pub/sub
# ----------------------------------------------------------------------------


class Publisher(_Endpoint):
  """Publishes messages of a stream to every connected subscriber; never blocks.

  Attributes:
    stats: ``sent``, per kind.
  """

  def __init__(self, address: str, config: TransportConfig = TransportConfig()):
    super().__init__(pynng.Pub0, address, config, listen=True, max_bytes=MAX_REQUEST_BYTES)
    self.stats = dict.fromkeys(messages.KINDS, 0)

  def send(self, kind: str, buf) -> None:
    """Publishes ``buf``, a size-prefixed ``kind`` message.

    Raises:
      ValueError: ``buf``'s identifier is not ``kind``'s.
    """
    found = messages.identify(buf)
    if found != kind:
      raise ValueError(f'send: the buffer is a {found} message, not {kind!r}')
    _send(self._socket, buf)
    self.stats[kind] += 1


class Subscriber(_Endpoint):
  """Receives the verified messages of a stream.

  Args:
    address: the publisher's address.
    kinds: the message kinds accepted; anything else is rejected as
      ``wrong_schema``.
    config: timeouts and queue size.

  Attributes:
    stats: ``delivered``, and the ``REJECT_REASONS`` counts.
  """

  def __init__(self, address: str, kinds: Sequence[str],
               config: TransportConfig = TransportConfig()):
    self.kinds = tuple(kinds)
    unknown = [kind for kind in self.kinds if kind not in messages.KINDS]
    if not self.kinds or unknown:
      raise ValueError(f'kinds {self.kinds} must be some of {messages.KINDS}')
    max_bytes = 2 * max(messages.MAX_BYTES[kind] for kind in self.kinds)
    super().__init__(pynng.Sub0, address, config, listen=False, max_bytes=max_bytes, topics=b'')
    self.stats = _new_stats('delivered')

  @property
  def rejected(self) -> int:
    return sum(self.stats[reason] for reason in REJECT_REASONS)

  def recv(self, timeout: float | None = None) -> bytes | None:
    """The next verified message, skipping rejected ones; None after ``timeout`` seconds."""
    deadline = time.monotonic() + (self.config.recv_timeout if timeout is None else timeout)
    while True:
      buf = self._recv(max(0.0, deadline - time.monotonic()))
      if buf is None:
        return None
      if _verify(buf, self.kinds, self.stats) is not None:
        return buf
