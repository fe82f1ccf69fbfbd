"""The network a team of robots talks over: delivers, drops, delays and counts external messages.

:class:`Transport` is the communication model of :class:`~unigbp_bench.settings.CommsSettings` for
one control step: ``failure_rate`` gamma, round(gamma R) robots (half up), drawn once, have every
external link off; ``drop_probability``, each message sent is lost independently; ``delay``, a
message sent in exchange t arrives in exchange t + delay. Draws come from
``numpy.random.default_rng([seed, step])``. It counts, per robot and per outer step, internal
messages and bytes, external messages and bytes sent and received, and per robot pair the external
messages sent. Dropped messages count as sent, not received; a message in flight when the solve
ends is neither received nor lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unigbp_bench.settings import CommsSettings

#: The counters kept per robot and outer step, in this order (rows of :attr:`Transport.per_step`).
COUNTERS = ("messages_internal", "bytes_internal", "messages_external", "bytes_external",
            "messages_external_received", "bytes_external_received")


def message_bytes(d) -> np.ndarray:
    """Bytes of a message on a d-dimensional variable in canonical form: eta (d) and the upper
    triangle of Lambda (d (d + 1) / 2), float64. ``d`` may be an array."""
    d = np.asarray(d, dtype=np.int64)
    return 8 * (d + d * (d + 1) // 2)


@dataclass
class Tally:
    """Counts of some messages, not yet counted: ``count`` (len(COUNTERS), R) per counter and robot,
    ``pairs`` (R, R) external messages from row to column (None: none). Tallies add up (``+``);
    :meth:`Transport.add` counts one."""

    count: np.ndarray
    pairs: np.ndarray | None = None

    @classmethod
    def empty(cls, n_robots: int, pairs: bool = False) -> Tally:
        return cls(np.zeros((len(COUNTERS), n_robots), dtype=np.int64),
                   np.zeros((n_robots, n_robots), dtype=np.int64) if pairs else None)

    def __add__(self, other: Tally) -> Tally:
        if self.pairs is None or other.pairs is None:
            pairs = other.pairs if self.pairs is None else self.pairs
        else:
            pairs = self.pairs + other.pairs
        return Tally(self.count + other.count, None if pairs is None else pairs.copy())


class Transport:
    """External messages between ``n_robots`` robots under ``comms`` (see the module docstring).

    Messages travel on *links* (any hashable key, e.g. a factor batch) in *kinds* (e.g.
    variable-to-factor); a message is a mask of the slots it fills and its (eta, lam) arrays.

    Attributes
    ----------
    comms : CommsSettings
        Read at every send and delivery (a caller may replace it between solves).
    blackout : ndarray of bool, shape (R,)
        The robots whose external links are off.
    exchange : int
        Exchanges so far.
    per_step : list of ndarray
        Per finished outer step, the counters (len(COUNTERS), R).
    pair_messages : ndarray, shape (R, R)
        External messages sent from row to column.
    """

    def __init__(self, comms: CommsSettings, n_robots: int, step: int = 0):
        self.comms, self.n_robots = comms, n_robots
        self.rng = np.random.default_rng([comms.seed, step])
        self.blackout = np.zeros(n_robots, dtype=bool)
        n_off = int(np.floor(comms.failure_rate * n_robots + 0.5))
        if n_off:
            self.blackout[self.rng.choice(n_robots, size=n_off, replace=False)] = True
        self.exchange = 0
        self.per_step: list[np.ndarray] = []
        self.count = np.zeros((len(COUNTERS), n_robots), dtype=np.int64)  # the outer step in progress
        self.pair_messages = np.zeros((n_robots, n_robots), dtype=np.int64)
        self.in_flight = {}  # link -> [(due exchange, kind, mask, eta, lam)]

    def up(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether the link between robots ``a`` and ``b`` (broadcast) is up: neither is blacked out."""
        return ~self.blackout[a] & ~self.blackout[b]

    def lossless(self) -> bool:
        """Whether every external message sent now arrives in this exchange: no robot blacked out, no drops,
        no delay, nothing in flight (a perfect network: a copy of a message is the message itself)."""
        return (not self.blackout.any() and self.comms.drop_probability == 0.0 and self.comms.delay == 0
                and not any(self.in_flight.values()))

    def internal_tally(self, robots: np.ndarray, messages: np.ndarray, nbytes: np.ndarray) -> Tally:
        """The counts of internal messages and bytes at ``robots`` (repeats add up), not yet counted
        (:meth:`add` counts them)."""
        t = Tally.empty(self.n_robots)
        t.count[0] = np.bincount(robots, messages, self.n_robots)
        t.count[1] = np.bincount(robots, nbytes, self.n_robots)
        return t

    def delivered_tally(self, slots: np.ndarray, sender: np.ndarray, receiver: np.ndarray,
                        nbytes: np.ndarray) -> Tally:
        """The messages of the slots ``slots`` (a mask, per slot as at :meth:`send`) as sent and received at
        once, not yet counted: what :meth:`send` then :meth:`deliver` count on a :meth:`lossless` network,
        without carrying the messages (a caller that delivers the same ones at every exchange computes
        this once and :meth:`add` s it)."""
        return self._sent_tally(sender[slots], receiver[slots], nbytes[slots]) + \
            self._received_tally(receiver[slots], nbytes[slots])

    def add(self, tally: Tally):
        """Count a :class:`Tally` in the outer step in progress."""
        self.count += tally.count
        if tally.pairs is not None:
            self.pair_messages += tally.pairs

    def _sent_tally(self, s: np.ndarray, r: np.ndarray, b: np.ndarray) -> Tally:
        """Messages from robots ``s`` to robots ``r`` of ``b`` bytes each, as sent."""
        R = self.n_robots
        t = Tally.empty(R, pairs=True)
        t.count[2] = np.bincount(s, minlength=R)
        t.count[3] = np.bincount(s, b, R)
        t.pairs[:] = np.bincount(s * R + r, minlength=R * R).reshape(R, R)
        return t

    def _received_tally(self, r: np.ndarray, b: np.ndarray) -> Tally:
        """Messages of ``b`` bytes each, as received by robots ``r``."""
        t = Tally.empty(self.n_robots)
        t.count[4] = np.bincount(r, minlength=self.n_robots)
        t.count[5] = np.bincount(r, b, self.n_robots)
        return t

    def send(self, link, kind: str, up: np.ndarray, eta: np.ndarray, lam: np.ndarray, sender: np.ndarray,
             receiver: np.ndarray, nbytes: np.ndarray):
        """Put the messages of the slots ``up`` on a link; each survives a drop with 1 - drop_probability.

        ``up``, ``sender``, ``receiver``, ``nbytes``: per slot (any shape, the same); ``eta``, ``lam``:
        the messages of every slot (copied)."""
        if not up.any():
            return
        self.add(self._sent_tally(sender[up], receiver[up], nbytes[up]))
        arrive = up.copy()
        p = self.comms.drop_probability
        if p > 0.0:
            arrive[up] = self.rng.random(int(up.sum())) >= p
        self.in_flight.setdefault(link, []).append((self.exchange + self.comms.delay, kind, arrive, eta.copy(),
                                                    lam.copy()))

    def deliver(self, link, kind: str, receiver: np.ndarray, nbytes: np.ndarray) -> list:
        """The ``kind`` messages on a link due now, oldest first, as [(mask, eta, lam)], counted as
        received by ``receiver`` (per slot, as at :meth:`send`)."""
        out, keep = [], []
        for item in self.in_flight.get(link, []):
            due, k, mask, eta, lam = item
            if k != kind or due > self.exchange:
                keep.append(item)
                continue
            out.append((mask, eta, lam))
            self.add(self._received_tally(receiver[mask], nbytes[mask]))
        self.in_flight[link] = keep
        return out

    def end_exchange(self):
        """An exchange is over: messages due next are delivered from now on."""
        self.exchange += 1

    def end_step(self):
        """An outer step is over: its counters are kept, new ones start."""
        self.per_step.append(self.count)
        self.count = np.zeros_like(self.count)

    def report(self, neighbours: np.ndarray) -> dict:
        """The counters: per robot totals (R,), per step and robot (steps, R), totals and maxima.

        Keys: every name of :data:`COUNTERS` (per robot, summed over the outer steps), ``per_step_<name>``
        (steps, R), ``total_<name>``, ``max_<name>`` (the largest robot's), ``pair_messages`` (R, R),
        ``neighbours`` (R,) (the number of each robot's neighbours, given), ``blackout`` (R,), ``steps``
        and ``exchanges``.
        """
        steps = np.array(self.per_step, dtype=np.int64).reshape(-1, len(COUNTERS), self.n_robots)
        out = {"steps": len(self.per_step), "exchanges": self.exchange, "pair_messages": self.pair_messages.copy(),
               "neighbours": neighbours, "blackout": self.blackout.copy()}
        for i, name in enumerate(COUNTERS):
            per_robot = steps[:, i].sum(axis=0)
            out[name] = per_robot
            out[f"per_step_{name}"] = steps[:, i]
            out[f"total_{name}"] = int(per_robot.sum())
            out[f"max_{name}"] = int(per_robot.max()) if per_robot.size else 0
        return out
