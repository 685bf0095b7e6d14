"""The live DK2 link over hidapi: find, open, read features, keep alive, stream, survive unplugging.

* Finds the headset with ``riftd.drivers.dk2.discovery.find_headsets`` (2833:0021, "Oculus VR, Inc.", interface 0).
* At open reads Serial, UUID, DisplayInfo, Config, Range, Calibrate, LensDistortion, the Temperature
  table and GyroOffset into ``device``; writes the Config flags whole (on-device calibration on, raw
  mode off) with one report per sample (PacketInterval 0) and reads them back
  (``riftd.drivers.dk2.link_setup``).
* Keep-alive: KeepAliveMux (id 17, IN report 11, 10 000 ms) every 3 s on the link's clock. The
  firmware stops streaming 10 s after the last SET (docs/dk2-protocol.md section 4). Report 8 (which switches a
  DK2 to the DK1 stream format) and report 6 (bootloader) are refused in ``_guard_set``, the one
  place every SET passes through.
* hidapi's conventions (cython-hidapi ``hid.pyx`` over hidapi ``linux/hid.c``): ``send_feature_report``
  returns -1 on failure and raises nothing, so every SET checks the count it returns (``SetFailed``);
  ``get_feature_report`` and ``read`` raise OSError; ``read`` returns [] on a timeout, so an empty read
  is not an error. A failed keep-alive is counted, not taken as sent, and retried after 0.5 s; silence
  while connected re-sends it and then reconnects, and DK1-format reports (another program sent report
  8) get report 17 at once (``riftd.drivers.dk2.link_watch``).
* Unplug: a failed read closes the handle, the state goes DISCONNECTED, then RECONNECTING with
  backoff; when the headset is back the features are re-read and reading resumes (the SampleStream
  keeps its counters and timeline across the gap).
* ``record_to(CaptureWriter)``: every IN report read and every feature transfer goes to the capture.

Threads: ``read`` from one reader thread; ``get_feature``/``set_feature`` may come from another
(they share the hidapi handle under a lock); ``state``, ``stats``, ``device``, ``clock`` from any.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from riftd.drivers import discovery
from riftd.drivers.dk2 import codec, link_setup
from riftd.drivers.dk2 import discovery as dk2_discovery
from riftd.drivers.dk2.features import Dk2Reports, parse_features
from riftd.drivers.dk2.link_watch import KEEPALIVE_RETRY_S, STALE_AFTER_S, LinkWatch
from riftd.drivers.dk2.stream import SampleStream
from riftd.drivers.dk2.stream_source import StreamSourceState
from riftd.drivers.hidapi import HidDevice, HidModule, load_hid
from riftd.drivers.usbmon import CaptureWriteError

from riftd.core.sensor import (
    CaptureSink,
    ConnectHook,
    LatencyTester,
    LinkState,
    SampleBatch,
    SensorError,
    SensorSource,
    SourceCapabilities,
    StreamStats,
)

if TYPE_CHECKING:
    from riftd.drivers.registry import SourceSpec

log = logging.getLogger("riftd.drivers.link")

KEEPALIVE_EVERY_S = 3.0  # well inside the 10 s firmware threshold, as LibOVR/Monado do
KEEPALIVE_INTERVAL_MS = 10_000
BACKOFF_S = (0.5, 1.0, 2.0, 5.0)  # reconnect attempts after a loss; the last value repeats
IN_REPORT_LEN = 64
OPEN_FEATURES = (
    10,
    19,
    9,
    2,
    4,
    3,
    22,
)  # Serial, UUID, DisplayInfo, Config, Range, Calibrate, LensDistortion


class SetFailed(SensorError):
    """hidapi reported a feature SET failed (``send_feature_report`` returned a negative count)."""


@runtime_checkable
class _ReportsStatus(Protocol):
    """A recorder that keeps a report of its own (``BackgroundCaptureWriter``)."""

    def status(self) -> dict[str, object]: ...


def _guard_set(data: bytes) -> None:
    """Every feature SET passes here. Report 8 switches a DK2 to DK1-format IN reports and 6 reboots
    it into the bootloader (docs/dk2-protocol.md 3.6, 3.8): never send them, whoever asks."""
    if not data:
        raise SensorError("empty feature report")
    if data[0] in codec.FORBIDDEN_SET_IDS:
        name = codec.REPORT_NAMES.get(data[0], "?")
        raise SensorError(
            f"refusing to SET feature report {data[0]} ({name}): 6 reboots the DK2 into its bootloader, "
            "8 switches it to the DK1 stream format; the DK2 keep-alive is report 17"
        )


def _hid_error(dev: HidDevice) -> str:
    """hidapi's error text for ``dev`` ("" when even that fails)."""
    try:
        return str(dev.error() or "")
    except Exception:  # an older hid.pyx raises ValueError on an unopened handle
        return ""


def _write_transfer(writer: CaptureSink, t: float, kind: str, data: bytes) -> None:
    if kind == "get":
        writer.write_get(t, data[0], data)
    else:
        writer.write_set(t, data)


class Dk2Link(StreamSourceState, SensorSource):
    """The DK2 over hidapi. ``path``: a hidapi path (e.g. b"/dev/hidraw3") instead of searching;
    ``serial``: the headset with this USB serial string (a DK2's UUID) when several are attached.
    ``hid_module``: the ``hid`` module or a stand-in (``riftd.sim.dk2.FakeHidModule``), see
    :mod:`riftd.drivers.hidapi`.
    ``clock``: host time for samples and keep-alive (inject a fake one in tests), ``sleep`` likewise."""

    kind = "hid"
    capabilities = SourceCapabilities(feature_reports=True, latency_tester=True, reconnects=True)

    def __init__(
        self,
        path: bytes | str | None = None,
        hid_module: HidModule | None = None,
        clock: Callable[[], float] = time.monotonic,
        *,
        serial: str | None = None,
        sleep: Callable[[float], None] = time.sleep,
        keepalive_every_s: float = KEEPALIVE_EVERY_S,
        keepalive_interval_ms: int = KEEPALIVE_INTERVAL_MS,
        backoff_s: Sequence[float] = BACKOFF_S,
        max_batch: int = 256,
        stream_log: Callable[[str, str], None] | None = None,
        accel_range_g: int | None = None,
        stale_after_s: float = STALE_AFTER_S,
    ):
        self._path = path.encode() if isinstance(path, str) else path
        self._serial = serial
        self._hid_module = hid_module
        self._clock, self._sleep = clock, sleep
        self.keepalive_every_s = keepalive_every_s
        self._keepalive = codec.encode_report(
            codec.KeepAliveMux(in_report=11, interval_ms=keepalive_interval_ms)
        )
        self.backoff_s = tuple(backoff_s) or BACKOFF_S
        self.max_batch = max(1, max_batch)
        self._stream = SampleStream(stream_log)
        self._lock = threading.Lock()  # state, device info
        self._io = threading.RLock()  # the hidapi handle
        self._stream_lock = threading.Lock()  # the sample stream (stats readable while a read blocks)
        self._dev: HidDevice | None = None
        self._hid: HidModule | None = None
        self._state = LinkState.DISCONNECTED
        self._device = Dk2Reports().device_info()
        self._writer: CaptureSink | None = None
        self._transfers: list[tuple[float, str, bytes]] = []  # open-time feature exchanges, for record_to
        self._last_keepalive: float | None = None
        self._next_keepalive: float | None = None  # None: due now
        self._watch = LinkWatch(stale_after_s)
        self._next_attempt = 0.0
        self._attempts = 0
        self.last_error: str | None = None
        self.reports_read = 0  # IN reports read from hidapi (all of them, malformed ones too)
        self.disconnects = 0
        self.reconnects = 0
        #: Called with the link after every successful open and reconnect (features read, keep-alive
        #: sent), outside the I/O lock; e.g. to restore Display settings a power cycle reset.
        #: Exceptions are logged, not raised.
        self.on_connect: list[ConnectHook] = []
        #: Accelerometer full scale (g) to SET in the Range report at every open and reconnect (None: keep
        #: the headset's); the Range as first found is SET back at close.
        self.accel_range_g = accel_range_g
        self._range_found: bytes | None = None

    # -- opening ------------------------------------------------------------------------------------
    def open(self) -> None:
        self._hid = load_hid(self._hid_module)
        self._connect()

    def add_connect_hook(self, hook: ConnectHook) -> bool:
        self.on_connect.append(hook)
        return True

    def _find_path(self, hid: HidModule) -> bytes:
        if self._path is not None:
            return self._path
        found = dk2_discovery.find_headsets(hid)
        if self._serial is not None:
            matching = [c for c in found if c.serial == self._serial]
            if matching:
                return matching[0].path
            others = ", ".join(repr(c.serial) for c in found) or "none"
            raise SensorError(
                f"no DK2 with serial {self._serial!r} is attached (DK2 serials found: {others})"
            )
        if found:
            return found[0].path
        rejected = [c for c in dk2_discovery.enumerate_hid(hid) if not c.accepted]
        extra = "; ".join(f"{c.node or c.path.decode(errors='replace')}: {c.reason}" for c in rejected)
        raise SensorError(
            "no Oculus Rift DK2 found (USB 2833:0021, manufacturer 'Oculus VR, Inc.'). Is it plugged in "
            "(USB and the power box) and switched on? `riftd doctor` lists what is connected."
            + (f" Ignored: {extra}." if extra else "")
        )

    def _open_error(self, path: bytes, exc: OSError, hid_error: str) -> str:
        """hid.pyx's OSError("open failed") carries no errno: the reason is hidapi's global error (the
        hidraw backend names the errno: "...: Permission denied") or what the node itself shows."""
        node = discovery.hidraw_node(path) or path.decode(errors="replace")
        problem = discovery.node_problem(discovery.hidraw_node(path))
        denied = "permission denied" in hid_error.lower()
        if isinstance(exc, PermissionError) or denied or (problem and "permission" in problem):
            why = (
                problem if problem and "permission" in problem else f"permission denied ({hid_error or exc})"
            )
            return f"cannot open the DK2 sensor {node}: {why}. Fix: {discovery.permission_fix()}"
        if problem:
            return f"cannot open the DK2 sensor {node}: {problem} (unplugged?)"
        return (
            f"cannot open the DK2 sensor {node}: {exc}. If permissions are fine (`riftd doctor`), another "
            "program may hold it or it was unplugged while opening."
        )

    def _connect(self) -> None:
        hid = self._hid
        if hid is None:
            raise SensorError("Dk2Link used before open()")
        path = self._find_path(hid)
        dev = hid.device()
        try:
            dev.open_path(path)
        except OSError as exc:
            raise SensorError(self._open_error(path, exc, _hid_error(dev))) from exc
        try:
            if dev.set_nonblocking(1) < 0:  # hidapi's -1, returned, not raised
                raise SensorError(f"{path.decode(errors='replace')}: hidapi could not set non-blocking reads")
            manufacturer = dev.get_manufacturer_string()
            if manufacturer != dk2_discovery.DK2_MANUFACTURER:
                raise SensorError(
                    f"{path.decode(errors='replace')}: manufacturer {manufacturer!r} is not "
                    f"{dk2_discovery.DK2_MANUFACTURER!r}; not treating it as a DK2"
                )
            with self._io:
                self._dev = dev
                answers = self._read_features()
                reports = parse_features(answers)
                self._ensure_config(reports)
                self._ensure_range(reports, answers)
                self._send_keepalive()
            info = reports.device_info(
                manufacturer=manufacturer,
                product=dev.get_product_string(),
                serial=dev.get_serial_number_string() or None,
                path=discovery.hidraw_node(path) or path.decode(errors="replace"),
            )
        except (OSError, SensorError) as exc:
            with self._io:
                self._dev = None
            self._close_handle(dev)
            if isinstance(exc, SensorError):
                raise
            raise SensorError(
                f"the DK2 at {path.decode(errors='replace')} failed while opening: {exc}"
            ) from exc
        with self._lock:
            self._device = info
            self._state = LinkState.CONNECTED
        self._watch.connected(self._clock())
        self._attempts = 0
        self.last_error = None
        log.info("DK2 connected", extra={"fields": {"path": info.path, "serial": info.serial}})
        for hook in list(self.on_connect):
            try:
                hook(self)
            except Exception:  # a hook's failure must not take the link down
                log.exception("on_connect hook %r failed", hook)

    def _read_features(self) -> list[bytes]:
        answers = []
        for rid in OPEN_FEATURES:
            data = self._try_get(rid)
            if data:
                answers.append(data)
        first = self._try_get(20)  # Temperature table: each GET walks to the next entry (3.20)
        if first:
            answers.append(first)
            try:
                t = codec.decode_as(codec.Temperature, first)
                more = t.num_bins * t.num_samples - 1 if t.version else 0
            except codec.MalformedReport:
                more = 0
            for _ in range(max(0, min(more, 64))):
                data = self._try_get(20)
                if data:
                    answers.append(data)
        data = self._try_get(21)
        if data:
            answers.append(data)
        return answers

    def _try_get(self, rid: int) -> bytes | None:
        try:
            return self.get_feature(rid)
        except SensorError as exc:  # an old firmware may not know a report; the stream still works
            log.warning("feature report %d (%s) unavailable: %s", rid, codec.REPORT_NAMES.get(rid, "?"), exc)
            return None

    def _ensure_config(self, reports: Dk2Reports) -> None:
        link_setup.ensure_config(reports, self.set_feature, self._try_get)

    def _ensure_range(self, reports: Dk2Reports, answers: list[bytes]) -> None:
        """SET the wanted accelerometer range and read it back; remember the Range as first found."""
        if self.accel_range_g is None or reports.range is None:
            return
        if self._range_found is None:
            self._range_found = next((a for a in answers if a[:1] == bytes((codec.Range.REPORT_ID,))), None)
        link_setup.ensure_range(reports, self.accel_range_g, self.set_feature, self._try_get)

    def _restore_range(self) -> None:
        found, self._range_found = self._range_found, None
        if found is None or self._dev is None:
            return
        try:
            now = self.get_feature(codec.Range.REPORT_ID)
            if now[: len(found)] != found:
                self.set_feature(found)
                log.info("DK2 Range report restored")
        except (SensorError, OSError) as exc:
            log.warning("could not restore the DK2 Range report 4: %s", exc)

    # -- feature transfers --------------------------------------------------------------------------
    def latency_tester(self) -> LatencyTester:
        """ReadPixel in the Display report (``drivers/dk2/latency_tester.py``)."""
        from riftd.drivers.dk2.latency_tester import ReadPixelSwitch

        return ReadPixelSwitch(self)

    def get_feature(self, report_id: int) -> bytes:
        size = codec.FEATURE_SIZES.get(report_id)
        if size is None:
            raise SensorError(f"unknown feature report {report_id}")
        with self._io:
            if self._dev is None:
                raise SensorError("the DK2 is not connected")
            try:
                # One spare byte: hidapi on Windows returns n + 1 bytes (docs/dk2-protocol.md 8).
                data = bytes(self._dev.get_feature_report(report_id, size + 1))
            except OSError as exc:
                raise SensorError(f"GET feature report {report_id} failed: {exc}") from exc
            self._log_transfer("get", data)
            return data

    def set_feature(self, data: bytes) -> None:
        data = bytes(data)
        _guard_set(data)
        with self._io:
            if self._dev is None:
                raise SensorError("the DK2 is not connected")
            try:
                n = self._dev.send_feature_report(data)
            except (OSError, ValueError) as exc:  # ValueError: hid.pyx's "not open"
                raise SensorError(f"SET feature report {data[0]} failed: {exc}") from exc
            if n < 0:  # hid_send_feature_report's -1: hid.pyx returns it and raises nothing
                self._watch.counters.set_failures += 1
                raise SetFailed(
                    f"SET feature report {data[0]} ({codec.REPORT_NAMES.get(data[0], '?')}) failed: "
                    f"hidapi returned {n}"
                )
            self._log_transfer("set", data)

    def _log_transfer(self, kind: str, data: bytes) -> None:
        t = self._clock()
        if self._writer is not None:
            _write_transfer(self._writer, t, kind, data)
        elif len(self._transfers) < 256:
            self._transfers.append((t, kind, data))

    def _send_keepalive(self) -> None:
        """SET the keep-alive; raises SetFailed (counted) when hidapi says it failed."""
        counters = self._watch.counters
        try:
            self.set_feature(self._keepalive)
        except SetFailed:
            counters.keepalive_failures += 1
            self._next_keepalive = self._clock() + min(KEEPALIVE_RETRY_S, self.keepalive_every_s)
            raise
        self._last_keepalive = self._clock()
        self._next_keepalive = self._last_keepalive + self.keepalive_every_s
        counters.keepalives_sent += 1

    @property
    def keepalives_sent(self) -> int:
        return self._watch.counters.keepalives_sent

    @property
    def stats(self) -> StreamStats:
        """The stream's counters, with the link's own (``link``: keep-alives, silence, another program)."""
        with self._stream_lock:
            st = self._stream.stats_snapshot()
        st.link = dict(self._watch.counters.as_dict())
        return st

    def recording_status(self) -> dict[str, object] | None:
        """The recorder's own report (``status.recording``: error, written, dropped), if it has one."""
        writer = self._writer
        return writer.status() if isinstance(writer, _ReportsStatus) else None

    def record_to(self, writer: CaptureSink | None) -> None:
        """Write everything from now on (and the open-time feature reads) to ``writer``
        (a ``riftd.drivers.usbmon.CaptureWriter``); ``None`` stops recording."""
        with self._io:
            self._writer = writer
            if writer is not None:
                for t, kind, data in self._transfers:
                    _write_transfer(writer, t, kind, data)
                self._transfers = []

    # -- streaming ----------------------------------------------------------------------------------
    def read(self, timeout_s: float = 0.1) -> SampleBatch | None:
        if self._hid is None:
            raise SensorError("Dk2Link.read before open()")
        dev = self._dev
        if dev is None:
            self._reconnect_step(timeout_s)
            return None
        datas: list[bytes] = []
        times: list[float] = []
        lost: OSError | None = None
        with self._io:
            try:
                self._keepalive_due()
                first = dev.read(IN_REPORT_LEN, max(1, int(timeout_s * 1000)))
                while first:
                    data, t = bytes(first), self._clock()
                    datas.append(data)
                    times.append(t)
                    if self._watch.report(data, t):  # another program sent report 8: switch back now
                        log.warning("%s", self._watch.counters.foreign_driver)
                        self._keepalive_due(force=True)
                    if len(datas) >= self.max_batch:
                        break
                    self._keepalive_due()
                    first = dev.read(IN_REPORT_LEN, 0)
            except CaptureWriteError:
                raise  # the recording failed, not the headset
            except (OSError, ValueError, SensorError) as exc:  # ValueError: hid.pyx's "not open"
                lost = exc if isinstance(exc, OSError) else OSError(str(exc))
            self.reports_read += len(datas)
            if self._writer is not None:
                for t, d in zip(times, datas, strict=True):
                    self._writer.write_in(t, d)
        if lost is None and not datas:
            lost = self._silence()
        batch = None
        if datas:
            with self._stream_lock:
                batch = self._stream.feed_array(datas, times)
        if lost is not None:
            self._lost(lost)
        return batch

    def _keepalive_due(self, force: bool = False) -> None:
        """Send the keep-alive when due (or ``force``). A failed one is logged on the first failure of a
        run and retried after KEEPALIVE_RETRY_S; the silence rule reconnects if it keeps failing."""
        due = self._next_keepalive
        if not force and due is not None and self._clock() < due:
            return
        failures = self._watch.counters.keepalive_failures
        try:
            self._send_keepalive()
        except SetFailed as exc:
            if failures == 0 or self._last_keepalive is not None:
                log.warning("DK2 keep-alive failed (%s); retrying in %.1f s", exc, KEEPALIVE_RETRY_S)
            self._last_keepalive = None

    def _silence(self) -> OSError | None:
        """A read found nothing: the silence rule (re-send the keep-alive, then give the handle up)."""
        what = self._watch.silence(self._clock())
        if what == "resend":
            log.warning(
                "no DK2 report for %.1f s while connected; re-sending the keep-alive",
                self._watch.stale_after_s,
            )
            with self._io:
                self._keepalive_due(force=True)
        elif what == "reconnect":
            return OSError(f"no IN report for {2 * self._watch.stale_after_s:.1f} s, even after a keep-alive")
        return None

    def _close_handle(self, dev: HidDevice) -> None:
        try:
            dev.close()
        except Exception:  # a vanished device may fail to close; nothing to do about it
            log.debug("close failed on a lost DK2 handle", exc_info=True)

    def _lost(self, exc: OSError) -> None:
        with self._io:
            if self._dev is not None:
                self._close_handle(self._dev)
            self._dev = None
            if self._writer is not None:  # mark the break in the recording, as usbmon shows an unplug
                self._writer.write_in_error(self._clock(), -19)
        with self._lock:
            self._state = LinkState.DISCONNECTED
        self.disconnects += 1
        self._attempts = 0
        self._next_attempt = self._clock() + self.backoff_s[0]
        self.last_error = f"lost the DK2: {exc}"
        log.warning("DK2 disconnected (%s); reconnecting with backoff", exc)

    def _reconnect_step(self, timeout_s: float) -> None:
        now = self._clock()
        if now < self._next_attempt:
            self._sleep(min(max(timeout_s, 0.0), self._next_attempt - now))
            return
        with self._lock:
            self._state = LinkState.RECONNECTING
        try:
            self._connect()
        except SensorError as exc:
            self._attempts += 1
            delay = self.backoff_s[min(self._attempts, len(self.backoff_s) - 1)]
            self._next_attempt = self._clock() + delay
            if str(exc) != self.last_error:
                log.warning("DK2 reconnect failed (%s); retrying every %.1f s", exc, delay)
            self.last_error = str(exc)
            return
        with self._stream_lock:
            self._stream.reset()
        self.reconnects += 1
        log.warning("DK2 reconnected after %d attempt(s)", self._attempts + 1)

    # -- SensorSource properties ------------------------------------------------------------------------
    def close(self) -> None:
        with self._io:
            self._restore_range()
            if self._dev is not None:
                self._close_handle(self._dev)
            self._dev = None
        with self._lock:
            self._state = LinkState.DISCONNECTED

    def clock(self) -> float:
        return self._clock()


def from_spec(spec: SourceSpec, /, **opts: Any) -> Dk2Link:
    """``dk2:`` (the first DK2), ``dk2:serial=XYZ``, ``dk2:path=/dev/hidraw3``; ``opts`` are Dk2Link's
    keyword arguments (``hid_module`` for a fake hidapi in tests) and override the spec."""
    spec.check_params(("serial", "path"))
    if spec.target:
        from riftd.drivers.registry import SourceSpecError

        raise SourceSpecError(f"source {spec.text!r}: dk2: takes serial=... or path=..., not {spec.target!r}")
    # opts pass through to Dk2Link's keyword arguments, which type them
    kwargs: dict[str, Any] = {k: v for k, v in spec.params.items() if v}
    kwargs.update(opts)
    return Dk2Link(**kwargs)
