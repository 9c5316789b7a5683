"""Nodes composed in one process: the lockstep reference simulation.

Frames are delivered in the order they are sent (FIFO), each to every node that
takes it, after a round trip through the DBC encoding, exactly as the processes
exchange them. With `sim.wire = "ideal"` the round trip is skipped.

Node faults (`hil.faults.nodes`): each faulted node's frames pass its `Gate`, as in its shell; a node
that crashes is dropped once it has finished its last cycle, and a restarted one is built afresh
(`respawn`) and rejoins, as the launcher starts its row again.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from hil.bus.codec import Codec, FrameError
from hil.bus.frame_faults import FrameFaults
from hil.bus.load import BusLoad
from hil.bus.settings import BusSettings
from hil.faults.nodes import Gate, NodePlan
from hil.node import Frame, Handler, NodeBase
from hil.supervisor.node import Supervisor


class LocalEngine:
    def __init__(self, supervisor: Supervisor, nodes: list[NodeBase], codec: Codec | None,
                 period_s: float, buses: dict[str, BusSettings], faults: FrameFaults | None = None,
                 plan: NodePlan | None = None, respawn: Callable[[str], NodeBase] | None = None) -> None:
        self.sup = supervisor
        self.nodes = [supervisor, *nodes]
        self.codec = codec
        self.period = period_s
        self.route: dict[str, list[tuple[NodeBase, Handler]]] = {}
        for node in self.nodes:
            for name, handler in node.handlers.items():
                self.route.setdefault(name, []).append((node, handler))
        self.plan, self.respawn = plan, respawn
        self.gates: dict[str, Gate] = {}
        self.retired: dict[str, list[NodeBase]] = {}  # crashed nodes, by role (their traces up to the crash)
        if plan is not None:
            for node in nodes:
                if plan.own(node.name):
                    self.gates[node.name] = Gate(plan, node.name, node)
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
        if sup.held is not None and not sup.finished:
            # The stack would stall there (its stall watchdog); the reference has no wall clock to wait on.
            raise RuntimeError(f"the reference run is held before cycle {sup.held} for "
                               f"{sup.rejoin_at.get(sup.held)}, which never came up")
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
                if node is sender:
                    continue
                gate = self.gates.get(node.name)
                if gate is None:
                    self._send(q, node, handler(f, now))
                    continue
                if gate.node is not node or gate.dead or not gate.inbound(f):
                    continue  # crashed (or replaced), or away in this cycle
                self._send(q, node, gate.outbound(handler(f, now)))
                if gate.should_die():
                    self._crash(q, node)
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

    def _crash(self, q: deque, node: NodeBase) -> None:
        """A lockstep crash: the node is gone; a restarted one comes up afresh and says so."""
        assert self.plan is not None
        role = node.name
        self.gates[role].dead = True
        self.retired.setdefault(role, []).append(node)
        rejoin = self.plan.rejoin_cycle(role)
        if rejoin is None or self.respawn is None:
            return
        fresh = self.respawn(role)
        gate = Gate(self.plan, role, fresh)
        gate.kill_at = None  # the fresh process is not killed again
        self.gates[role] = gate
        for name, routes in self.route.items():
            self.route[name] = [(fresh, fresh.handlers[name]) if n is node else (n, h) for n, h in routes]
        self.nodes = [fresh if n is node else n for n in self.nodes]
        self._send(q, fresh, gate.outbound(fresh.rejoin(rejoin)))
