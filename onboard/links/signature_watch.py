"""A wrong MAVLink key said aloud: per sender, frames whose signature failed against frames that passed.

A node given another fleet key than its senders refuses every signed frame as ``bad_signature`` and, left to
itself, just hears nothing. :class:`SignatureTally` is what a :class:`~onboard.links.mavlink_link.MavlinkLink`
counts for each sender (system and component id); :class:`SignatureWatch` looks at the tallies of a process's
links from a thread of its own and says, once per sender, on stderr::

    all 12 frames from truck 0 failed the signature check: wrong --key?

as soon as a sender has been heard for ``after_s`` with not one frame passing. At the end of a bounded run
:meth:`SignatureWatch.verdict` names the senders that never passed, and :meth:`~SignatureWatch.finish` turns it
into the process's exit code.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Protocol

from onboard.links.mavlink_mapping import AUTOPILOT, GCS_SYSID

V2_MAGIC = 0xFD
HINT = "wrong --key?"


def sender_name(sysid: int, compid: int) -> str:
    """Who sent a frame, in the fleet's words (system id = truck id + 1; the firmware is the autopilot)."""
    if sysid == GCS_SYSID:
        return "the ground station"
    truck = f"truck {sysid - 1}"
    return f"{truck}'s firmware" if compid == AUTOPILOT else truck


class SignatureTally:
    """Per sender (system id, component id): frames that passed, frames whose signature failed, and when the
    first of those came. Written by the thread that owns the link, read by a :class:`SignatureWatch`."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.passed: Counter[tuple[int, int]] = Counter()
        self.failed: Counter[tuple[int, int]] = Counter()
        self.first_failed_at: dict[tuple[int, int], float] = {}
        self._clock = clock

    def count(self, pkt: bytes, passed: bool, bad_signature: bool) -> None:
        """One MAVLink 2 packet's outcome (others carry no signature and are not counted)."""
        if len(pkt) < 12 or pkt[0] != V2_MAGIC:
            return
        sender = (pkt[5], pkt[6])
        if passed:
            self.passed[sender] += 1
        elif bad_signature:
            self.failed[sender] += 1
            self.first_failed_at.setdefault(sender, self._clock())

    def all_failed(self, now: float, after_s: float) -> dict[tuple[int, int], int]:
        """Senders first refused at least ``after_s`` before ``now`` with no frame passed: their failed counts."""
        failed, passed, first = dict(self.failed), dict(self.passed), dict(self.first_failed_at)
        return {s: n for s, n in failed.items() if not passed.get(s) and now - first[s] >= after_s}


class _HasTally(Protocol):
    signatures: SignatureTally


class SignatureWatch:
    """Watches the tallies of ``links``; :meth:`start` says on ``say`` (stderr) what :meth:`lines` finds."""

    def __init__(self, links: Iterable[_HasTally], *, after_s: float = 1.0, every_s: float = 0.25,
                 say: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.tallies = [link.signatures for link in links]
        self.after_s, self.every_s, self._clock = after_s, every_s, clock
        self._say = say or (lambda line: print(line, file=sys.stderr, flush=True))
        self._said: set[tuple[int, int]] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def of(cls, links: Iterable[object], **kw: object) -> SignatureWatch:
        """A started watch of those ``links`` that keep a tally (MAVLink links; a CAN link has none)."""
        return cls([link for link in links if isinstance(getattr(link, "signatures", None), SignatureTally)],
                   **kw).start()  # type: ignore[arg-type]

    def _failing(self, now: float) -> dict[tuple[int, int], int]:
        out: Counter[tuple[int, int]] = Counter()
        for tally in self.tallies:
            out.update(tally.all_failed(now, self.after_s))
        passed = {s for tally in self.tallies for s in tally.passed}
        return {s: n for s, n in out.items() if s not in passed}  # one link's pass counts for the sender

    def lines(self, now: float | None = None) -> list[str]:
        """One line for each sender newly found failing every frame."""
        out = []
        for sender, n in sorted(self._failing(self._clock() if now is None else now).items()):
            if sender not in self._said:
                self._said.add(sender)
                out.append(f"all {n} frames from {sender_name(*sender)} failed the signature check: {HINT}")
        return out

    def verdict(self) -> str | None:
        """At the end of a run: the senders none of whose frames ever passed, in one line, or None."""
        failing = self._failing(float("inf"))
        if not failing:
            return None
        return "; ".join(f"all {n} frames from {sender_name(*s)} failed the signature check"
                         for s, n in sorted(failing.items())) + f": {HINT}"

    def finish(self) -> int:
        """Stop watching and say the :meth:`verdict`, if any: the process's exit code, 1 with a verdict, else 0."""
        self.stop()
        verdict = self.verdict()
        if verdict is not None:
            self._say(verdict)
        return 0 if verdict is None else 1

    def start(self) -> SignatureWatch:
        if self.tallies and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="signature-watch", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            for line in self.lines():
                self._say(line)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
