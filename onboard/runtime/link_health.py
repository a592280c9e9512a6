"""What the links refused, said on the runtime's stderr, so that a mis-set truck does not fail silently.

A truck with another fleet key than its peers drops every signed packet (``bad_signature``) and just stands;
two runtimes started with one truck id both wait for a peer that is only themselves. Both are counted by the
links (:class:`~onboard.links.base.LinkStats`: ``rejected`` by reason, ``own_id``); :class:`LinkHealth` turns
what has grown since it last spoke into one line with the likely cause, at most every ``every_s`` per link.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

HINTS = {
    "bad_signature": "a fleet key other than this truck's (ROOT/fleet.key)?",
    "unsigned": "a sender with signing off?",
    "mavlink1": "a MAVLink 1 sender?",
    "bad_crc": "wiring, termination or bus noise?",
    "counter_jump": "frames lost on the way?",
    "replay": "a replayed or duplicated stream?",
    "stale": "a sender's clock or a slow link?",
    "unknown_id": "another node's traffic on this bus?",
    "malformed": "another node's traffic, or a sender of another schema version?",
    "incomplete": "frames lost on the way?",
}
OWN_ID_HINT = "another node broadcasts as this truck: two runtimes started with one --truck id?"


class LinkHealth:
    """Remembers each link's counters when it last spoke; :meth:`lines` says what grew since."""

    def __init__(self, every_s: float = 10.0) -> None:
        self.every_s = every_s
        self._said: dict[str, dict[str, int]] = {}
        self._at: dict[str, float] = {}

    def lines(self, now: float, stats: Mapping[str, Mapping[str, Any]]) -> list[str]:
        """``stats``: each link's :meth:`LinkStats.as_dict`. One line per link whose refusals grew, if it has not
        spoken within ``every_s``."""
        out = []
        for name, st in stats.items():
            counts = {**{k: int(v) for k, v in st["rejected"].items()}, "own_id": int(st.get("own_id", 0))}
            before = self._said.get(name)
            if before is None:  # the first look: anything counted so far is news
                before = dict.fromkeys(counts, 0)
            grown = {k: n - before.get(k, 0) for k, n in counts.items() if n > before.get(k, 0)}
            if not grown or now - self._at.get(name, -1e18) < self.every_s:
                continue
            self._said[name], self._at[name] = counts, now
            parts = [f"{n} states claiming this truck's id — {OWN_ID_HINT}" if k == "own_id"
                     else f"{n} frames refused as {k} — {HINTS.get(k, '')}"
                     for k, n in sorted(grown.items(), key=lambda kv: -kv[1])]
            out.append(f"link {name}: " + "; ".join(parts))
        return out
