"""
A fault injector for CAN drivers: python-can's ``virtual`` bus never runs out of TX buffer, so
tests wrap a driver's real bus in :class:`FullTxBus`, which can refuse sends on demand.
"""

from __future__ import annotations

import time

import can


class FullTxBus(can.BusABC):
    """
    Wraps a bus; while ``full`` is set, ``send`` behaves like an interface whose TX queue is
    full: it waits up to ``timeout`` (``None``: blocks, here capped at 50 ms) for space that
    never comes, then raises ``can.CanOperationError`` (what socketcan raises).  Receiving and
    every send while not full go to the wrapped bus.  Records each send's ``timeout``.
    """

    def __init__(self, inner: can.BusABC) -> None:
        super().__init__(channel=inner.channel_info)
        self.inner = inner
        self.full = False
        self.timeouts: list[float | None] = []
        self.refused = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.timeouts.append(timeout)
        if self.full:
            self.refused += 1
            if timeout is None or timeout > 0:
                time.sleep(0.05 if timeout is None else timeout)
            raise can.CanOperationError("Transmit buffer full")
        self.inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.inner.recv(timeout)

    def shutdown(self) -> None:
        try:
            self.inner.shutdown()
        finally:
            super().shutdown()
