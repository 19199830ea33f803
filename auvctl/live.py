"""A run streamed live to Foxglove while it goes (docs/foxglove.md).

`LiveView` is a Foxglove WebSocket server (the Foxglove SDK, ``foxglove-sdk``) bound to
127.0.0.1 by default. Given to `auvctl.run.run_scenario` as ``on_row``, it sends each
row of the run as the messages `auvctl export` writes for that row (`auvctl.export`: the
same channels, the same ROS 2 schemas and CDR encoding, stamped with the simulated time),
so a live view and an exported file of one run carry the same messages.

It only reads the rows: the run's numbers, and so its log, are the same with and without
it. While no client is subscribed it builds no message; what it costs then is one counter
test per step (and the pacing, ``pace="real"``). While one is, a row's messages are built
and those of its channels encoded and sent; the predicted path (the model evaluated
again) only while a client wants it.
"""

from __future__ import annotations

import threading
import time
import warnings
from typing import TYPE_CHECKING, Any, Literal

from auvctl.errors import AuvctlError
from auvctl.obstacles import Obstacle
from auvctl.ros import frames as fr
from auvctl.simulator import SimulationResult

if TYPE_CHECKING:
    from auvctl.export import PathModel
    from auvctl.scenario import Scenario

#: how the rows are sent: ``real`` at the pace of the simulated time (row ``k`` at
#: ``k Ts`` s of wall time after the first), ``fast`` as fast as the run goes
Pace = Literal["real", "fast"]
PACES: tuple[str, ...] = ("real", "fast")

#: the default port of a Foxglove WebSocket server
DEFAULT_PORT = 8765
#: topics sent once (at row 0) that a client subscribing later gets too, as a latched ROS
#: topic's late subscriber does
LATCHED = ("/obstacles/inflated",)
#: the predicted path's channel, built only while a client wants it
PATH_TOPIC, PATH_TYPE = "/predicted_path", "nav_msgs/Path"


#: a client subscribes to its channels in one burst: ``wait`` goes on once none has
#: come for this long after the first, s
SETTLE = 0.25


class _Subscriptions:
    """The server's listener: counts the subscriptions (of any client, to any channel),
    and wakes a run waiting for the first."""

    def __init__(self) -> None:
        self.count = 0
        self.last = 0.0
        self.new: set[str] = set()  # topics subscribed to since `take_new`
        self._lock = threading.Lock()
        self.first = threading.Event()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.count += 1
            self.last = time.monotonic()
            self.new.add(channel.topic)
        self.first.set()

    def take_new(self) -> set[str]:
        """The topics subscribed to since the last call."""
        with self._lock:
            new, self.new = self.new, set()
        return new

    def wait(self) -> None:
        """Return once a client has subscribed, and its burst of subscriptions is over."""
        self.first.wait()
        while (ahead := self.last + SETTLE - time.monotonic()) > 0:
            time.sleep(ahead)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.count = max(0, self.count - 1)


class LiveView:
    """A Foxglove WebSocket server that streams a run's rows.

    Parameters
    ----------
    obstacles : list of Obstacle
        The run's obstacles (``/obstacles``; none: no such channel).
    model : PathModel, optional
        The controller's model vehicle and its step (`auvctl.export.PathModel`), to
        compute ``/predicted_path`` (None: no such channel).
    grow : float
        With obstacles: their inflation ``hull_radius + margin``, m
        (``/obstacles/inflated``).
    host : str
        Address to bind; 127.0.0.1 keeps the stream on this machine.
    port : int
        TCP port; 0 picks a free one (`port` tells which).
    frames : {"ned", "enu"}
        Frame convention of the messages, as ``auvctl export --frames``.
    pace : {"real", "fast"}
        See `Pace`.
    wait : bool
        Hold the run after its first step, before sending it, until a client has
        subscribed (and `SETTLE` s more without a new subscription, so that all its
        channels get row 0).
    name : str
        The server's name, shown by the client.

    Raises
    ------
    AuvctlError
        The server cannot bind ``host:port`` (in use, or not an address of this machine).
    """

    def __init__(self, obstacles: list[Obstacle], model: PathModel | None = None,
                 grow: float = 0.0, *,
                 host: str = "127.0.0.1", port: int = DEFAULT_PORT, frames: fr.Frames = "ned",
                 pace: Pace = "real", wait: bool = False, name: str = "auvctl") -> None:
        import foxglove

        if pace not in PACES:
            raise ValueError(f"pace must be one of {PACES}, not {pace!r}")
        if frames not in fr.FRAMES:
            raise ValueError(f"frames must be one of {fr.FRAMES}, not {frames!r}")
        self.frames, self.pace, self.wait = frames, pace, wait
        self.obstacles, self.model, self.grow = obstacles, model, grow
        self._latched: dict[str, tuple[str, dict[str, Any]]] = {}
        self._subs = _Subscriptions()
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._context,
                                                 server_listener=self._subs)
        except Exception as exc:  # the SDK raises its own error type for a bind failure
            raise AuvctlError(f"--live: cannot serve on {host}:{port}: {exc}") from None
        self.host = host
        self.port: int = self._server.port
        self._channels: dict[str, Any] = {}
        self._start: float | None = None
        self.sent = 0
        self.waiting = False
        #: why the view stopped sending (None: it has not): the run goes on without it
        self.failed: str | None = None

    @classmethod
    def for_scenario(cls, scenario: Scenario, **options: Any) -> LiveView:
        """The live view of a run of ``scenario``: its obstacles and their inflation, its
        model vehicle for the predicted path, named after it; ``options`` as for
        `LiveView` (host, port, frames, pace, wait)."""
        from auvctl.export import PathModel
        from auvctl.obstacles import obstacles_from
        from auvctl.run import obstacle_metadata
        from auvctl.vehicle import load_vehicle

        model = PathModel(load_vehicle(scenario.vehicle), scenario.simulation.Ts)
        meta = obstacle_metadata(scenario, model.vehicle)
        grow = 0.0 if meta is None else meta["hull_radius"] + meta["margin"]
        return cls(obstacles_from(scenario.obstacles), model, grow,
                   name=f"auvctl {scenario.name}", **options)

    @property
    def url(self) -> str:
        """The address a Foxglove client opens."""
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str, datatype: str) -> Any:
        """The channel of ``topic``, made (and advertised) the first time."""
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove

            from auvctl.export import MSG_DEFINITIONS

            text = MSG_DEFINITIONS[datatype]
            ch = foxglove.Channel(topic, message_encoding="cdr", context=self._context,
                                  schema=foxglove.Schema(name=datatype, encoding="ros2msg",
                                                         data=text.encode()))
            self._channels[topic] = ch
        return ch

    def advertise(self, res: SimulationResult) -> None:
        """Make every channel of the run's rows (from row 0 of ``res``, and the predicted
        path's even when row 0 has no plan), so that a client sees them all before the
        first message."""
        for topic, datatype, msg in self._messages(res, 0, path=False):
            self._channel(topic, datatype)
            if topic in LATCHED:
                self._latched[topic] = (datatype, msg)
        if self.model is not None:
            self._channel(PATH_TOPIC, PATH_TYPE)

    def _messages(self, res: SimulationResult, k: int, path: bool) -> Any:
        """Row ``k``'s messages (`auvctl.export.step_messages`), and its predicted path
        when ``path`` (the model evaluated again: the costly one)."""
        from auvctl.export import path_message, step_messages

        yield from step_messages(res, k, self.frames, self.obstacles, grow=self.grow)
        if path and self.model is not None:
            msg = path_message(res, k, self.frames, self.model)
            if msg is not None:
                yield PATH_TOPIC, PATH_TYPE, msg

    def __call__(self, res: SimulationResult, k: int) -> None:
        """Send row ``k`` of ``res`` (the run's ``on_row``) at its time (`Pace`)."""
        if k == 0:
            self.advertise(res)
            if self.wait:
                self.waiting = True  # still True if Ctrl-C ends the wait
                self._subs.wait()
                self.waiting = False
        # paced before sending: row k leaves k Ts after row 0, and an interrupt while
        # waiting leaves it unsent as it leaves it out of the log
        self._pace(float(res.time[k]))
        if self._subs.count and self.failed is None:
            try:
                self._send_row(res, k)
            except Exception as exc:  # a failure of the view must not end the run
                self.failed = f"t = {float(res.time[k]):.3f} s: {type(exc).__name__}: {exc}"
                warnings.warn(f"live view: stopped sending at {self.failed}; the run and its "
                              "log go on", RuntimeWarning, stacklevel=2)

    def _send_row(self, res: SimulationResult, k: int) -> None:
        """Row ``k``'s messages to the channels a client wants (and a latched one's to a
        client that subscribed to it since)."""
        from auvctl.export import ns_of_time

        ns = ns_of_time(float(res.time[k]))
        late = self._subs.take_new() & self._latched.keys()
        for topic in late if k else ():
            self._send(topic, *self._latched[topic], ns)
        path = self._channels[PATH_TOPIC].has_sinks() if self.model is not None else False
        for topic, datatype, msg in self._messages(res, k, path):
            self._send(topic, datatype, msg, ns)

    def _send(self, topic: str, datatype: str, msg: dict[str, Any], ns: int) -> None:
        """``msg`` on ``topic`` at ``ns`` (log time), if a client is subscribed to it."""
        from auvctl.export import encode_cdr

        ch = self._channel(topic, datatype)
        if ch.has_sinks():
            ch.log(encode_cdr(datatype, msg), log_time=ns)
            self.sent += 1

    def _pace(self, t: float) -> None:
        """Hold row ``k`` until ``t_k`` s of wall time after row 0 (``pace="real"``)."""
        now = time.perf_counter()
        if self._start is None:
            self._start = now - t
        if self.pace == "real":
            ahead = self._start + t - now
            if ahead > 0:
                time.sleep(ahead)

    def close(self) -> None:
        """Stop the server (the clients see the connection close)."""
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["DEFAULT_PORT", "PACES", "LiveView", "Pace"]
