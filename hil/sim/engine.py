"""Nodes composed in one process: the lockstep reference simulation.

Frames are delivered in the order they are sent (FIFO), each to every node that
takes it, after a round trip through the DBC encoding, exactly as the processes
exchange them. With `sim.wire = "ideal"` the round trip is skipped.
"""

from __future__ import annotations

from collections import deque

from hil.bus.codec import Codec, FrameError
from hil.bus.frame_faults import FrameFaults
from hil.bus.load import BusLoad
from hil.bus.settings import BusSettings
from hil.node import Frame, Handler, NodeBase
from hil.supervisor.node import Supervisor


class LocalEngine:
    def __init__(self, supervisor: Supervisor, nodes: list[NodeBase], codec: Codec | None,
                 period_s: float, buses: dict[str, BusSettings], faults: FrameFaults | None = None) -> None:
        self.sup = supervisor
        self.nodes = [supervisor, *nodes]
        self.codec = codec
        self.period = period_s
        self.route: dict[str, list[tuple[NodeBase, Handler]]] = {}
        for node in self.nodes:
            for name, handler in node.handlers.items():
                self.route.setdefault(name, []).append((node, handler))
        self.load = {b: BusLoad(s.bitrate, s.data_bitrate, period_s) for b, s in buses.items()} if codec else {}
        self.frames = 0
        self.unsendable = 0
        self.faults = faults  # frame faults (hil.bus.frame_faults), None without

    def _send(self, q: deque, sender: NodeBase, frames: list[Frame]) -> None:
        for f in frames:
            q.append((sender, f))

    def run(self) -> None:
        q: deque[tuple[NodeBase, Frame]] = deque()
        for node in self.nodes[1:]:
            self._send(q, node, node.boot())
        self._drain(q)
        for load in self.load.values():
            load.reset_cycle()
        sup = self.sup
        self._send(q, sup, sup.start(0.0))
        self._drain(q)
        for load in self.load.values():
            load.reset_cycle()
        self._send(q, sup, sup.first_release(0.0))
        cycle = sup.cycle
        while q:
            self._drain(q, one=True)
            if sup.cycle != cycle:
                # Load is counted per cycle of the run: boot and stop frames are not cycles.
                if cycle >= 0 and not sup.finished:
                    for load in self.load.values():
                        load.end_cycle()
                else:
                    for load in self.load.values():
                        load.reset_cycle()
                cycle = sup.cycle
        self._send(q, sup, sup.shutdown())
        self._drain(q)

    def _drain(self, q: deque, one: bool = False) -> None:
        codec = self.codec
        while q:
            sender, f = q.popleft()
            self.frames += 1
            name = f.NAME
            if codec is not None:
                try:
                    data = codec.pack(f)
                except FrameError:
                    # As the stack's shell does: a value outside its DBC range is not sent.
                    self.unsendable += 1
                    continue
                info = codec.info(name)
                if self.faults is not None and f.ID in self.faults.ids:
                    self._faulty(q, sender, f, data)
                    if one:
                        return
                    continue
                self.load[info.bus].add_frame(len(data), info.is_fd, info.bitrate_switch)
                f = codec.unpack(f.ID, data)
            now = max(self.sup.cycle, 0) * self.period
            for node, handler in self.route.get(name, ()):
                if node is not sender:
                    self._send(q, node, handler(f, now))
            if one:
                return

    def _faulty(self, q: deque, sender: NodeBase, f: Frame, data: bytes) -> None:
        """A frame a frame fault acts on: delivered (or not) as the stack's buses and shells would."""
        assert self.codec is not None and self.faults is not None
        info = self.codec.info(f.NAME)
        load = self.load[info.bus]
        receivers = [(node, h) for node, h in self.route.get(f.NAME, ()) if node is not sender]
        now = max(self.sup.cycle, 0) * self.period
        for node, frames in self.faults.engine_drain(
                self.codec, f, data, receivers, now, lambda n: load.add_frame(n, info.is_fd, info.bitrate_switch)):
            self._send(q, node, frames)
