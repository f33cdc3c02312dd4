"""
Master link contract: master samples in, force feedback out.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import ClassVar

from teleopd.drivers.base import Driver
from teleopd.core.messages import Feedback, MasterState


class MasterLink(Driver):
    kind: ClassVar[str] = "master"

    def read(self) -> MasterState | None:
        """Newest master sample (non-blocking), or None when none has arrived yet."""
        return self._read()

    def send_feedback(self, fb: Feedback) -> None:
        """Send springs to the master; non-blocking, drops rather than queues."""
        self._send_feedback(fb)

    def peer_alive(self) -> bool:
        """Presence of the master (liveliness/heartbeat); the deadline check is the caller's."""
        return True

    def set_engaged(self, engaged: bool) -> None:
        """
        The rig entered (True) or left (False) teleoperation; called by the arm-control task.

        A link that binds to one master identity keeps that binding while engaged, so no other
        source can take over a moving arm.  Default: ignored (a link with a single source).
        """

    @abstractmethod
    def _read(self) -> MasterState | None: ...

    @abstractmethod
    def _send_feedback(self, fb: Feedback) -> None: ...
