"""Test helpers of the drivers tests: a physical model of a hub producing ranging rounds.

:class:`HubModel` simulates the timing a real hub produces: the anchors' clock (the
time base ``tau``, ticks), agents blinking one after another across a round, agents on
their own crystal clocks with an offset and a rate error, antenna delays, 40-bit
wraps. It is the ground truth the range tests and the benchmark compare against.
"""

from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from drivers.protocol import (
    FLAG_TX_VALID,
    M_PER_TICK,
    TICK_S,
    WRAP40,
    AgentBlock,
    Hello,
    HubStatus,
    RangingRound,
)
from drivers.ranges import AgentClock, RangeConfig


@dataclass
class SimClock:
    """An agent clock: ``t_agent = (1 + rate) * tau + offset`` (ticks), rate dimensionless."""

    offset_ticks: float
    rate: float


@dataclass
class HubModel:
    """Produces RangingRound frames from true distances.

    Attributes:
        distances_m: (n_agents, n_anchors) true distances.
        agent_ids: radio id per row.
        groups: clock group per row (None: synchronised with the anchors).
        clocks: group → its clock.
        rx_delay_ticks, tx_delay_ticks: antenna delays that the hardware adds.
        period_s: time between rounds; blink_spacing_s between consecutive agents.
        tau0_ticks: anchors' clock at the first round (choose near 2^40 to test wraps).
        noise_ticks: Gaussian timestamp noise, ticks (standard deviation).
    """

    distances_m: np.ndarray
    agent_ids: Sequence[int]
    groups: Sequence[str | None]
    clocks: Mapping[str, SimClock]
    rx_delay_ticks: Sequence[float] = ()
    tx_delay_ticks: Sequence[float] = ()
    period_s: float = 0.01
    blink_spacing_s: float = 0.002
    tau0_ticks: float = 1e9
    noise_ticks: float = 0.0
    seed: int = 0
    seq: int = 0
    n_round: int = 0
    _rng: random.Random = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        n_ag, n_an = self.distances_m.shape
        if not self.rx_delay_ticks:
            self.rx_delay_ticks = [0.0] * n_an
        if not self.tx_delay_ticks:
            self.tx_delay_ticks = [0.0] * n_ag

    @property
    def n_anchors(self) -> int:
        return int(self.distances_m.shape[1])

    def config(self) -> RangeConfig:
        """The RangeConfig that matches this hardware."""
        return RangeConfig(
            tuple(self.rx_delay_ticks),
            {
                aid: AgentClock(g, td)
                for aid, g, td in zip(self.agent_ids, self.groups, self.tx_delay_ticks, strict=True)
            },
        )

    def tau(self, n: int) -> float:
        """Anchors' clock (unwrapped ticks) at the start of round n."""
        return self.tau0_ticks + n * self.period_s / TICK_S

    def blink_tau(self, n: int, j: int) -> float:
        """Anchors' clock (unwrapped ticks) of agent row j's blink in round n."""
        return self.tau(n) + j * self.blink_spacing_s / TICK_S

    def round(
        self,
        missing: Sequence[tuple[int, int]] = (),
        tx_invalid: Sequence[int] = (),
    ) -> RangingRound:
        """The next round; ``missing`` (row, anchor) pairs get quality 0."""
        n = self.n_round
        self.n_round += 1
        agents = []
        gauss = self._rng.gauss
        n_ag = len(self.agent_ids)
        for j, aid in enumerate(self.agent_ids):
            t = self.blink_tau(n, j)
            g = self.groups[j]
            if g is None:
                tx = t
            else:
                c = self.clocks[g]
                tx = (1.0 + c.rate) * t + c.offset_ticks
            rx_list = []
            q_list = []
            for i in range(self.n_anchors):
                tof = self.distances_m[j, i] / M_PER_TICK
                rx = t + tof + self.rx_delay_ticks[i] + self.tx_delay_ticks[j]
                if self.noise_ticks:
                    rx += gauss(0.0, self.noise_ticks)
                if (j, i) in missing:
                    rx_list.append(self._rng.randrange(WRAP40))
                    q_list.append(0)
                else:
                    rx_list.append(round(rx) % WRAP40)
                    q_list.append(200)
            flags = 0 if j in tx_invalid else FLAG_TX_VALID
            agents.append(
                AgentBlock(aid, flags, round(tx) % WRAP40, tuple(rx_list), tuple(q_list))
            )
        hub_time = round(self.blink_tau(n, n_ag)) % WRAP40
        seq = self.seq
        self.seq = (self.seq + 1) % 65536
        return RangingRound(seq, hub_time, self.n_anchors, tuple(agents))

    def status(self) -> HubStatus:
        seq = self.seq
        self.seq = (self.seq + 1) % 65536
        return HubStatus(seq, round(self.tau(self.n_round)) % WRAP40, self.n_anchors, 0xF, 0, 2150)

    def hello(self, seq: int | None = None) -> Hello:
        if seq is not None:
            self.seq = seq
        s = self.seq
        self.seq = (self.seq + 1) % 65536
        return Hello(s, round(self.tau(self.n_round)) % WRAP40, 0xC0FFEE, 0x0102, self.n_anchors)


def paper_distances() -> np.ndarray:
    """True distances of the paper's arm hanging down: elbow and wrist to R1..R4 (m)."""
    anchors = np.array(
        [[-0.15, 0.0, 0.05], [-0.25, 0.20, 0.0], [-0.05, 0.20, 0.0], [-0.15, 0.40, 0.15]]
    )
    agents = np.array([[0.0, 0.0, -0.30], [0.0, 0.05, -0.58]])
    return np.linalg.norm(agents[:, None, :] - anchors[None, :, :], axis=2)


def random_distances(n_agents: int, n_anchors: int, seed: int = 0) -> np.ndarray:
    """Plausible body-scale distances, 0.1..1.5 m."""
    return np.random.default_rng(seed).uniform(0.1, 1.5, size=(n_agents, n_anchors))


class PtyHub:
    """A hub behind a real pseudo-terminal, reachable through a stable symlink.

    Like gpsd's FakePTY: the test writes to the master side, the transport opens the
    symlink (standing in for /dev/serial/by-id/...). :meth:`unplug` closes the master and
    removes the link, like pulling the USB cable; :meth:`plug` makes a NEW pty behind the
    same link.
    """

    def __init__(self, link: str, plugged: bool = True) -> None:
        self.link = link
        self.master: int | None = None
        if plugged:
            self.plug()

    def plug(self) -> None:
        import os
        import pty

        master, slave = pty.openpty()
        name = os.ttyname(slave)
        os.close(slave)  # the node stays while the master is open
        self.master = master
        tmp = self.link + ".new"
        os.symlink(name, tmp)
        os.replace(tmp, self.link)

    def write(self, data: bytes) -> None:
        import os

        assert self.master is not None
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def unplug(self) -> None:
        import os

        if self.master is not None:
            os.close(self.master)
            self.master = None
        if os.path.lexists(self.link):
            os.unlink(self.link)

    def close(self) -> None:
        self.unplug()


class SocketHub:
    """A hub behind a TCP socket on 127.0.0.1, reached as ``socket://127.0.0.1:PORT``.

    :meth:`unplug` closes the connection and the listener (connection refused until
    :meth:`plug` listens again on the same port).
    """

    def __init__(self, plugged: bool = True) -> None:
        import socket

        probe = socket.socket()
        probe.bind(("127.0.0.1", 0))
        self.port_number = int(probe.getsockname()[1])
        probe.close()
        self.link = f"socket://127.0.0.1:{self.port_number}"
        self._listener: socket.socket | None = None
        self._conn: socket.socket | None = None
        if plugged:
            self.plug()

    def plug(self) -> None:
        import socket

        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port_number))
        s.listen(1)
        self._listener = s

    def write(self, data: bytes) -> None:
        if self._conn is None:
            assert self._listener is not None
            self._listener.settimeout(5.0)
            self._conn, _ = self._listener.accept()
        self._conn.sendall(data)

    def unplug(self) -> None:
        for s in (self._conn, self._listener):
            if s is not None:
                s.close()
        self._conn = self._listener = None

    def close(self) -> None:
        self.unplug()
