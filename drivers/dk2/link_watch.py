"""What the live link watches besides the reports themselves: silence while connected, and another
program driving the headset.

* Silence. A DK2 with PacketInterval 0 sends an IN report every millisecond while its command keep-alive
  holds (docs/dk2-protocol.md §2.3, §4); a second without one means the keep-alive lapsed (a SET that
  failed unseen, another program's KeepAliveMux with a short interval) or the device hung. The rule:
  after ``stale_after_s`` without a report the link re-sends the keep-alive once; after as long again
  it gives the handle up and reconnects (which re-reads the features and SETs Config and the
  keep-alive again).
* Another program. A SET of report 8 (OpenHMD's keep-alive) switches a DK2 to DK1-format IN reports
  until the next KeepAliveMux (§3.8, firmware in_report.c ``in_report_update_id``). ``FOREIGN_RUN``
  DK1-format reports in a row mean that happened: the link re-sends report 17 at once, logs it and
  says in ``status`` that another program is driving the headset.

The counters are the link's part of ``StreamStats.link`` (served as ``status.link``).
"""

from __future__ import annotations

from dataclasses import dataclass

#: Seconds without an IN report, while connected, before the keep-alive is re-sent (and as long again
#: before reconnecting). At 1000 reports/s a healthy link is never silent for this long.
STALE_AFTER_S = 1.0
#: DK1-format (id 1) reports in a row that mean another program switched the headset's format.
FOREIGN_RUN = 3
#: A failed keep-alive SET is retried after this long (not after the full keep-alive period).
KEEPALIVE_RETRY_S = 0.5

DK1_IN_ID = 1


@dataclass
class LinkCounters:
    """What went wrong on the link besides the stream itself; ``as_dict`` is ``status.link``."""

    keepalives_sent: int = 0
    keepalive_failures: int = 0  # keep-alive SETs hidapi reported failed (-1): not counted as sent
    set_failures: int = 0  # every failed feature SET, keep-alives included
    silent_keepalives: int = 0  # keep-alives re-sent because no report came for stale_after_s
    silent_reconnects: int = 0  # reconnects because the re-sent keep-alive brought no report either
    foreign_driver_switches: int = 0  # times another program switched the headset to the DK1 format
    foreign_driver: str | None = None  # what riftd saw, for the user, while it lasts

    def as_dict(self) -> dict[str, int | str | None]:
        return {
            "keepalives_sent": self.keepalives_sent,
            "keepalive_failures": self.keepalive_failures,
            "set_failures": self.set_failures,
            "silent_keepalives": self.silent_keepalives,
            "silent_reconnects": self.silent_reconnects,
            "foreign_driver_switches": self.foreign_driver_switches,
            "foreign_driver": self.foreign_driver,
        }


class LinkWatch:
    """The silence rule and the foreign-format run, on the link's clock (times passed in)."""

    def __init__(self, stale_after_s: float = STALE_AFTER_S, foreign_run: int = FOREIGN_RUN):
        if not stale_after_s > 0:  # NaN too: a rule that always fires would reconnect on every empty read
            raise ValueError(f"stale_after_s must be > 0 (math.inf turns the rule off), not {stale_after_s}")
        self.stale_after_s = stale_after_s
        self.foreign_run = max(1, foreign_run)
        self.counters = LinkCounters()
        self._last_report: float | None = None
        self._resent_at: float | None = None
        self._run = 0

    def connected(self, t: float) -> None:
        """The handle was (re)opened at ``t``: silence counts from here."""
        self._last_report, self._resent_at, self._run = t, None, 0

    def report(self, data: bytes, t: float) -> bool:
        """One IN report read at ``t``; True when it completes a run of DK1-format reports (switch back)."""
        self._last_report, self._resent_at = t, None
        if data[:1] != bytes((DK1_IN_ID,)):
            self._run = 0
            return False
        self._run += 1
        if self._run != self.foreign_run:
            return False
        c = self.counters
        c.foreign_driver_switches += 1
        c.foreign_driver = (
            "another program is driving the headset: it switched the DK2 to DK1-format reports "
            f"(feature report 8, as OpenHMD sends) {c.foreign_driver_switches} time(s); "
            "riftd switches it back with report 17"
        )
        return True

    def silence(self, t: float) -> str | None:
        """None while reports flow; "resend" once ``stale_after_s`` passed without one; "reconnect"
        when as long again passed after that re-send."""
        if self._last_report is None or t - self._last_report < self.stale_after_s:
            return None
        if self._resent_at is None:
            self._resent_at = t
            self.counters.silent_keepalives += 1
            return "resend"
        if t - self._resent_at >= self.stale_after_s:
            self._last_report = None  # until the reconnect opens the handle again
            self.counters.silent_reconnects += 1
            return "reconnect"
        return None
